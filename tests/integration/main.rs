//! Integration tests, one binary (ripgrep style): each module covers one concern.

mod calibration;
mod checkpoint;
mod foreign;
mod fp16;
mod fused;
mod graphs;
mod int8;
mod live;
mod trained;
