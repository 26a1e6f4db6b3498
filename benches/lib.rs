//! Shared set-up of the benchmarks: a tiny MonoFormer written to disk and loaded back, as a user
//! would run it.

use std::path::Path;

use edge_depth_models::{self as models, Config, Weights};
use edge_depth_runtime::session::{Session, SessionOptions};

/// Builds `config` (seeded) into `dir` and opens a session on it.
pub fn session_for(config: &Config, dir: &Path, threads: usize) -> Session {
    let built = models::build(config, Weights::seeded(42), "seed:42").expect("build");
    let path = dir.join(format!("{}.onnx", config.name));
    std::fs::write(&path, models::encode(&built.model)).expect("write model");
    Session::load(&path, &SessionOptions { threads, ..Default::default() }).expect("session")
}

pub fn sample_image() -> image::RgbImage {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../samples/coffee.jpg");
    image::open(p).expect("samples/coffee.jpg").to_rgb8()
}
