//! Fuzz targets: every parser edge-depth owns, each a function over arbitrary bytes that must
//! return (errors are fine) without panicking, looping forever or allocating without bound.
//!
//! `libfuzzer/` runs them coverage-guided on stable Rust (scripts/fuzz, FUZZING.md); the tests of
//! this crate replay `corpus/<target>/` (the seeds), `regressions/<target>/` (every crash found,
//! kept) and a few hundred seeded mutations of the seeds in the normal `cargo test` run.

use std::io::{BufReader, Cursor};
use std::path::Path;

use edge_depth_eval::fuzzing as eval;
use edge_depth_runtime::source::camera::{nv12_to_rgb, yuyv_to_rgb};
use edge_depth_runtime::source::{FrameSource, MjpegSource, Y4mSource};

/// Frames pulled from one stream at most: a fuzz input is small, but a 1x1 Y4M frame is 3 bytes.
const MAX_FRAMES: usize = 64;

fn drain(mut source: impl FrameSource) {
    for _ in 0..MAX_FRAMES {
        if source.next_frame().is_none() {
            break;
        }
    }
}

/// A Y4M stream: header, FRAME lines, resynchronisation after garbage, 4:2:0/4:2:2/4:4:4/mono.
pub fn y4m(data: &[u8]) {
    // A small buffer makes markers straddle reads, as they do on pipes.
    if let Ok(source) = Y4mSource::new(BufReader::with_capacity(64, Cursor::new(data)), "fuzz") {
        drain(source);
    }
}

/// An MJPEG stream: the JPEG marker walk that splits frames, then decoding each.
pub fn mjpeg(data: &[u8]) {
    drain(MjpegSource::new(BufReader::with_capacity(64, Cursor::new(data)), "fuzz"));
}

/// Camera buffers: the first 6 bytes choose width, height (1..=64) and the stride slack, the
/// rest is the YUYV or NV12 buffer as a driver would hand it over.
pub fn camera(data: &[u8]) {
    let [w, h, slack, ..] = *data else { return };
    let (w, h, slack) = (u32::from(w % 64) + 1, u32::from(h % 64) + 1, usize::from(slack % 8));
    let buffer = &data[3..];
    let _ = yuyv_to_rgb(buffer, w, h, 2 * w as usize + 2 * slack);
    let _ = nv12_to_rgb(buffer, w, h, w as usize + slack);
    // Strides smaller than a line must be refused, not read past.
    let _ = yuyv_to_rgb(buffer, w, h, slack);
    let _ = nv12_to_rgb(buffer, w, h, slack);
}

/// The preview server's request parsing: the request line alone, then a whole request head read
/// through the byte caps.
pub fn http(data: &[u8]) {
    let _ = edge_depth_hud::preview::parse_request(data);
    let _ =
        edge_depth_hud::preview::read_request(&mut BufReader::with_capacity(32, Cursor::new(data)));
}

/// An ONNX file: protobuf decoding, validation, external-data references (refused or bounded),
/// and the graph-preparation passes. Lowering into a tract plan runs when `lower` is set (slow,
/// milliseconds per input: the libFuzzer target sets it, the in-suite mutations do not).
pub fn onnx_with(data: &[u8], lower: bool) {
    // A path in a folder without data files: external references must fail cleanly.
    let Ok(model) =
        edge_depth_runtime::model::load_model_bytes(Path::new("/nonexistent/fuzz.onnx"), data)
    else {
        return;
    };
    if lower {
        // Symbolic inputs get a small size; fixed ones keep theirs (capped by the loader).
        let size = model.fixed_size().is_none().then_some((32, 32));
        let opts = edge_depth_runtime::session::SessionOptions { size, ..Default::default() };
        let _ = edge_depth_runtime::session::Session::new(&model, &opts);
    }
}

pub fn onnx(data: &[u8]) {
    onnx_with(data, true)
}

/// MonoFormer's real graph at the smallest widths its builder accepts, seeded weights: every
/// block kind the preparation and lowering passes rewrite (convolutions, group norms, attention,
/// resize, fusion blocks, the head), 32x32 input. 700 KB, so it is built, not kept in git.
pub fn micro_monoformer() -> Result<Vec<u8>, edge_depth_models::Error> {
    use edge_depth_models::{Config, Encoder, Weights};
    let mut micro = Config::tiny().with_size(32, 32);
    micro.name = "micro".into();
    micro.encoder = Encoder::Hybrid {
        stem_width: 8,
        stage_widths: [32, 32, 32],
        stage_depths: [1, 1, 1],
        group_norm_groups: 8,
    };
    micro.vit_width = 16;
    micro.vit_depth = 2;
    micro.vit_heads = 2;
    micro.vit_mlp = 16;
    micro.pos_grid = 1;
    micro.hooks = [0, 0, 1, 1];
    micro.level_widths = [32; 4];
    micro.fusion_widths = [32; 4];
    micro.head_width = 4;
    let built = edge_depth_models::build(&micro, Weights::seeded(18), "seed:18")?;
    Ok(edge_depth_models::encode(&built.model))
}

/// A weights file: the safetensors header and tensors, and the input normalisation in its
/// metadata (no recipe beside the name used here).
pub fn safetensors(data: &[u8]) {
    let path = std::path::Path::new("fuzz-input.safetensors");
    let _ = edge_depth_models::Weights::from_safetensors_bytes(path, data);
}

/// A training recipe's `input` field.
pub fn recipe(data: &[u8]) {
    let path = std::path::Path::new("fuzz-input.recipe.json");
    let _ = edge_depth_models::weights::recipe_normalisation(path, data);
}

/// One fuzz target: arbitrary bytes in, no panic out.
pub type Target = fn(&[u8]);

/// Every target by name, as scripts/fuzz and the replay tests name them (`corpus/<name>/`).
pub const TARGETS: &[(&str, Target)] = &[
    ("y4m", y4m),
    ("mjpeg", mjpeg),
    ("camera", camera),
    ("http", http),
    ("onnx", onnx),
    ("npz", eval::npz),
    ("npy", eval::npy),
    ("pickle", eval::pickle),
    ("pfm", eval::pfm),
    ("middlebury_calib", eval::middlebury_calib),
    ("kitti_calib", eval::kitti_calib),
    ("velodyne", eval::velodyne),
    ("split", eval::split),
    ("budgets", eval::budgets),
    ("safetensors", safetensors),
    ("recipe", recipe),
];

/// The target called `name`.
pub fn target(name: &str) -> Option<fn(&[u8])> {
    TARGETS.iter().find(|(n, _)| *n == name).map(|(_, f)| *f)
}
