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
            eprintln!(
                "skipping the ONNX Runtime check: EDGE_DEPTH_PYTHON not set (scripts/test sets it)"
            );
            None
        }
    }
}

fn write_f32(path: &Path, data: &[f32]) {
    let bytes: Vec<u8> = data.iter().flat_map(|x| x.to_le_bytes()).collect();
    std::fs::write(path, bytes).expect("writing raw f32");
}

/// How ONNX Runtime runs a file for a comparison.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ort {
    /// Its default session: full graph optimisation, QDQ fused into its int8 kernels. On x86 CPUs
    /// without VNNI those sum u8 x s8 pairs in saturating 16 bits (`vpmaddubsw`), so for QDQ
    /// files this is not an exact oracle there: use it on float files only.
    Optimized,
    /// No graph optimisation: every Q/DQ node runs by itself around float ops, which is the
    /// file's QDQ semantics on every CPU (float rounding aside).
    AsWritten,
}

/// Runs `tests/python/onnx_parity.py` on `model` with `input` and tract's `output`; returns its
/// JSON report. For float files (see [`Ort`]).
pub fn onnx_runtime_parity(
    python: &Path,
    model: &Path,
    input: &[f32],
    tract_output: &[f32],
) -> serde_json::Value {
    onnx_runtime_parity_as(python, model, input, tract_output, Ort::Optimized)
}

/// [`onnx_runtime_parity`] with ONNX Runtime run as `mode` says.
pub fn onnx_runtime_parity_as(
    python: &Path,
    model: &Path,
    input: &[f32],
    tract_output: &[f32],
    mode: Ort,
) -> serde_json::Value {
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
        .args(if mode == Ort::AsWritten { &["--as-written"][..] } else { &[] })
        .output()
        .expect("running the parity script");
    let stdout = String::from_utf8_lossy(&res.stdout);
    assert!(
        res.status.success(),
        "parity script failed on {}:\n{stdout}\n{}",
        model.display(),
        String::from_utf8_lossy(&res.stderr)
    );
    serde_json::from_str(stdout.trim())
        .unwrap_or_else(|e| panic!("parity output is not JSON ({e}): {stdout}"))
}

/// The float64 QDQ semantics of a small graph (`tests/python/qdq_reference.py`): an oracle
/// that does not depend on the CPU. Returns the output's values.
pub fn qdq_reference(python: &Path, model: &Path, input: &[f32]) -> Vec<f64> {
    let dir = tempfile::tempdir().expect("tempdir");
    let (inp, out) = (dir.path().join("input.f32"), dir.path().join("reference.f64"));
    write_f32(&inp, input);
    let res = Command::new(python)
        .arg(repo_root().join("tests/python/qdq_reference.py"))
        .args([
            "--model".as_ref(),
            model.as_os_str(),
            "--input".as_ref(),
            inp.as_os_str(),
            "--output".as_ref(),
            out.as_os_str(),
        ])
        .output()
        .expect("running the QDQ reference");
    assert!(
        res.status.success(),
        "QDQ reference failed on {}:\n{}",
        model.display(),
        String::from_utf8_lossy(&res.stderr)
    );
    let bytes = std::fs::read(&out).expect("reading the reference output");
    bytes.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes"))).collect()
}

/// Largest |got - want| over the largest |want| (the output range).
pub fn max_rel_to_range(want: &[f64], got: &[f32]) -> f64 {
    assert_eq!(want.len(), got.len(), "output sizes");
    let scale = want.iter().map(|v| v.abs()).fold(0f64, f64::max).max(1e-12);
    want.iter().zip(got).map(|(&w, &g)| (g as f64 - w).abs() / scale).fold(0.0, f64::max)
}

/// A deterministic, non-trivial NCHW input: a real sample photo, preprocessed as the runtime does.
pub fn sample_input(width: usize, height: usize) -> Vec<f32> {
    let img = image::open(samples_dir().join("coffee.jpg")).expect("samples/coffee.jpg").to_rgb8();
    edge_depth_runtime::preprocess::Preprocess { width, height, mean: [0.0; 3], std: [1.0; 3] }
        .to_nchw(&img)
}
