//! Shared helpers of the integration tests: where the samples are, and the bridge to the
//! independent ONNX check in Python (onnx.checker + ONNX Runtime).

use std::path::{Path, PathBuf};
use std::process::Command;

/// The repository's root.
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("tests/ has a parent").to_path_buf()
}

pub fn samples_dir() -> PathBuf {
    repo_root().join("samples")
}

/// The Python interpreter of `scripts/python-env`, from `EDGE_DEPTH_PYTHON`. In CI (`CI` set) a
/// missing interpreter is a failure, elsewhere the check is skipped with a message.
pub fn parity_python() -> Option<PathBuf> {
    match std::env::var_os("EDGE_DEPTH_PYTHON") {
        Some(p) => Some(PathBuf::from(p)),
        None if std::env::var_os("CI").is_some() => {
            panic!("EDGE_DEPTH_PYTHON is not set: run the tests through scripts/test, which sets up onnx + onnxruntime")
        }
        None => {
            eprintln!("skipping the ONNX Runtime check: EDGE_DEPTH_PYTHON not set (scripts/test sets it)");
            None
        }
    }
}

fn write_f32(path: &Path, data: &[f32]) {
    let bytes: Vec<u8> = data.iter().flat_map(|x| x.to_le_bytes()).collect();
    std::fs::write(path, bytes).expect("writing raw f32");
}

/// Runs `tests/python/onnx_parity.py` on `model` with `input` and tract's `output`; returns its
/// JSON report.
pub fn onnx_runtime_parity(python: &Path, model: &Path, input: &[f32], tract_output: &[f32]) -> serde_json::Value {
    let dir = tempfile::tempdir().expect("tempdir");
    let inp = dir.path().join("input.f32");
    let out = dir.path().join("tract.f32");
    write_f32(&inp, input);
    write_f32(&out, tract_output);
    let script = repo_root().join("tests/python/onnx_parity.py");
    let res = Command::new(python)
        .arg(&script)
        .arg("--model")
        .arg(model)
        .arg("--input")
        .arg(&inp)
        .arg("--tract-output")
        .arg(&out)
        .output()
        .expect("running the parity script");
    let stdout = String::from_utf8_lossy(&res.stdout);
    assert!(res.status.success(), "parity script failed on {}:\n{stdout}\n{}", model.display(), String::from_utf8_lossy(&res.stderr));
    serde_json::from_str(stdout.trim()).unwrap_or_else(|e| panic!("parity output is not JSON ({e}): {stdout}"))
}

/// A deterministic, non-trivial NCHW input: a real sample photo, preprocessed as the runtime does.
pub fn sample_input(width: usize, height: usize) -> Vec<f32> {
    let img = image::open(samples_dir().join("coffee.jpg")).expect("samples/coffee.jpg").to_rgb8();
    edge_depth_runtime::preprocess::Preprocess { width, height, mean: [0.0; 3], std: [1.0; 3] }.to_nchw(&img)
}
