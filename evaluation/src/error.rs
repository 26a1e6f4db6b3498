//! Errors of the evaluation crate. Missing or malformed dataset files are named, with what was
//! expected, so a user can fix the layout.

use std::path::PathBuf;

pub type Result<T, E = Error> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },

    /// A file the dataset layout requires is absent.
    #[error("{}: missing ({what})", path.display())]
    Missing { path: PathBuf, what: String },

    /// A dataset file exists but its content is not what the format says.
    #[error("{}: {reason}", path.display())]
    Malformed { path: PathBuf, reason: String },

    /// Inputs to a computation that cannot be evaluated (sizes differ, no valid pixels, ...).
    #[error("{0}")]
    Invalid(String),

    #[error(transparent)]
    Runtime(#[from] edge_depth_runtime::Error),

    #[error(transparent)]
    Model(#[from] edge_depth_models::Error),

    #[error(transparent)]
    Calibration(#[from] edge_depth_calibration::Error),
}

/// A metric's refusal is an invalid input here too.
impl From<edge_depth_metrics::Error> for Error {
    fn from(e: edge_depth_metrics::Error) -> Self {
        match e {
            edge_depth_metrics::Error::Invalid(reason) => Error::Invalid(reason),
            edge_depth_metrics::Error::Runtime(e) => Error::Runtime(e),
            edge_depth_metrics::Error::Format(e) => e.into(),
        }
    }
}

/// A dataset file's error is the same error here: the file and what is missing or wrong in it.
impl From<edge_depth_formats::Error> for Error {
    fn from(e: edge_depth_formats::Error) -> Self {
        use edge_depth_formats::Error as F;
        match e {
            F::Io { path, source } => Error::Io { path, source },
            F::Missing { path, what } => Error::Missing { path, what },
            F::Malformed { path, reason } => Error::Malformed { path, reason },
            F::Invalid(reason) => Error::Invalid(reason),
        }
    }
}
