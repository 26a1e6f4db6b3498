//! Errors of the graph builder. Weight problems are collected and reported together, so a user
//! with a mismatched checkpoint sees every bad key in one message.

use std::path::PathBuf;

pub type Result<T, E = Error> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },

    #[error("{}: not a readable safetensors file: {reason}", path.display())]
    Safetensors { path: PathBuf, reason: String },

    /// Missing, unexpected or mis-shaped checkpoint keys, all of them.
    #[error("{}: checkpoint does not match the {config} graph:\n{details}", path.display())]
    WeightMismatch { path: PathBuf, config: String, details: String },

    #[error("invalid configuration: {0}")]
    Config(String),
}
