//! The shipped trained tiny model (`models/weights/`): the Rust builder's graph computes what the
//! PyTorch module it was trained as computes (`models/train/parity.py` recorded PyTorch's input and
//! output next to the weights), and the runtime's preprocessing is the one training used.

use std::path::{Path, PathBuf};

use edge_depth_models::{self as models, Config, Weights};
use edge_depth_runtime::preprocess::Preprocess;
use edge_depth_runtime::session::{Session, SessionOptions};
use edge_depth_tests::{repo_root, samples_dir};

/// The builder vs PyTorch tolerance of the issue (max abs difference of inverse depth).
const PARITY_TOL: f32 = 1e-4;

fn weights_dir() -> PathBuf {
    repo_root().join("models/weights")
}

fn read_f32(path: &Path) -> Vec<f32> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(bytes.len() % 4, 0, "{} is not raw f32", path.display());
    bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

fn trained_tiny_onnx(dir: &Path) -> PathBuf {
    let weights = Weights::from_safetensors(&weights_dir().join("tiny.safetensors"))
        .expect("shipped weights load");
    let built =
        models::build(&Config::tiny(), weights, "safetensors:models/weights/tiny.safetensors")
            .expect("builder accepts every key");
    let path = dir.join("tiny-trained.onnx");
    std::fs::write(&path, models::encode(&built.model)).unwrap();
    path
}

#[test]
fn trained_tiny_matches_pytorch() {
    let dir = tempfile::tempdir().unwrap();
    let session = Session::load(
        &trained_tiny_onnx(dir.path()),
        &SessionOptions { threads: 1, ..Default::default() },
    )
    .unwrap();
    let golden = weights_dir().join("tiny-parity");
    for name in ["photo", "noise"] {
        let input = read_f32(&golden.join(format!("{name}_input.f32")));
        let pytorch = read_f32(&golden.join(format!("{name}_pytorch.f32")));
        let ours = session.run_nchw(input).unwrap().inverse;
        let diff = max_abs_diff(&ours, &pytorch);
        // A trained network's output is not a constant: the comparison means something.
        let spread = pytorch.iter().cloned().fold(f32::MIN, f32::max)
            - pytorch.iter().cloned().fold(f32::MAX, f32::min);
        assert!(spread > 0.01, "{name}: PyTorch output spread {spread} is too flat to compare");
        eprintln!("{name}: tract vs PyTorch max abs diff {diff:e}");
        assert!(
            diff <= PARITY_TOL,
            "{name}: tract vs PyTorch max abs diff {diff:e} > {PARITY_TOL:e}"
        );
    }
}

#[test]
fn runtime_preprocessing_is_the_one_training_used() {
    let golden = weights_dir().join("tiny-parity");
    let expected = read_f32(&golden.join("photo_input.f32"));
    // A PNG: JPEG decoders (PIL's libjpeg, the image crate) differ by a few levels.
    let img = image::open(samples_dir().join("street/drive9002_0010.png")).unwrap().to_rgb8();
    // The session of the model built from the shipped weights, as every command makes it: its
    // ImageNet normalisation comes from the weights' recipe. (Models built with no normalisation
    // fed the trained network unnormalised frames: 0.184 abs_rel on the held-out scenes where
    // PyTorch measured 0.156.)
    let dir = tempfile::tempdir().unwrap();
    let session =
        Session::load(&trained_tiny_onnx(dir.path()), &SessionOptions::default()).unwrap();
    let ours = session.preprocess.to_nchw(&img);
    // PyTorch's bilinear (half-pixel, no antialias) and ours differ only in float rounding.
    let diff = max_abs_diff(&ours, &expected);
    assert!(diff <= 1e-5, "preprocessing differs from training's by {diff:e}");
    let explicit = Preprocess::imagenet(Config::tiny().width, Config::tiny().height).to_nchw(&img);
    assert_eq!(ours, explicit);
}
