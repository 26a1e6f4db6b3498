//! The `edge-depth` binary end to end: real model files, real images and streams, real output
//! files. Every bad-input case checks the message names the culprit and nothing partial is left.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

const BIN: &str = env!("CARGO_BIN_EXE_edge-depth");

fn samples() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../samples")
}

fn edge_depth(args: &[&str]) -> Output {
    Command::new(BIN).args(args).stdin(Stdio::null()).output().expect("running edge-depth")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Builds the tiny model at a small size once per test (about a second).
fn tiny_model(dir: &Path) -> PathBuf {
    let out = dir.join("tiny.onnx");
    let o = edge_depth(&[
        "models",
        "build",
        "--config",
        "tiny",
        "--size",
        "128x64",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "build failed: {}", stderr(&o));
    out
}

fn no_temp_files(dir: &Path) {
    if let Ok(rd) = std::fs::read_dir(dir) {
        for e in rd {
            let name = e.unwrap().file_name().to_string_lossy().into_owned();
            assert!(
                !name.ends_with(".tmp"),
                "temporary file left behind in {}: {name}",
                dir.display()
            );
        }
    }
}

#[test]
fn run_over_sample_folder_writes_depth_maps_and_summary() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let out = dir.path().join("out");
    let o = edge_depth(&[
        "run",
        "--model",
        model.to_str().unwrap(),
        "--input",
        samples().to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let records: Vec<serde_json::Value> = String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(records.len(), 4, "one record per sample image");
    for stem in ["astronaut", "chelsea", "coffee", "rocket"] {
        let depth = image::open(out.join(format!("{stem}.png"))).unwrap();
        assert!(matches!(depth, image::DynamicImage::ImageLuma16(_)), "{stem}.png is 16-bit grey");
        assert_eq!((depth.width(), depth.height()), (128, 64));
        let color = image::open(out.join(format!("{stem}_color.png"))).unwrap();
        assert_eq!(color.color(), image::ColorType::Rgb8);
    }
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["frames"], 4);
    assert_eq!(summary["skipped"], 0);
    assert!(summary["latency"]["p95_ms"].as_f64().unwrap() > 0.0);
    no_temp_files(&out);
}

#[test]
fn resize_to_source_writes_frames_at_their_own_size() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let out = dir.path().join("out");
    let input = samples().join("coffee.jpg");
    let o = edge_depth(&[
        "run",
        "--model",
        model.to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
        "--resize-to-source",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let depth = image::open(out.join("coffee.png")).unwrap();
    assert_eq!((depth.width(), depth.height()), (400, 266));
}

#[test]
fn bad_frames_are_skipped_counted_and_fail_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let input = dir.path().join("frames");
    std::fs::create_dir(&input).unwrap();
    std::fs::copy(samples().join("rocket.jpg"), input.join("a_good.jpg")).unwrap();
    std::fs::write(input.join("b_broken.jpg"), b"\xff\xd8\xff\xe0 this is not a jpeg").unwrap();
    std::fs::write(input.join("c_empty.png"), b"").unwrap();
    let out = dir.path().join("out");
    let o = edge_depth(&[
        "run",
        "--model",
        model.to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1), "bad frames make the run exit 1: {}", stderr(&o));
    let err = stderr(&o);
    assert!(err.contains("b_broken.jpg"), "{err}");
    assert!(err.contains("c_empty.png"), "{err}");
    assert!(out.join("a_good.png").exists(), "the good frame is still written");
    assert!(!out.join("b_broken.png").exists());
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["frames"], 1);
    assert_eq!(summary["skipped"], 2);
    no_temp_files(&out);
}

/// A Y4M stream (4:2:0, 64x32) of `frames` grey frames; the last one cut short when `truncate`.
fn y4m(frames: usize, truncate: bool) -> Vec<u8> {
    let (w, h) = (64usize, 32usize);
    let mut v = format!("YUV4MPEG2 W{w} H{h} F25:1 Ip A1:1 C420jpeg\n").into_bytes();
    for i in 0..frames {
        v.extend_from_slice(b"FRAME\n");
        let mut data = vec![(40 + 30 * i) as u8; w * h];
        data.extend(vec![128u8; w * h / 2]);
        if truncate && i == frames - 1 {
            data.truncate(w * h / 3);
        }
        v.extend(data);
    }
    v
}

#[test]
fn y4m_on_stdin_and_truncated_last_frame() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let out = dir.path().join("out");
    let mut child = Command::new(BIN)
        .args([
            "run",
            "--model",
            model.to_str().unwrap(),
            "--input",
            "-",
            "--output",
            out.to_str().unwrap(),
        ])
        .stdin(Stdio::piped())
        .stderr(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    {
        use std::io::Write;
        let mut stdin = child.stdin.take().unwrap();
        stdin.write_all(&y4m(3, true)).unwrap();
    }
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(out.join("frame_000000.png").exists());
    assert!(out.join("frame_000001.png").exists());
    assert!(!out.join("frame_000002.png").exists(), "the truncated frame is not written");
    let err = stderr(&o);
    assert!(
        err.contains("frame 2") || err.contains("frame_000002"),
        "names the truncated frame: {err}"
    );
    no_temp_files(&out);
}

#[test]
fn corrupt_truncated_and_foreign_model_files_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let bytes = std::fs::read(&model).unwrap();
    let truncated = dir.path().join("truncated.onnx");
    std::fs::write(&truncated, &bytes[..bytes.len() / 3]).unwrap();
    let garbage = dir.path().join("garbage.onnx");
    std::fs::write(
        &garbage,
        (0..4096u32).map(|i| ((i * 2654435761u32) >> 13) as u8).collect::<Vec<_>>(),
    )
    .unwrap();
    let empty = dir.path().join("empty.onnx");
    std::fs::write(&empty, b"").unwrap();
    let jpeg = samples().join("rocket.jpg");
    let missing = dir.path().join("missing.onnx");
    for bad in [&truncated, &garbage, &empty, &jpeg, &missing] {
        let out = dir.path().join("out");
        let o = edge_depth(&[
            "run",
            "--model",
            bad.to_str().unwrap(),
            "--input",
            samples().to_str().unwrap(),
            "--output",
            out.to_str().unwrap(),
        ]);
        assert_eq!(o.status.code(), Some(2), "{}: {}", bad.display(), stderr(&o));
        let err = stderr(&o);
        let name = bad.file_name().unwrap().to_string_lossy();
        assert!(err.contains(&*name), "error names {name}: {err}");
        assert!(!err.contains("panicked"), "{err}");
        let o = edge_depth(&["info", bad.to_str().unwrap()]);
        assert_eq!(o.status.code(), Some(2));
        assert!(stderr(&o).contains(&*name));
    }
}

#[test]
fn model_without_an_image_input_is_rejected() {
    use edge_depth_models::graph::Graph;
    let dir = tempfile::tempdir().unwrap();
    let mut g = Graph::default();
    let x = g.input("x", &[1, 1, 32, 32]);
    let y = g.node("Relu", "relu", &[&x.name], vec![], x.shape.clone());
    g.output(&y);
    let path = dir.path().join("grey_input.onnx");
    std::fs::write(&path, prost::Message::encode_to_vec(&g.into_model("grey", vec![]))).unwrap();
    let out = dir.path().join("out");
    let o = edge_depth(&[
        "run",
        "--model",
        path.to_str().unwrap(),
        "--input",
        samples().to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    let err = stderr(&o);
    assert!(
        err.contains("grey_input.onnx") && err.contains("1x1x32x32") && err.contains("1x3xHxW"),
        "{err}"
    );
}

#[test]
fn unusable_inputs_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let empty_dir = dir.path().join("no_images");
    std::fs::create_dir(&empty_dir).unwrap();
    std::fs::write(empty_dir.join("notes.txt"), "not an image").unwrap();
    let missing = dir.path().join("does_not_exist");
    let no_match = format!("{}/*.nothing", dir.path().display());
    for input in [empty_dir.to_str().unwrap(), missing.to_str().unwrap(), no_match.as_str()] {
        let out = dir.path().join("out");
        let o = edge_depth(&[
            "run",
            "--model",
            model.to_str().unwrap(),
            "--input",
            input,
            "--output",
            out.to_str().unwrap(),
        ]);
        assert_eq!(o.status.code(), Some(2), "{input}: {}", stderr(&o));
        let err = stderr(&o);
        let tail = Path::new(input).file_name().unwrap().to_string_lossy().into_owned();
        assert!(err.contains(&tail), "error names {tail}: {err}");
    }
}

#[test]
fn info_reports_counts_and_bench_reports_json() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let o = edge_depth(&["info", model.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let info: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(info["precision"], "fp32");
    assert!(info["parameters"].as_u64().unwrap() > 1_000_000);
    assert!(info["gflops"].as_f64().unwrap() > 0.0);
    assert!(info["op_histogram"]["Conv"].as_u64().unwrap() > 20);
    assert_eq!(info["normalisation"]["mean"], serde_json::json!([0.0, 0.0, 0.0]));
    let o = edge_depth(&["info", model.to_str().unwrap()]);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("parameters:") && text.contains("GFLOPs"), "{text}");
    assert!(text.contains("frames:     RGB / 255, not normalised"), "{text}");
    // The shipped weights were trained on ImageNet-normalised frames: the built model says so.
    let weights = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/weights/tiny.safetensors");
    let trained = dir.path().join("trained.onnx");
    let o = edge_depth(&[
        "models",
        "build",
        "--config",
        "tiny",
        "--weights",
        weights.to_str().unwrap(),
        "--out",
        trained.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = edge_depth(&["info", trained.to_str().unwrap()]);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("mean [0.485, 0.456, 0.406]) / std [0.229, 0.224, 0.225]"), "{text}");

    let o = edge_depth(&[
        "bench",
        "--model",
        model.to_str().unwrap(),
        "--iters",
        "3",
        "--warmup",
        "1",
        "--threads",
        "2",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let b: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    for key in
        ["median_ms", "p95_ms", "peak_rss_mb", "threads", "precision", "model", "cpu", "kernels"]
    {
        assert!(!b[key].is_null(), "bench JSON lacks {key}: {b}");
    }
    assert_eq!(b["threads"], 2);
    assert!(b["median_ms"].as_f64().unwrap() > 0.0);
}

/// `edge-depth cpu` lists the families this CPU runs; EDGE_DEPTH_KERNELS picks one of them for
/// every op (info and bench say which), and a name that is not a family, or one this CPU cannot
/// run, is an error naming the variable, never a silent fallback to another family.
#[test]
fn kernel_families_are_listed_picked_by_name_and_bad_names_refused() {
    let o = edge_depth(&["cpu", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let cpu: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let families: Vec<String> = cpu["families"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f.as_str().unwrap().to_string())
        .collect();
    assert_eq!(families.last().map(String::as_str), Some("portable"), "{cpu}");
    assert_eq!(cpu["selected"].as_str(), families.first().map(String::as_str), "{cpu}");
    assert!(!cpu["cpu"].as_str().unwrap().is_empty());
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let with = |family: &str, args: &[&str]| {
        Command::new(BIN)
            .args(args)
            .env("EDGE_DEPTH_KERNELS", family)
            .stdin(Stdio::null())
            .output()
            .unwrap()
    };
    for family in &families {
        let o = with(family, &["info", model.to_str().unwrap(), "--json"]);
        assert!(o.status.success(), "{family}: {}", stderr(&o));
        let info: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(info["kernels"].as_str(), Some(family.as_str()), "{info}");
        let o = with(family, &["cpu", "--json"]);
        assert_eq!(
            serde_json::from_slice::<serde_json::Value>(&o.stdout).unwrap()["selected"].as_str(),
            Some(family.as_str())
        );
    }
    let o = with(
        &families[0],
        &["bench", "--model", model.to_str().unwrap(), "--iters", "1", "--warmup", "0", "--json"],
    );
    let b: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(b["kernels"].as_str(), Some(families[0].as_str()), "{b}");
    for (bad, says) in [("avx3", "not a kernel family"), ("AVX2", "not a kernel family")] {
        let o = with(bad, &["info", model.to_str().unwrap()]);
        assert_eq!(o.status.code(), Some(2), "EDGE_DEPTH_KERNELS={bad}: {}", stderr(&o));
        assert!(
            stderr(&o).contains("EDGE_DEPTH_KERNELS") && stderr(&o).contains(says),
            "{}",
            stderr(&o)
        );
    }
    // x86_64 has no NEON family and aarch64 no AVX-512 one: one of them is always unsupported.
    let missing = ["neon-dotprod", "avx512vnni"]
        .into_iter()
        .find(|f| !families.iter().any(|g| g == f))
        .unwrap();
    let o = with(
        missing,
        &[
            "run",
            "--model",
            model.to_str().unwrap(),
            "--input",
            samples().to_str().unwrap(),
            "--output",
            dir.path().join("out").to_str().unwrap(),
        ],
    );
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("cannot run"), "{}", stderr(&o));
    assert!(!dir.path().join("out").join("summary.json").exists());
}

/// A reader that goes away (`edge-depth cpu --families | head -n 1` in a script) ends the command
/// quietly with success, not with a "failed printing to stdout" panic (CI once failed on that).
#[test]
fn a_closed_stdout_pipe_ends_a_report_quietly() {
    for args in
        [&["cpu", "--families"][..], &["cpu"][..], &["models", "config", "--config", "hybrid"][..]]
    {
        let mut child = Command::new(BIN)
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        // Closed before the child has started up, so its first write meets a broken pipe.
        drop(child.stdout.take());
        let o = child.wait_with_output().unwrap();
        assert!(o.status.success(), "{args:?}: {:?} {}", o.status, stderr(&o));
        assert!(!stderr(&o).contains("panicked"), "{args:?}: {}", stderr(&o));
    }
}

#[test]
fn build_rejects_bad_sizes_and_keeps_previous_output() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let before = std::fs::read(&model).unwrap();
    let o = edge_depth(&[
        "models",
        "build",
        "--config",
        "tiny",
        "--size",
        "100x64",
        "--out",
        model.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("multiple of 32"), "{}", stderr(&o));
    let o = edge_depth(&["models", "build", "--config", "huge", "--out", model.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("huge"));
    assert_eq!(
        std::fs::read(&model).unwrap(),
        before,
        "a failed build leaves the previous file intact"
    );
}

// ------------------------------------------------------------------ eval, shift, budgets

fn report_json(dir: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(dir.join("report.json")).unwrap()).unwrap()
}

#[test]
fn eval_report_survives_a_bad_frame_and_a_failed_run_keeps_it() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let input = dir.path().join("frames");
    std::fs::create_dir(&input).unwrap();
    for name in ["chelsea.jpg", "rocket.jpg"] {
        std::fs::copy(samples().join(name), input.join(name)).unwrap();
    }
    std::fs::write(input.join("corrupt.png"), b"\x89PNG\r\n\x1a\ntruncated").unwrap();
    let report = dir.path().join("report");
    let (m, r) = (model.to_str().unwrap(), report.to_str().unwrap());
    let o = edge_depth(&[
        "eval",
        "--model",
        m,
        "--reference",
        m,
        "--dataset",
        "folder",
        "--data-root",
        input.to_str().unwrap(),
        "--shift",
        "none,pencil",
        "--report",
        r,
        "--quiet",
    ]);
    assert_eq!(o.status.code(), Some(1), "a skipped frame makes the exit code 1: {}", stderr(&o));
    assert!(stderr(&o).contains("corrupt.png"), "{}", stderr(&o));
    let json = report_json(&report);
    let rows = json["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    for row in rows {
        assert_eq!(
            (row["dataset"].as_str(), row["frames"].as_u64(), row["skipped"].as_u64()),
            (Some("folder"), Some(2), Some(1))
        );
        assert!(row["gt"].is_null(), "a folder has no ground truth");
        assert_eq!(row["drift"]["abs_rel"].as_f64(), Some(0.0), "fp32 against itself");
        assert_eq!(row["drift"]["a1"].as_f64(), Some(1.0));
    }
    assert_eq!(json["skipped_frames"][0]["name"], "corrupt");
    let md = std::fs::read_to_string(report.join("report.md")).unwrap();
    assert!(md.contains("| folder | pencil | fp32 | 2 |") && md.contains("corrupt"), "{md}");
    no_temp_files(&report);

    // A run that fails (missing model) leaves the previous report as it was.
    let before = std::fs::read(report.join("report.json")).unwrap();
    let missing = dir.path().join("nope.onnx");
    let o = edge_depth(&[
        "eval",
        "--model",
        missing.to_str().unwrap(),
        "--dataset",
        "folder",
        "--data-root",
        input.to_str().unwrap(),
        "--report",
        r,
        "--quiet",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("nope.onnx"), "{}", stderr(&o));
    assert_eq!(std::fs::read(report.join("report.json")).unwrap(), before);
    // So does one whose every frame is bad.
    let bad = dir.path().join("bad");
    std::fs::create_dir(&bad).unwrap();
    std::fs::write(bad.join("x.jpg"), b"no").unwrap();
    let o = edge_depth(&[
        "eval",
        "--model",
        m,
        "--dataset",
        "folder",
        "--data-root",
        bad.to_str().unwrap(),
        "--report",
        r,
        "--quiet",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("no frame") && stderr(&o).contains("x.jpg"), "{}", stderr(&o));
    assert_eq!(std::fs::read(report.join("report.json")).unwrap(), before);
}

#[test]
fn eval_kitti_names_the_missing_file() {
    use edge_depth_eval::kitti::fixture::{self, DriveSpec};
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let root = dir.path().join("kitti");
    let drive = fixture::write_drive(&root, &DriveSpec::kitti(2)).unwrap();
    let split = root.join("test_files.txt");
    fixture::write_split(&split, &drive.entries).unwrap();
    let report = dir.path().join("report");
    let args = |gt: &'static str| {
        vec![
            "eval".to_string(),
            "--model".into(),
            model.display().to_string(),
            "--dataset".into(),
            "kitti".into(),
            "--data-root".into(),
            root.display().to_string(),
            "--split".into(),
            split.display().to_string(),
            "--gt".into(),
            gt.into(),
            "--report".into(),
            report.display().to_string(),
            "--quiet".into(),
        ]
    };
    let run = |gt| Command::new(BIN).args(args(gt)).stdin(Stdio::null()).output().unwrap();
    let o = run("velodyne");
    assert!(o.status.success(), "{}", stderr(&o));
    let json = report_json(&report);
    assert_eq!(json["rows"][0]["frames"], 2);
    assert!(json["rows"][0]["gt"]["abs_rel"].as_f64().unwrap() > 0.0);
    assert!(json["rows"][0]["drift"].is_null(), "no reference, no drift");

    let velo = drive.entries[1].velodyne_path(&root);
    std::fs::remove_file(&velo).unwrap();
    let o = run("velodyne");
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains(&velo.display().to_string()) && stderr(&o).contains("missing"),
        "{}",
        stderr(&o)
    );
    let o = edge_depth(&[
        "eval",
        "--model",
        model.to_str().unwrap(),
        "--dataset",
        "kitti",
        "--data-root",
        root.to_str().unwrap(),
        "--report",
        report.to_str().unwrap(),
    ]);
    assert!(stderr(&o).contains("--split"), "{}", stderr(&o));
}

// ------------------------------------------------------------------ render

#[test]
fn render_writes_a_kitti_set_that_eval_scores() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("scenes");
    let r = root.to_str().unwrap();
    let o = edge_depth(&[
        "render",
        "--out",
        r,
        "--sequences",
        "1",
        "--frames-per-sequence",
        "2",
        "--test-sequences",
        "1",
        "--test-frames-per-sequence",
        "3",
        "--size",
        "320x96",
        "--supersample",
        "1",
        "--seed",
        "4",
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("wrote 5 frames") && stderr(&o).contains("frames/s"),
        "{}",
        stderr(&o)
    );
    let drive = root.join("2011_09_26/2011_09_26_drive_9001_sync");
    for sub in ["image_02/data", "proj_depth/groundtruth/image_02", "velodyne_points/data"] {
        assert_eq!(std::fs::read_dir(drive.join(sub)).unwrap().count(), 3, "{sub}");
        no_temp_files(&drive.join(sub));
    }
    let img = image::open(drive.join("image_02/data/0000000002.png")).unwrap();
    assert_eq!((img.width(), img.height()), (320, 96));

    // The project's KITTI evaluation reads the set unchanged, with either ground truth.
    let model = tiny_model(dir.path());
    let split = root.join("test_files.txt");
    for gt in ["benchmark", "velodyne"] {
        let report = dir.path().join(format!("report-{gt}"));
        let o = edge_depth(&[
            "eval",
            "--model",
            model.to_str().unwrap(),
            "--dataset",
            "kitti",
            "--data-root",
            r,
            "--split",
            split.to_str().unwrap(),
            "--gt",
            gt,
            "--report",
            report.to_str().unwrap(),
            "--quiet",
        ]);
        assert!(o.status.success(), "{gt}: {}", stderr(&o));
        let row = &report_json(&report)["rows"][0];
        assert_eq!(row["frames"], 3, "{gt}: {row}");
        for m in ["abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"] {
            let v = row["gt"][m].as_f64().unwrap_or(f64::NAN);
            assert!(v.is_finite() && v >= 0.0, "{gt}: {m} = {v}");
        }
        assert!(row["gt"]["a1"].as_f64().unwrap() <= 1.0);
    }
}

#[test]
fn render_names_bad_sizes_counts_and_folders() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let o_str = out.to_str().unwrap();
    let o = edge_depth(&["render", "--out", o_str, "--size", "8x8"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("8x8"), "{}", stderr(&o));
    let o = edge_depth(&["render", "--out", o_str, "--size", "0x96"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("0x96"), "{}", stderr(&o));
    let o = edge_depth(&["render", "--out", o_str, "--sequences", "0", "--test-sequences", "0"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("nothing to render"), "{}", stderr(&o));
    let o = edge_depth(&[
        "render",
        "--out",
        o_str,
        "--threads",
        "0",
        "--sequences",
        "1",
        "--frames-per-sequence",
        "1",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--threads 0"), "{}", stderr(&o));
    assert!(!out.exists(), "nothing written after a refused argument");

    let file = dir.path().join("a-file");
    std::fs::write(&file, "x").unwrap();
    let under = file.join("scenes");
    let o = edge_depth(&[
        "render",
        "--out",
        under.to_str().unwrap(),
        "--sequences",
        "1",
        "--frames-per-sequence",
        "1",
        "--test-sequences",
        "0",
        "--quiet",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains(&under.display().to_string()), "{}", stderr(&o));
}

#[test]
fn shift_command_writes_pngs_and_reuses_the_cache() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in");
    std::fs::create_dir(&input).unwrap();
    let img = image::open(samples().join("coffee.jpg")).unwrap().thumbnail(80, 80);
    img.save(input.join("coffee.jpg")).unwrap();
    let out = dir.path().join("out");
    let (i, o_dir) = (input.to_str().unwrap(), out.to_str().unwrap());
    let o = edge_depth(&["shift", "--kind", "pencil", "--input", i, "--output", o_dir, "--quiet"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("wrote 1 image(s), reused 0"), "{}", stderr(&o));
    let sketch = image::open(out.join("coffee.png")).unwrap();
    assert_eq!(sketch.color(), image::ColorType::L8);
    let o = edge_depth(&["shift", "--kind", "pencil", "--input", i, "--output", o_dir, "--quiet"]);
    assert!(stderr(&o).contains("wrote 0 image(s), reused 1"), "{}", stderr(&o));
    // A single file as input, and a different shift regenerates.
    let file = input.join("coffee.jpg");
    let o = edge_depth(&[
        "shift",
        "--kind",
        "watercolor",
        "--input",
        file.to_str().unwrap(),
        "--output",
        o_dir,
        "--quiet",
    ]);
    assert!(stderr(&o).contains("wrote 1 image(s), reused 0"), "{}", stderr(&o));
    assert_eq!(image::open(out.join("coffee.png")).unwrap().color(), image::ColorType::Rgb8);
    no_temp_files(&out);

    // A corrupt input is skipped and named; the others are still written; the exit code is 1.
    std::fs::write(input.join("zz_corrupt.jpg"), b"\xff\xd8 not a jpeg").unwrap();
    let o = edge_depth(&["shift", "--kind", "pencil", "--input", i, "--output", o_dir, "--quiet"]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("zz_corrupt.jpg") && stderr(&o).contains("wrote 1 image(s)"),
        "{}",
        stderr(&o)
    );
    assert!(!out.join("zz_corrupt.png").exists());

    let o = edge_depth(&["shift", "--kind", "sketch", "--input", i, "--output", o_dir]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("sketch"), "{}", stderr(&o));
    let missing = dir.path().join("no-style.onnx");
    let o = edge_depth(&[
        "shift",
        "--kind",
        "style",
        "--style-model",
        missing.to_str().unwrap(),
        "--input",
        i,
        "--output",
        o_dir,
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("scripts/fetch-style-model"), "{}", stderr(&o));
}

#[test]
fn bench_budgets_reports_misses_and_fails_only_with_enforce() {
    let dir = tempfile::tempdir().unwrap();
    let budgets = dir.path().join("budgets.toml");
    // One target well within any budget, one whose budget no machine meets.
    std::fs::write(
        &budgets,
        "machine = \"test\"\niters = 3\nwarmup = 1\ndrift_frames = 2\n\n\
         [[target]]\nname = \"loose\"\nconfig = \"tiny\"\nsize = \"64x32\"\nprecision = \"fp32\"\nthreads = 1\np95_ms = 60000\n\n\
         [[target]]\nname = \"impossible\"\nconfig = \"tiny\"\nsize = \"64x32\"\nprecision = \"int8\"\nthreads = 1\np95_ms = 0.0001\n",
    )
    .unwrap();
    let report = dir.path().join("report");
    let samples = samples();
    let args = [
        "bench",
        "--budgets",
        budgets.to_str().unwrap(),
        "--dataset",
        samples.to_str().unwrap(),
        "--report",
        report.to_str().unwrap(),
    ];
    let o = edge_depth(&args);
    assert!(o.status.success(), "a miss is reported, not fatal: {}", stderr(&o));
    assert!(stderr(&o).contains("1 of 2 target(s) over budget"), "{}", stderr(&o));
    let json = report_json(&report);
    let rows = json["rows"].as_array().unwrap();
    assert_eq!(rows[0]["within_budget"], true);
    assert_eq!(rows[1]["within_budget"], false);
    assert_eq!(rows[0]["drift"]["abs_rel"].as_f64(), Some(0.0));
    let int8_drift = rows[1]["drift"]["abs_rel"].as_f64().unwrap();
    assert!(int8_drift > 0.0 && int8_drift < 0.2, "{int8_drift}");
    for r in rows {
        assert!(
            r["p50_ms"].as_f64().unwrap() > 0.0 && r["p95_ms"].as_f64() >= r["p50_ms"].as_f64()
        );
        assert!(r["p99_ms"].as_f64() >= r["p95_ms"].as_f64());
        assert!(r["peak_rss_mb"].as_f64().unwrap() > 1.0);
    }
    assert!(std::fs::read_to_string(report.join("report.md"))
        .unwrap()
        .contains("| impossible | test | tiny | 64x32 | int8 |"));
    let plot =
        image::open(report.join("drift_vs_latency.png")).expect("the plot decodes").to_rgb8();
    assert_eq!(plot.dimensions(), (720, 480));
    assert!(
        plot.pixels().any(|p| p.0 == [31, 119, 180])
            && plot.pixels().any(|p| p.0 == [255, 127, 14]),
        "both precisions drawn"
    );
    no_temp_files(&report);

    let mut enforce = args.to_vec();
    enforce.push("--enforce");
    let o = edge_depth(&enforce);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));

    std::fs::write(&budgets, "[[target]]\nname = \"x\"\n").unwrap();
    let o = edge_depth(&args);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains(&budgets.display().to_string()), "{}", stderr(&o));
}

// --- live runs: camera, preview, snapshots, display ------------------------------------------

fn has_video_devices() -> bool {
    std::fs::read_dir("/dev")
        .map(|rd| {
            rd.filter_map(|e| e.ok()).any(|e| e.file_name().to_string_lossy().starts_with("video"))
        })
        .unwrap_or(false)
}

#[test]
fn cameras_lists_devices_or_says_there_are_none() {
    let o = edge_depth(&["cameras"]);
    if has_video_devices() {
        assert!(o.status.success(), "{}", stderr(&o));
        assert!(String::from_utf8_lossy(&o.stdout).contains("/dev/video"));
    } else {
        assert_eq!(o.status.code(), Some(1));
        assert!(stderr(&o).contains("no /dev/video* devices"), "{}", stderr(&o));
    }
}

#[test]
fn camera_that_does_not_exist_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let o = edge_depth(&["--camera", "/dev/video-missing", "--model", model.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    let err = stderr(&o);
    assert!(err.contains("/dev/video-missing") && err.contains("no such device"), "{err}");
    assert!(!err.contains("panicked"), "{err}");

    // A device node that is not a camera.
    let o = edge_depth(&["--camera", "/dev/null", "--model", model.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("/dev/null: not a V4L2 device"), "{}", stderr(&o));

    let o = edge_depth(&["--camera", "/dev/video0"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--camera needs --model"), "{}", stderr(&o));
    let o = edge_depth(&[
        "--camera",
        "/dev/video0",
        "--model",
        model.to_str().unwrap(),
        "--format",
        "rgb3",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("mjpeg, yuyv, nv12"), "{}", stderr(&o));
}

/// On a board with a camera: five live frames from /dev/video0. Elsewhere: skipped, saying so.
#[test]
fn real_camera_runs_live_when_present() {
    if !Path::new("/dev/video0").exists() {
        eprintln!("skipping the real-camera test: no /dev/video0 on this machine");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let o = edge_depth(&[
        "--camera",
        "/dev/video0",
        "--model",
        model.to_str().unwrap(),
        "--max-frames",
        "5",
        "--budget-ms",
        "1000",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("5 frames"), "{}", stderr(&o));
}

#[test]
fn run_with_snapshots_shares_the_live_loop_and_loses_no_frame() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let out = dir.path().join("out");
    let snaps = dir.path().join("snaps");
    let o = edge_depth(&[
        "run",
        "--model",
        model.to_str().unwrap(),
        "--input",
        samples().to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
        "--snapshot-every",
        "2",
        "--snapshot-dir",
        snaps.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let mut names: Vec<String> = std::fs::read_dir(&snaps)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    names.sort();
    assert_eq!(names, ["hud_000002.png", "hud_000004.png"]);
    let hud = image::open(snaps.join("hud_000002.png")).unwrap();
    assert_eq!(hud.width(), 640, "two 320-pixel panes");
    for stem in ["astronaut", "chelsea", "coffee", "rocket"] {
        assert!(out.join(format!("{stem}.png")).is_file(), "{stem}.png");
    }
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!((summary["frames"].as_u64(), summary["dropped"].as_u64()), (Some(4), Some(0)));
    assert_eq!(String::from_utf8_lossy(&o.stdout).lines().count(), 4, "one JSON record per frame");
    no_temp_files(&out);
    no_temp_files(&snaps);
}

#[test]
fn display_on_something_that_is_not_a_framebuffer_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let fake = dir.path().join("fb7");
    std::fs::write(&fake, b"").unwrap();
    let o = edge_depth(&[
        "run",
        "--model",
        model.to_str().unwrap(),
        "--input",
        samples().to_str().unwrap(),
        "--display",
        fake.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("fb7") && stderr(&o).contains("not a framebuffer"),
        "{}",
        stderr(&o)
    );
}

fn sample_jpeg(name: &str) -> Vec<u8> {
    let img = image::open(samples().join(name)).unwrap().to_rgb8();
    let img = image::imageops::resize(&img, 160, 120, image::imageops::FilterType::Triangle);
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 85).encode_image(&img).unwrap();
    jpeg
}

/// Reads stderr lines until one contains `needle`; returns it. Keeps draining afterwards so the
/// child never blocks on a full pipe.
fn wait_for_line(
    stderr: std::process::ChildStderr,
    needle: &'static str,
) -> (String, std::thread::JoinHandle<String>) {
    use std::io::BufRead;
    let (tx, rx) = std::sync::mpsc::channel();
    let rest = std::thread::spawn(move || {
        let mut all = String::new();
        for line in std::io::BufReader::new(stderr).lines().map_while(|l| l.ok()) {
            if line.contains(needle) {
                let _ = tx.send(line.clone());
            }
            all.push_str(&line);
            all.push('\n');
        }
        all
    });
    let line =
        rx.recv_timeout(std::time::Duration::from_secs(60)).expect("the expected line on stderr");
    (line, rest)
}

#[test]
fn run_serve_streams_the_hud_of_a_live_stdin_stream() {
    use std::io::Write;
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let out = dir.path().join("out");
    let mut child = Command::new(BIN)
        .args([
            "run",
            "--model",
            model.to_str().unwrap(),
            "--input",
            "-",
            "--output",
            out.to_str().unwrap(),
            "--serve",
            "127.0.0.1:0",
        ])
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The source is opened (and the preview started) once the stream's first bytes are there.
    let mut stdin = child.stdin.take().unwrap();
    let frames = [sample_jpeg("rocket.jpg"), sample_jpeg("coffee.jpg")];
    stdin.write_all(&frames[0]).unwrap();
    let mut sent = 1;
    let (line, rest) = wait_for_line(child.stderr.take().unwrap(), "preview on http://");
    let url = line.split("preview on ").nth(1).unwrap().trim().trim_end_matches('/').to_owned();

    let client = std::thread::spawn(move || {
        let resp = minreq::get(format!("{url}/stream")).with_timeout(30).send_lazy().unwrap();
        assert!(resp.headers.get("content-type").unwrap().starts_with("multipart/x-mixed-replace"));
        // One part: headers up to the blank line, then Content-Length bytes of JPEG.
        let mut bytes = resp.map(|b| b.unwrap().0);
        let mut head = Vec::new();
        while !head.ends_with(b"\r\n\r\n") {
            head.push(bytes.next().unwrap());
        }
        let head = String::from_utf8_lossy(&head).to_ascii_lowercase();
        let len: usize = head
            .lines()
            .find_map(|l| l.strip_prefix("content-length:"))
            .unwrap()
            .trim()
            .parse()
            .unwrap();
        let jpeg: Vec<u8> = bytes.take(len).collect();
        image::load_from_memory(&jpeg).unwrap().to_rgb8()
    });
    // Frames arrive like a camera's, until the viewer has one (bounded: at most 200 frames).
    while !client.is_finished() && sent < 200 {
        stdin.write_all(&frames[sent % 2]).unwrap();
        stdin.flush().unwrap();
        sent += 1;
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let hud = client.join().unwrap();
    assert_eq!(hud.dimensions(), (640, 240 + 26), "camera and depth panes with the status bar");
    drop(stdin);
    let status = child.wait().unwrap();
    let err = rest.join().unwrap();
    assert!(status.success(), "{err}");
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["frames"].as_u64(), Some(sent as u64), "file streams lose no frame: {err}");
}

#[test]
fn ctrl_c_ends_a_live_run_cleanly_with_final_stats() {
    use std::io::{BufRead, Write};
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let mut child = Command::new(BIN)
        .args([
            "run",
            "--model",
            model.to_str().unwrap(),
            "--input",
            "-",
            "--budget-ms",
            "500",
            "--json",
        ])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdin = child.stdin.take().unwrap();
    stdin.write_all(&sample_jpeg("rocket.jpg")).unwrap();
    stdin.write_all(&sample_jpeg("coffee.jpg")).unwrap();
    stdin.flush().unwrap();
    // The first frame's record shows the loop is running; the stream stays open like a camera.
    let mut stdout = std::io::BufReader::new(child.stdout.take().unwrap());
    let mut first = String::new();
    stdout.read_line(&mut first).unwrap();
    let record: serde_json::Value = serde_json::from_str(&first).unwrap();
    assert_eq!(record["deadline_missed"], false);
    let kill = Command::new("kill").args(["-INT", &child.id().to_string()]).status().unwrap();
    assert!(kill.success());
    let o = child.wait_with_output().unwrap();
    drop(stdin);
    let err = stderr(&o);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("stopped from") && err.contains("deadline misses"), "{err}");
}

#[test]
fn int8_switch_is_checked_and_info_says_which_path_runs() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let q = dir.path().join("tiny.int8.onnx");
    let o = edge_depth(&[
        "calibrate",
        "--model",
        model.to_str().unwrap(),
        "--images",
        samples().to_str().unwrap(),
        "--method",
        "minmax",
        "--out",
        q.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = edge_depth(&["info", q.to_str().unwrap(), "--int8", "float"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("QDQ layers run in f32"),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
    let o = edge_depth(&["info", q.to_str().unwrap(), "--int8", "int8"]);
    let text = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(text.contains("on integer kernels") && text.contains("EdgeDepthInt8Conv"), "{text}");
    let o = edge_depth(&[
        "run",
        "--model",
        q.to_str().unwrap(),
        "--input",
        samples().to_str().unwrap(),
        "--output",
        dir.path().join("o").to_str().unwrap(),
        "--int8",
        "fast",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("expected auto, int8 or float"), "{}", stderr(&o));
}

// ---- Issue 18: no panic, no unbounded memory, no lost or overwritten data ----

/// Every file below `dir` with its bytes, for "nothing was touched" checks.
fn snapshot(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut v: Vec<(PathBuf, Vec<u8>)> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_file())
        .map(|p| (p.clone(), std::fs::read(&p).unwrap()))
        .collect();
    v.sort();
    v
}

fn photos(dir: &Path) -> PathBuf {
    let d = dir.join("photos");
    std::fs::create_dir_all(&d).unwrap();
    std::fs::copy(samples().join("rocket.jpg"), d.join("rocket.jpg")).unwrap();
    std::fs::copy(samples().join("coffee.jpg"), d.join("coffee.jpg")).unwrap();
    // A PNG whose depth map would be written under its own name.
    image::open(samples().join("chelsea.jpg")).unwrap().to_rgb8().save(d.join("cat.png")).unwrap();
    d
}

#[test]
fn row_05_output_folder_that_is_the_input_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let input = photos(dir.path());
    let before = snapshot(&input);
    let o = edge_depth(&[
        "run",
        "--model",
        model.to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--output",
        input.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("is the input folder"), "{}", stderr(&o));
    // The same folder spelled another way.
    let dotted = format!("{}/../photos/.", input.display());
    let o = edge_depth(&[
        "run",
        "--model",
        model.to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--output",
        &dotted,
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    // One image whose depth map would be written over it.
    let cat = input.join("cat.png");
    let o = edge_depth(&[
        "run",
        "--model",
        model.to_str().unwrap(),
        "--input",
        cat.to_str().unwrap(),
        "--output",
        input.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("is the input") && stderr(&o).contains("cat.png"),
        "{}",
        stderr(&o)
    );
    let o = edge_depth(&[
        "shift",
        "--kind",
        "pencil",
        "--input",
        input.to_str().unwrap(),
        "--output",
        input.to_str().unwrap(),
        "--quiet",
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("input folder"), "{}", stderr(&o));
    assert_eq!(snapshot(&input), before, "no input was touched");
}

#[test]
fn row_06_calibrate_out_that_is_the_model_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let before = std::fs::read(&model).unwrap();
    let link = dir.path().join("same.onnx");
    std::os::unix::fs::symlink(&model, &link).unwrap();
    for out in [&model, &link] {
        let o = edge_depth(&[
            "calibrate",
            "--model",
            model.to_str().unwrap(),
            "--images",
            samples().to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
        let err = stderr(&o);
        assert!(err.contains("is the model") && err.contains("tiny.onnx"), "{err}");
    }
    assert_eq!(std::fs::read(&model).unwrap(), before);
}

#[test]
fn row_08_outputs_naming_a_fifo_or_device_are_refused() {
    use std::os::unix::fs::FileTypeExt;
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let fifo = dir.path().join("pipe");
    assert!(Command::new("mkfifo").arg(&fifo).status().unwrap().success());
    // A character device of our own (as root); /dev/null itself is never put at risk.
    let dev = dir.path().join("nulldev");
    let have_dev =
        Command::new("mknod").arg(&dev).args(["c", "1", "3"]).status().is_ok_and(|s| s.success());
    let mut targets = vec![(fifo.clone(), "FIFO")];
    if have_dev {
        targets.push((dev.clone(), "character device"));
    }
    for (target, kind) in &targets {
        let t = target.to_str().unwrap();
        for args in [
            vec!["models", "build", "--config", "tiny", "--size", "64x32", "--out", t],
            vec![
                "calibrate",
                "--model",
                model.to_str().unwrap(),
                "--images",
                samples().to_str().unwrap(),
                "--out",
                t,
            ],
            vec![
                "run",
                "--model",
                model.to_str().unwrap(),
                "--input",
                samples().to_str().unwrap(),
                "--output",
                t,
            ],
        ] {
            let o = edge_depth(&args);
            assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stderr(&o));
            assert!(
                stderr(&o).contains(kind) && stderr(&o).contains(t),
                "{args:?}: {}",
                stderr(&o)
            );
        }
    }
    assert!(std::fs::metadata(&fifo).unwrap().file_type().is_fifo(), "the FIFO is still a FIFO");
    if have_dev {
        assert!(std::fs::metadata(&dev).unwrap().file_type().is_char_device());
    }
}

#[test]
fn row_09_a_second_run_into_the_same_folder_is_refused() {
    use std::io::Write;
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let out = dir.path().join("out");
    // The first run reads a stream that stays open, so it is still writing when the second starts.
    let mut first = Command::new(BIN)
        .args([
            "run",
            "--model",
            model.to_str().unwrap(),
            "--input",
            "-",
            "--output",
            out.to_str().unwrap(),
        ])
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdin = first.stdin.take().unwrap();
    stdin.write_all(&y4m(1, false)).unwrap();
    stdin.flush().unwrap();
    let lock = out.join(".edge-depth.lock");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    while !out.join("frame_000000.png").exists() && std::time::Instant::now() < deadline {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    assert!(lock.exists(), "the running run holds the folder's lock");
    let o = edge_depth(&[
        "run",
        "--model",
        model.to_str().unwrap(),
        "--input",
        samples().to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(
        err.contains("another edge-depth run")
            && err.contains(&format!("pid {}", first.id()))
            && err.contains("out"),
        "{err}"
    );
    assert!(!out.join("rocket.png").exists(), "the second run wrote nothing");
    drop(stdin);
    let o = first.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(!lock.exists(), "the lock goes with the run");
    // Now the folder is free again.
    let o = edge_depth(&[
        "run",
        "--model",
        model.to_str().unwrap(),
        "--input",
        samples().join("rocket.jpg").to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
}

#[test]
fn row_07_inputs_whose_outputs_collide_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let rocket = std::fs::read(samples().join("rocket.jpg")).unwrap();
    for (case, files) in
        [("same_stem", ["a.jpg", "a.png"]), ("color_suffix", ["b.jpg", "b_color.jpg"])]
    {
        let input = dir.path().join(case);
        std::fs::create_dir(&input).unwrap();
        for f in files {
            if f.ends_with(".png") {
                image::load_from_memory(&rocket).unwrap().save(input.join(f)).unwrap();
            } else {
                std::fs::write(input.join(f), &rocket).unwrap();
            }
        }
        let out = dir.path().join(format!("{case}_out"));
        let o = edge_depth(&[
            "run",
            "--model",
            model.to_str().unwrap(),
            "--input",
            input.to_str().unwrap(),
            "--output",
            out.to_str().unwrap(),
        ]);
        assert_eq!(o.status.code(), Some(2), "{case}: {}", stderr(&o));
        let err = stderr(&o);
        assert!(
            err.contains(files[0]) && err.contains(files[1]) && err.contains("would both write"),
            "{case}: {err}"
        );
        assert!(
            std::fs::read_dir(&out).map(|d| d.count()).unwrap_or(0) == 0,
            "{case}: nothing written"
        );
    }
}

#[test]
fn row_10_odd_file_names_are_ordinary_frames() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let input = dir.path().join("odd");
    std::fs::create_dir(&input).unwrap();
    for name in ["a.jpg", "we\"ird\\q.jpg", "z.jpg"] {
        std::fs::copy(samples().join("rocket.jpg"), input.join(name)).unwrap();
    }
    let out = dir.path().join("out");
    let o = edge_depth(&[
        "run",
        "--model",
        model.to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(out.join("we\"ird\\q.png").exists());
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["frames"], 3);
    let names: Vec<String> = String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["name"]
                .as_str()
                .unwrap()
                .to_owned()
        })
        .collect();
    assert_eq!(names, ["a", "we\"ird\\q", "z"]);
}

#[test]
fn row_13_temporaries_of_a_killed_run_are_removed_and_file_size_limits_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let out = dir.path().join("out");
    std::fs::create_dir(&out).unwrap();
    // What SIGKILL leaves: a temporary of a process that is gone (no pid is this high).
    std::fs::write(out.join(".edge-depth-99999999-4.tmp"), b"half a png").unwrap();
    let input = samples().join("rocket.jpg");
    let o = edge_depth(&[
        "run",
        "--model",
        model.to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("removed 1 temporary file"), "{}", stderr(&o));
    no_temp_files(&out);

    // `ulimit -f`: the write fails with a message instead of SIGXFSZ killing the process.
    let limited = dir.path().join("limited");
    let script = format!(
        "ulimit -f 1; exec {BIN} run --model {} --input {} --output {} --resize-to-source",
        model.display(),
        input.display(),
        limited.display()
    );
    let o = Command::new("bash").args(["-c", &script]).output().unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("File too large") && stderr(&o).contains("rocket"),
        "{}",
        stderr(&o)
    );
    no_temp_files(&limited);
}

/// A folder of `n` small PNG frames (fast to decode, so a run over it takes a few seconds).
fn many_frames(dir: &Path, n: usize) -> PathBuf {
    let d = dir.join("many");
    std::fs::create_dir_all(&d).unwrap();
    let img = image::imageops::resize(
        &image::open(samples().join("rocket.jpg")).unwrap().to_rgb8(),
        128,
        64,
        image::imageops::FilterType::Triangle,
    );
    let mut png = std::io::Cursor::new(Vec::new());
    img.write_to(&mut png, image::ImageFormat::Png).unwrap();
    for i in 0..n {
        std::fs::write(d.join(format!("{i:05}.png")), png.get_ref()).unwrap();
    }
    d
}

#[test]
fn row_14_sigint_and_sigterm_end_a_file_run_with_a_stopped_summary() {
    use std::io::BufRead;
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let input = many_frames(dir.path(), 2000);
    for (signal, code) in [("INT", 130), ("TERM", 143)] {
        let out = dir.path().join(format!("out_{signal}"));
        let mut child = Command::new(BIN)
            .args([
                "run",
                "--model",
                model.to_str().unwrap(),
                "--input",
                input.to_str().unwrap(),
                "--output",
                out.to_str().unwrap(),
                "--json",
            ])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let mut stdout = std::io::BufReader::new(child.stdout.take().unwrap());
        let mut first = String::new();
        stdout.read_line(&mut first).unwrap();
        assert!(first.contains("\"name\""), "a first record: {first}");
        assert!(Command::new("kill")
            .args([&format!("-{signal}"), &child.id().to_string()])
            .status()
            .unwrap()
            .success());
        let mut rest = String::new();
        std::io::Read::read_to_string(&mut stdout, &mut rest).unwrap();
        let o = child.wait_with_output().unwrap();
        assert_eq!(o.status.code(), Some(code), "SIG{signal}: {}", stderr(&o));
        let summary: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
        assert_eq!(summary["stopped"], format!("SIG{signal}"));
        let frames = summary["frames"].as_u64().unwrap() as usize;
        assert!((1..2000).contains(&frames), "stopped early: {frames}");
        // Every frame counted is whole on disk; none after it was started.
        let pngs = std::fs::read_dir(&out)
            .unwrap()
            .filter(|e| e.as_ref().unwrap().file_name().to_string_lossy().ends_with("_color.png"))
            .count();
        assert_eq!(pngs, frames);
        assert_eq!(1 + rest.lines().count(), frames, "one record per written frame");
        assert!(stderr(&o).contains(&format!("stopped by SIG{signal}")), "{}", stderr(&o));
        no_temp_files(&out);
    }
}

/// A foreign model: `x` [1, 3, H, W] -> a 1x1 conv averaging the channels -> `tail` ops -> output.
fn averaging_model(dir: &Path, name: &str, input: &[usize], tail: &[&str]) -> PathBuf {
    use edge_depth_models::graph::{Attr, Graph};
    let mut g = Graph::default();
    let x = g.input("x", input);
    let w = g.weight("w", &[1, 3, 1, 1], vec![1.0 / 3.0; 3]);
    let mut shape = input.to_vec();
    if shape.len() > 1 {
        shape[1] = 1;
    }
    let mut y = g.node(
        "Conv",
        "head",
        &[&x.name, &w.name],
        vec![("kernel_shape", Attr::Ints(vec![1, 1]))],
        shape.clone(),
    );
    for op in tail {
        y = match *op {
            "Zero" => {
                let zero = g.scalar("zero", 0.0);
                g.node("Mul", "times_zero", &[&y.name, &zero.name], vec![], shape.clone())
            }
            op => g.node(op, &op.to_lowercase(), &[&y.name], vec![], shape.clone()),
        };
    }
    g.output(&y);
    let path = dir.join(name);
    std::fs::write(&path, prost::Message::encode_to_vec(&g.into_model(name, vec![]))).unwrap();
    path
}

#[test]
fn row_01_a_style_model_that_is_not_one_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let out = dir.path().join("styled");
    let o = edge_depth(&[
        "shift",
        "--kind",
        "style",
        "--style-model",
        model.to_str().unwrap(),
        "--input",
        samples().join("rocket.jpg").to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
        "--quiet",
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(
        err.contains("tiny.onnx")
            && err.contains("not a style-transfer network")
            && !err.contains("panicked"),
        "{err}"
    );
}

#[test]
fn row_03_huge_inputs_are_refused_before_any_allocation() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let rocket = samples().join("rocket.jpg");
    // 2^40 per side on 64-bit targets, 2^24 on 32-bit ones (armv7): either way the element
    // count wraps the platform's usize.
    let huge = 1usize << (usize::BITS / 2 + 8);
    for (name, dims) in
        [("wide.onnx", [1, 3, 100_000, 100_000]), ("wrapping.onnx", [1, 3, huge, huge])]
    {
        let model = averaging_model(dir.path(), name, &dims, &[]);
        for args in [
            vec!["info", model.to_str().unwrap()],
            vec![
                "run",
                "--model",
                model.to_str().unwrap(),
                "--input",
                rocket.to_str().unwrap(),
                "--output",
                out.to_str().unwrap(),
            ],
            vec!["bench", "--model", model.to_str().unwrap()],
        ] {
            let o = edge_depth(&args);
            assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stderr(&o));
            let err = stderr(&o);
            assert!(
                err.contains(name)
                    && err.contains("more than the")
                    && !err.contains("memory allocation"),
                "{args:?}: {err}"
            );
        }
    }
    let model = tiny_model(dir.path());
    for size in ["100000x100000", "1099511627776x1099511627776"] {
        let o = edge_depth(&[
            "run",
            "--model",
            model.to_str().unwrap(),
            "--size",
            size,
            "--input",
            rocket.to_str().unwrap(),
            "--output",
            out.to_str().unwrap(),
        ]);
        assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
        assert!(stderr(&o).contains("larger than"), "{}", stderr(&o));
    }
}

#[test]
fn row_04_a_device_as_input_is_refused_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let out = dir.path().join("out");
    let started = std::time::Instant::now();
    let o = edge_depth(&[
        "run",
        "--model",
        model.to_str().unwrap(),
        "--input",
        "/dev/zero",
        "--output",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("/dev/zero") && stderr(&o).contains("character device"),
        "{}",
        stderr(&o)
    );
    assert!(started.elapsed() < std::time::Duration::from_secs(60));
}

#[test]
fn row_17_a_stream_of_markers_and_a_million_dimensions_stay_short() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let markers = dir.path().join("markers.mjpeg");
    std::fs::write(&markers, [0xFFu8, 0xD8].repeat(10_000)).unwrap();
    let out = dir.path().join("out");
    let o = edge_depth(&[
        "run",
        "--model",
        model.to_str().unwrap(),
        "--input",
        markers.to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let lines = stderr(&o).lines().count();
    assert!(lines < 110, "{lines} stderr lines");
    let json = std::fs::read(out.join("summary.json")).unwrap();
    assert!(json.len() < 64 * 1024, "summary.json is {} bytes", json.len());
    let summary: serde_json::Value = serde_json::from_slice(&json).unwrap();
    assert_eq!(summary["skipped"], 10_000);
    assert_eq!(summary["skipped_reasons"].as_array().unwrap().len(), 100);

    let many = averaging_model(dir.path(), "many_dims.onnx", &vec![1; 1_000_000], &[]);
    let o = edge_depth(&["info", many.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    let err = stderr(&o);
    assert!(
        err.len() < 4096 && err.contains("many_dims.onnx") && err.contains("1000000 dimensions"),
        "{} bytes: {}",
        err.len(),
        &err[..err.len().min(300)]
    );
}

#[test]
fn row_18_nan_infinite_and_negative_model_outputs_are_reported() {
    let dir = tempfile::tempdir().unwrap();
    let rocket = samples().join("rocket.jpg");
    for (name, tail, what) in [
        ("nan.onnx", &["Neg", "Sqrt"][..], "NaN"),
        ("inf.onnx", &["Zero", "Reciprocal"][..], "infinite"),
        ("negative.onnx", &["Neg"][..], "negative"),
    ] {
        let model = averaging_model(dir.path(), name, &[1, 3, 32, 32], tail);
        let out = dir.path().join(format!("out_{name}"));
        let o = edge_depth(&[
            "run",
            "--model",
            model.to_str().unwrap(),
            "--input",
            rocket.to_str().unwrap(),
            "--output",
            out.to_str().unwrap(),
            "--json",
        ]);
        assert_eq!(o.status.code(), Some(1), "{name}: {}", stderr(&o));
        let err = stderr(&o);
        assert!(
            err.contains("not an inverse-depth map")
                && err.contains(what)
                && err.contains("rocket"),
            "{name}: {err}"
        );
        assert!(
            !out.join("rocket.png").exists() && o.stdout.is_empty(),
            "{name}: nothing is claimed for the frame"
        );
        let summary: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
        assert_eq!(
            (summary["frames"].as_u64(), summary["skipped"].as_u64()),
            (Some(0), Some(1)),
            "{name}"
        );
    }
    // A valid map whose median pixel is infinitely far (inverse depth 0): no made-up 1000000 m.
    let model = averaging_model(dir.path(), "sky.onnx", &[1, 3, 32, 32], &["Zero"]);
    let out = dir.path().join("out_sky");
    let o = edge_depth(&[
        "run",
        "--model",
        model.to_str().unwrap(),
        "--input",
        rocket.to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let record: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(record["depth_median_m"].is_null(), "{record}");
}

#[test]
fn row_20_errors_say_what_is_wrong() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let afile = dir.path().join("afile");
    std::fs::write(&afile, b"x").unwrap();
    let rocket = samples().join("rocket.jpg");
    let o = edge_depth(&[
        "run",
        "--model",
        model.to_str().unwrap(),
        "--input",
        rocket.to_str().unwrap(),
        "--output",
        afile.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    let err = stderr(&o);
    assert!(
        err.contains("afile: output path exists and is a regular file, not a folder")
            && !err.contains("os error"),
        "{err}"
    );

    let o = edge_depth(&[
        "run",
        "--model",
        model.to_str().unwrap(),
        "--input",
        rocket.to_str().unwrap(),
        "--serve",
        "18080",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("HOST:PORT"), "{}", stderr(&o));

    let flat = averaging_model(dir.path(), "zero_height.onnx", &[1, 3, 0, 32], &[]);
    let o = edge_depth(&["info", flat.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("zero_height.onnx")
            && stderr(&o).contains("1x3x0x32")
            && stderr(&o).contains("zero"),
        "{}",
        stderr(&o)
    );

    let o = edge_depth(&["--model", model.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("error:") && stderr(&o).contains("--camera"), "{}", stderr(&o));

    // A model whose only conv is the depth head: the message names the switch that quantizes it.
    let head = averaging_model(dir.path(), "head_only.onnx", &[1, 3, 32, 32], &["Relu"]);
    let o = edge_depth(&[
        "calibrate",
        "--model",
        head.to_str().unwrap(),
        "--images",
        samples().to_str().unwrap(),
        "--out",
        dir.path().join("q.onnx").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--quantize-head"), "{}", stderr(&o));
}

/// A live `run` reading JPEGs from stdin with the preview on; returns (child, stdin, URL host:port,
/// the stderr collector). The stream stays open until the caller drops stdin.
fn serving_run(
    model: &Path,
) -> (std::process::Child, std::process::ChildStdin, String, std::thread::JoinHandle<String>) {
    use std::io::Write;
    let mut child = Command::new(BIN)
        .args([
            "run",
            "--model",
            model.to_str().unwrap(),
            "--input",
            "-",
            "--serve",
            "127.0.0.1:0",
            "--budget-ms",
            "1000",
        ])
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdin = child.stdin.take().unwrap();
    stdin.write_all(&sample_jpeg("rocket.jpg")).unwrap();
    stdin.flush().unwrap();
    let (line, rest) = wait_for_line(child.stderr.take().unwrap(), "preview on http://");
    let addr =
        line.split("preview on http://").nth(1).unwrap().trim().trim_end_matches('/').to_owned();
    (child, stdin, addr, rest)
}

fn proc_status(pid: u32, field: &str) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    status
        .lines()
        .find_map(|l| l.strip_prefix(field))
        .unwrap()
        .split_whitespace()
        .next()
        .unwrap()
        .parse()
        .unwrap()
}

fn open_fds(pid: u32) -> usize {
    std::fs::read_dir(format!("/proc/{pid}/fd")).unwrap().count()
}

#[test]
fn row_02_an_endless_header_line_does_not_grow_the_preview() {
    use std::io::{Read, Write};
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let (mut child, stdin, addr, rest) = serving_run(&model);
    let rss_before = proc_status(child.id(), "VmRSS:");
    let mut sock = std::net::TcpStream::connect(&addr).unwrap();
    sock.set_write_timeout(Some(std::time::Duration::from_secs(10))).unwrap();
    sock.set_read_timeout(Some(std::time::Duration::from_secs(10))).unwrap();
    sock.write_all(b"GET / HTTP/1.1\r\nX-Long: ").unwrap();
    // Up to 256 MiB of one header line; the server must stop reading long before.
    let chunk = vec![b'a'; 1 << 20];
    let mut sent = 0usize;
    while sent < 256 << 20 {
        match sock.write(&chunk) {
            Ok(n) => sent += n,
            Err(_) => break,
        }
    }
    assert!(sent < 64 << 20, "the server kept reading: {sent} bytes");
    let mut answer = Vec::new();
    let _ = sock.read_to_end(&mut answer);
    let answer = String::from_utf8_lossy(&answer);
    assert!(answer.is_empty() || answer.starts_with("HTTP/1.1 431"), "{answer}");
    let rss_after = proc_status(child.id(), "VmRSS:");
    assert!(rss_after < rss_before + 32 * 1024, "RSS {rss_before} kB -> {rss_after} kB");
    // Still serving.
    let page = minreq::get(format!("http://{addr}/")).with_timeout(20).send().unwrap();
    assert_eq!(page.status_code, 200);
    drop(stdin);
    let _ = child.wait();
    let _ = rest.join();
}

#[test]
fn row_15_slowloris_keeps_threads_and_descriptors_bounded() {
    use std::io::Write;
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let (mut child, stdin, addr, rest) = serving_run(&model);
    let pid = child.id();
    let (threads_before, fds_before) = (proc_status(pid, "Threads:"), open_fds(pid));
    // 300 connections, each trickling a byte every 500 ms for 4 s.
    let mut socks: Vec<std::net::TcpStream> =
        (0..300).filter_map(|_| std::net::TcpStream::connect(&addr).ok()).collect();
    let (mut max_threads, mut max_fds) = (0, 0);
    for round in 0..8 {
        for s in &mut socks {
            let _ = s.write_all(&[b"GET / HTTP/1.1\r\n"[round % 16]]);
        }
        max_threads = max_threads.max(proc_status(pid, "Threads:"));
        max_fds = max_fds.max(open_fds(pid));
        std::thread::sleep(std::time::Duration::from_millis(500));
    }
    assert!(max_threads <= threads_before + 1, "threads {threads_before} -> {max_threads}");
    // The listener's queue and the pool's connections, nothing per attacker.
    assert!(max_fds <= fds_before + 16 + 8 + 4, "descriptors {fds_before} -> {max_fds}");
    // Every trickling connection was answered (503, 408) or closed by the deadline.
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
    for s in &mut socks {
        s.set_read_timeout(Some(
            deadline
                .saturating_duration_since(std::time::Instant::now())
                .max(std::time::Duration::from_millis(10)),
        ))
        .unwrap();
        let mut buf = Vec::new();
        let r = std::io::Read::read_to_end(s, &mut buf);
        assert!(
            r.is_ok() || r.as_ref().is_err_and(|e| e.kind() == std::io::ErrorKind::ConnectionReset),
            "a connection still open after the deadline: {r:?}"
        );
    }
    drop(socks);
    let page = minreq::get(format!("http://{addr}/")).with_timeout(20).send().unwrap();
    assert_eq!(page.status_code, 200);
    drop(stdin);
    let _ = child.wait();
    let _ = rest.join();
}

#[test]
fn row_11_a_model_with_external_data_loads_and_runs_like_the_inline_one() {
    let dir = tempfile::tempdir().unwrap();
    let inline = averaging_model(dir.path(), "inline.onnx", &[1, 3, 32, 32], &["Relu"]);
    // The same graph with its weight in `weights.bin`, as onnx.save(..., save_as_external_data=True) writes it.
    let mut proto: tract_onnx::pb::ModelProto =
        prost::Message::decode(std::fs::read(&inline).unwrap().as_slice()).unwrap();
    let graph = proto.graph.as_mut().unwrap();
    let w = graph.initializer.iter_mut().find(|t| t.name == "w").unwrap();
    let bytes = std::mem::take(&mut w.raw_data);
    std::fs::write(dir.path().join("weights.bin"), [vec![7u8; 16], bytes.clone()].concat())
        .unwrap();
    w.data_location = Some(tract_onnx::pb::tensor_proto::DataLocation::External as i32);
    for (key, value) in [
        ("location", "weights.bin".to_string()),
        ("offset", "16".into()),
        ("length", bytes.len().to_string()),
    ] {
        w.external_data.push(tract_onnx::pb::StringStringEntryProto { key: key.into(), value });
    }
    let external = dir.path().join("external.onnx");
    std::fs::write(&external, prost::Message::encode_to_vec(&proto)).unwrap();
    let rocket = samples().join("rocket.jpg");
    let mut depth = Vec::new();
    for model in [&inline, &external] {
        let out = dir.path().join(format!("out_{}", model.file_stem().unwrap().to_string_lossy()));
        let o = edge_depth(&[
            "run",
            "--model",
            model.to_str().unwrap(),
            "--input",
            rocket.to_str().unwrap(),
            "--output",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}: {}", model.display(), stderr(&o));
        depth.push(std::fs::read(out.join("rocket.png")).unwrap());
        assert!(edge_depth(&["info", model.to_str().unwrap()]).status.success());
    }
    assert_eq!(depth[0], depth[1], "the same weights give the same depth map");
    // The data file gone: the error names the model, the tensor and the file.
    std::fs::remove_file(dir.path().join("weights.bin")).unwrap();
    let o = edge_depth(&["info", external.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    let err = stderr(&o);
    assert!(
        err.contains("external.onnx") && err.contains("\"w\"") && err.contains("weights.bin"),
        "{err}"
    );
}

/// `calibrate --weight-bits` takes 8 or 6; anything else is refused before any work, naming
/// the flag, and writes nothing.
#[test]
fn calibrate_refuses_a_weight_width_it_has_no_kernels_for() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let out = dir.path().join("q.onnx");
    for bits in ["7", "16", "0"] {
        let o = edge_depth(&[
            "calibrate",
            "--model",
            model.to_str().unwrap(),
            "--images",
            samples().to_str().unwrap(),
            "--weight-bits",
            bits,
            "--out",
            out.to_str().unwrap(),
        ]);
        assert_eq!(o.status.code(), Some(2), "{bits}: {}", stderr(&o));
        assert!(stderr(&o).contains(&format!("--weight-bits {bits}: 8 or 6")), "{}", stderr(&o));
        assert!(!out.exists());
    }
}
