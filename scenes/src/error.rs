//! Errors of the scene renderer; each names the path or the value that is wrong.

use std::path::PathBuf;

pub type Result<T, E = Error> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },

    /// A parameter outside what the renderer supports.
    #[error("{0}")]
    Invalid(String),

    /// The output folder cannot be used (not a folder, or holds something else).
    #[error("{}: {reason}", path.display())]
    Refused { path: PathBuf, reason: String },

    /// Writing the KITTI layout failed.
    #[error(transparent)]
    Layout(#[from] edge_depth_formats::Error),
}
