//! edge-depth runtime: the one-way pipeline
//! `source -> preprocess -> session -> postprocess -> sink` for monocular depth networks on CPU.
//!
//! Calibration and evaluation reuse these pieces; they never copy them.

/// Output files through a temporary and a rename: the formats crate's, shared with the dataset writers.
pub use edge_depth_formats::atomic;
pub mod bench;
pub mod error;
pub mod frame;
pub mod fused;
mod graph;
pub mod half;
pub mod inspect;
pub mod limits;
pub mod live;
pub mod memory;
pub mod model;
pub(crate) mod ops;
pub mod outdir;
pub mod pipeline;
pub mod postprocess;
pub mod prepare;
pub mod preprocess;
pub mod quantized;
pub mod session;
pub mod sink;
pub mod source;
pub mod stats;

pub use edge_depth_kernels::isa::cpu_model;
pub use error::{Error, Result};
pub use frame::Frame;
