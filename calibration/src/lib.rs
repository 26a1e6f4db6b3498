//! edge-depth-calibration: post-training int8 quantization from real images.
//!
//! The fp32 graph runs through the runtime's own tract session with every quantizable
//! activation tapped as an extra output; per-tensor statistics and histograms choose the
//! activation ranges ([`range`]); weights are quantized per output channel. The result is a
//! standard QDQ ONNX file (QuantizeLinear/DequantizeLinear around Conv and MatMul) that ONNX
//! Runtime and tract both load, plus a manifest of what was measured ([`manifest`]).
//! [`wide`] picks the few activations (the network's two ends) that get 16-bit codes.
//! [`fp16`] stores weights as IEEE half for a file half the size.

pub mod bias;
pub mod calibrate;
pub mod equalize;
pub mod error;
pub mod fp16;
pub mod gptq;
pub mod histogram;
pub mod manifest;
pub mod plan;
pub mod qdq;
pub mod range;
pub mod sensitivity;
pub mod wide;

pub use calibrate::{calibrate, Calibrated, CalibrationOptions, WeightRounding, SIX_BIT_MAX_ERROR};
pub use error::{Error, Result};
pub use range::Method;
