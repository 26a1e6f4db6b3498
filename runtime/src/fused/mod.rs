//! Float subgraphs that tract runs slowly, replaced by single fused ops on our kernels:
//! `softmax(scale * A.B).V` attention (never materialising the score matrix) and bilinear
//! `Resize`. Same proto-level approach as [`crate::quantized`]: [`lower`] rewrites the graph,
//! [`ops`] registers the ops with tract.

pub mod lower;
pub mod ops;

pub use lower::{lower, FuseReport};
