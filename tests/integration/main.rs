//! Integration tests, one binary (ripgrep style): each module covers one concern.

mod checkpoint;
mod graphs;
