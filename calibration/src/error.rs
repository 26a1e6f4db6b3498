//! Calibration errors: each names the file or tensor it is about.

use std::path::PathBuf;

pub type Result<T, E = Error> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },

    #[error(
        "{}: too few calibration frames: {found} usable, at least {needed} needed",
        source_name
    )]
    TooFewFrames { source_name: String, found: usize, needed: usize },

    #[error("{}: already quantized ({op} node {node:?}); calibrate the float model", path.display())]
    AlreadyQuantized { path: PathBuf, op: String, node: String },

    #[error("activation {tensor:?} is not finite ({what}) on calibration frame {frame}")]
    NonFinite { tensor: String, what: String, frame: String },

    #[error("{}: manifest does not match the model: {reason}", manifest.display())]
    ManifestMismatch { manifest: PathBuf, reason: String },

    #[error("{0}")]
    Invalid(String),

    #[error(transparent)]
    Runtime(#[from] edge_depth_runtime::Error),
}
