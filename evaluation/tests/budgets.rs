//! Budgets files: parsing, and errors that name the file and the target.

use std::path::Path;

use edge_depth_eval::budgets::Budgets;

const GOOD: &str = r#"
machine = "ci-2core"
iters = 5

[[target]]
name = "a"
config = "tiny"
size = "160x64"
precision = "int8"
threads = 2
p95_ms = 50.0

[[target]]
name = "b"
config = "tiny"
size = "320x96"
precision = "fp32"
threads = 1
p95_ms = 80
machine = "rpi4"
"#;

#[test]
fn budgets_file_parses_with_defaults() {
    let b = Budgets::parse(GOOD, Path::new("budgets/x.toml")).unwrap();
    assert_eq!(b.iters, 5);
    assert_eq!(b.warmup, 2);
    assert_eq!(b.targets.len(), 2);
    let (a, t) = (&b.targets[0], &b.targets[1]);
    assert_eq!(
        (a.width, a.height, a.precision.as_str(), a.machine.as_str()),
        (160, 64, "int8", "ci-2core")
    );
    assert_eq!((t.p95_budget_ms, t.machine.as_str(), t.threads), (80.0, "rpi4", 1));
}

#[test]
fn shipped_ci_budgets_parse() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../budgets/ci-2core.toml");
    let b = Budgets::read(&path).unwrap();
    assert!(b.targets.iter().all(|t| t.machine == "ci-2core" && t.config == "tiny"));
    assert!(
        b.targets.iter().any(|t| t.precision == "int8")
            && b.targets.iter().any(|t| t.precision == "fp32")
    );
    // The CI budgets measure the shipped trained model, resolved against the budgets file.
    let weights = b.weights.expect("ci budgets name the shipped weights");
    assert!(
        weights.ends_with("models/weights/tiny.safetensors") && weights.is_file(),
        "{}",
        weights.display()
    );
}

#[test]
fn bad_budgets_are_named() {
    let path = Path::new("conf/budgets.toml");
    let err = |text: &str| Budgets::parse(text, path).expect_err("must fail").to_string();
    let cases = [
        (
            GOOD.replace("precision = \"int8\"", "precision = \"int4\""),
            "target `a`: precision \"int4\"",
        ),
        (GOOD.replace("160x64", "150x64"), "target `a`"),
        (GOOD.replace("160x64", "wide"), "size \"wide\""),
        (GOOD.replace("p95_ms = 50.0", "p95_ms = -1.0"), "not a positive budget"),
        (GOOD.replace("threads = 2", "threads = 0"), "threads must be at least 1"),
        (
            GOOD.replace(
                "config = \"tiny\"\nsize = \"160x64\"",
                "config = \"huge\"\nsize = \"160x64\"",
            ),
            "huge",
        ),
        (GOOD.replace("machine = \"ci-2core\"\n", ""), "no machine profile"),
        (GOOD.replace("name = \"b\"", "name = \"a\""), "used twice"),
        (
            format!("weights = \"missing.safetensors\"\n{GOOD}"),
            "weights conf/missing.safetensors is not a file",
        ),
        (GOOD.replace("p95_ms = 50.0", "p95_ms = 50.0\nlatency = 3"), "latency"),
        ("machine = \"x\"\n".to_string(), "no [[target]]"),
        ("[[target]\nname = 1".to_string(), "not a valid budgets file"),
    ];
    for (text, want) in cases {
        let e = err(&text);
        assert!(e.starts_with("conf/budgets.toml: ") && e.contains(want), "want {want:?} in {e}");
    }
    let missing = Budgets::read(Path::new("/nonexistent/budgets.toml")).err().unwrap().to_string();
    assert!(missing.contains("/nonexistent/budgets.toml"), "{missing}");
}
