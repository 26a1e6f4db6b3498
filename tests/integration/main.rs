//! Integration tests, one binary (ripgrep style): each module covers one concern.

mod calibration;
mod checkpoint;
mod graphs;
mod fp16;
mod fused;
mod int8;
mod live;
mod trained;
