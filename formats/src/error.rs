//! Errors of the formats crate: the file, and what in it is missing or wrong.

use std::path::{Path, PathBuf};

pub type Result<T, E = Error> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },

    /// A file the layout requires is absent.
    #[error("{}: missing ({what})", path.display())]
    Missing { path: PathBuf, what: String },

    /// A file exists but its content is not what the format says.
    #[error("{}: {reason}", path.display())]
    Malformed { path: PathBuf, reason: String },

    /// Values that do not make a valid object (a map whose buffer does not fit its size, ...).
    #[error("{0}")]
    Invalid(String),
}

impl Error {
    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        Error::Io { path: path.as_ref().to_path_buf(), source }
    }
}
