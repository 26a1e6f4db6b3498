//! edge-depth-eval: measures depth accuracy and quantisation drift.
//!
//! Ground truth loaders (KITTI Eigen split), the Monodepth2 metric protocol, and the
//! texture-shifted inputs of the MonoFormer paper's robustness study. Inference itself is the
//! runtime's; this crate never runs a model its own way.

pub mod error;
pub mod kitti;
pub mod dataset;
pub mod evaluate;
pub mod metrics;
pub mod middlebury;
pub mod report;
pub mod shift;

pub use error::{Error, Result};
