//! One error type for the runtime. Every variant names the file (or stream) it is about, so the
//! binary can print a single line that tells the user what to fix.

use std::path::{Path, PathBuf};

pub type Result<T, E = Error> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Reading or writing a file failed.
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },

    /// A file format below the model (outputs written atomically, ...).
    #[error(transparent)]
    Format(#[from] edge_depth_formats::Error),

    /// The file is not a usable ONNX model (not protobuf, truncated, no graph, ...).
    #[error("{}: not a valid ONNX model: {reason}", path.display())]
    InvalidModel { path: PathBuf, reason: String },

    /// The model loads but does not have the shape edge-depth needs (input 1x3xHxW, one output).
    #[error("{}: unsupported model: {reason}", path.display())]
    UnsupportedModel { path: PathBuf, reason: String },

    /// An image file, or a frame inside a stream, could not be decoded.
    #[error("{source_name}: {reason}")]
    BadFrame { source_name: String, reason: String },

    /// An input path (file, folder, glob, stream) cannot be used as a frame source.
    #[error("{source_name}: {reason}")]
    BadSource { source_name: String, reason: String },

    /// A capture device went away (unplugged, reset, driver error). The live loop retries.
    #[error("{device}: device lost: {reason}")]
    DeviceLost { device: String, reason: String },

    /// The ONNX-level graph preparation pass could not rewrite or fold the graph.
    #[error("graph preparation: {0}")]
    Prepare(String),

    /// The kernel family asked for (`EDGE_DEPTH_KERNELS`) is unknown or does not run here.
    #[error("kernel selection: {0}")]
    Kernels(String),

    /// tract refused the graph or failed while running it.
    #[error("{context}: {message}")]
    Tract { context: String, message: String },
}

impl Error {
    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        Error::Io { path: path.as_ref().to_path_buf(), source }
    }

    pub fn bad_frame(source_name: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::BadFrame { source_name: source_name.into(), reason: reason.into() }
    }

    pub fn bad_source(source_name: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::BadSource { source_name: source_name.into(), reason: reason.into() }
    }

    /// Whether this is a capture device that went away and may come back.
    pub fn is_device_lost(&self) -> bool {
        matches!(self, Error::DeviceLost { .. })
    }

    pub fn tract(context: impl Into<String>, err: impl std::fmt::Display) -> Self {
        // `{:#}` on anyhow-style errors prints the whole cause chain on one line.
        Error::Tract { context: context.into(), message: format!("{err:#}") }
    }
}
