//! Shifted sets on disk: outputs named after their inputs, the manifest cache (reuse with the
//! same parameters, regenerate with others), corrupt inputs skipped, and the style network run
//! through tract against ONNX Runtime when both are set up.

use std::path::{Path, PathBuf};
use std::process::Command;

use edge_depth_eval::shift::set::{shift_set, ShiftManifest, Shifter, MANIFEST};
use edge_depth_eval::shift::style::{default_model_path, StyleChoice, StyleNet};
use edge_depth_eval::shift::ShiftKind;

fn samples() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../samples")
}

/// Two real photos, downsized so the filter runs fast, and one corrupt "image".
fn inputs(dir: &Path) -> PathBuf {
    let input = dir.join("in");
    std::fs::create_dir_all(&input).unwrap();
    for name in ["chelsea", "rocket"] {
        let img = image::open(samples().join(format!("{name}.jpg"))).unwrap().thumbnail(96, 96);
        img.save(input.join(format!("{name}.jpg"))).unwrap();
    }
    std::fs::write(input.join("broken.png"), b"\x89PNG\r\n\x1a\nnot really").unwrap();
    input
}

fn manifest(dir: &Path) -> ShiftManifest {
    serde_json::from_slice(&std::fs::read(dir.join(MANIFEST)).unwrap()).unwrap()
}

#[test]
fn shift_set_writes_pngs_and_reuses_them_until_the_parameters_change() {
    let dir = tempfile::tempdir().unwrap();
    let input = inputs(dir.path());
    let out = dir.path().join("out");
    let water = Shifter::new(ShiftKind::Watercolor, None, StyleChoice::Cycle, 1).unwrap();
    let first = shift_set(&water, &input, &out, &mut |_, _| {}).unwrap();
    assert_eq!(first.written.len(), 2);
    assert_eq!(first.skipped.len(), 1);
    assert!(first.skipped[0].0.ends_with("broken.png"), "{:?}", first.skipped);
    let chelsea = image::open(out.join("chelsea.png")).unwrap();
    assert_eq!(chelsea.color(), image::ColorType::Rgb8);
    let original = image::open(input.join("chelsea.jpg")).unwrap().to_rgb8();
    assert_eq!(chelsea.to_rgb8(), edge_depth_eval::shift::watercolor(&original));
    let m = manifest(&out);
    assert_eq!(m.params["sigma_s"], 60.0);
    assert_eq!(m.images.len(), 2, "only images on disk are listed");

    // Same parameters: nothing rewritten (the file's mtime stays).
    let before = std::fs::metadata(out.join("chelsea.png")).unwrap().modified().unwrap();
    let again = shift_set(&water, &input, &out, &mut |_, _| {}).unwrap();
    assert_eq!((again.written.len(), again.reused.len()), (0, 2));
    assert_eq!(std::fs::metadata(out.join("chelsea.png")).unwrap().modified().unwrap(), before);

    // A changed source is regenerated, the other reused.
    let rocket = image::open(samples().join("rocket.jpg")).unwrap().thumbnail(64, 64);
    rocket.save(input.join("rocket.jpg")).unwrap();
    let changed = shift_set(&water, &input, &out, &mut |_, _| {}).unwrap();
    assert_eq!((changed.written.len(), changed.reused.len()), (1, 1));
    assert_eq!(image::open(out.join("rocket.png")).unwrap().width(), 64);

    // Different parameters (another shift into the same folder): everything regenerated, grey.
    let pencil = Shifter::new(ShiftKind::Pencil, None, StyleChoice::Cycle, 1).unwrap();
    let p = shift_set(&pencil, &input, &out, &mut |_, _| {}).unwrap();
    assert_eq!((p.written.len(), p.reused.len()), (2, 0));
    assert_eq!(image::open(out.join("chelsea.png")).unwrap().color(), image::ColorType::L8);
    assert_eq!(manifest(&out).params["shift"], "pencil");
    let leftovers: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

#[test]
fn missing_style_network_names_the_setup_script() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("multistyle26.onnx");
    let err = Shifter::new(ShiftKind::Style, Some(&missing), StyleChoice::Cycle, 1)
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains(&missing.display().to_string()) && err.contains("scripts/fetch-style-model"),
        "{err}"
    );
}

/// The style network from `scripts/fetch-style-model` (EDGE_DEPTH_STYLE_MODEL, set by
/// scripts/test), run through tract and compared with ONNX Runtime on a real photo.
#[test]
fn style_network_in_tract_agrees_with_onnx_runtime() {
    let (Some(model), Some(python)) =
        (std::env::var_os("EDGE_DEPTH_STYLE_MODEL"), std::env::var_os("EDGE_DEPTH_PYTHON"))
    else {
        assert!(
            std::env::var_os("CI").is_none(),
            "EDGE_DEPTH_STYLE_MODEL / EDGE_DEPTH_PYTHON not set: run through scripts/test"
        );
        eprintln!("skipping: EDGE_DEPTH_STYLE_MODEL or EDGE_DEPTH_PYTHON not set (scripts/test sets them); default {}", default_model_path().display());
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    // 150x99: not a multiple of 4 either way, so the reflect padding and crop are exercised.
    let img = image::open(samples().join("chelsea.jpg"))
        .unwrap()
        .resize_exact(150, 99, image::imageops::FilterType::Triangle)
        .to_rgb8();
    let input = dir.path().join("in.png");
    img.save(&input).unwrap();
    let net = StyleNet::load(Path::new(&model), 1).unwrap();
    let ours = net.stylize(&img, 7).unwrap();
    assert_eq!(ours.dimensions(), (150, 99));
    let ours_path = dir.path().join("tract.png");
    ours.save(&ours_path).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/style_reference.py");
    let out = Command::new(python)
        .arg(&script)
        .arg(&model)
        .arg(&input)
        .arg("7")
        .arg(&ours_path)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let psnr: f64 = stdout.trim().parse().unwrap();
    assert!(psnr >= 40.0, "tract vs ONNX Runtime PSNR {psnr} dB");
    // And it is a real texture change: far from the photo.
    let diff: f64 = img
        .as_raw()
        .iter()
        .zip(ours.as_raw())
        .map(|(a, b)| (*a as f64 - *b as f64).abs())
        .sum::<f64>()
        / img.as_raw().len() as f64;
    assert!(diff > 20.0, "mean |stylized - photo| = {diff}");
}
