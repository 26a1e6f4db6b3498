//! edge-depth-eval: measures depth accuracy and quantisation drift.
//!
//! Ground truth loaders (KITTI Eigen split), the Monodepth2 metric protocol, and the
//! texture-shifted inputs of the MonoFormer paper's robustness study, the `eval` report, and the
//! latency-budget runs that set accuracy drift against latency. Inference itself is the
//! runtime's; this crate never runs a model its own way.

pub mod budgets;
pub mod compare;
pub mod dataset;
pub mod error;
pub mod evaluate;
#[doc(hidden)]
pub mod fuzzing;
/// The KITTI raw layout and `gt_depths.npz`: the formats crate's, here where the evaluation uses them.
pub use edge_depth_formats::kitti;
/// The metric protocol: its own crate, which calibration's sensitivity scan shares.
pub use edge_depth_metrics as metrics;
pub mod middlebury;
pub mod pictures;
pub mod plot;
pub mod report;
pub mod shift;

pub use error::{Error, Result};
