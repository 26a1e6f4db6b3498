//! Integer kernels for quantized convolutions and matrix products.
//!
//! Semantics are those of the standard ONNX QDQ pattern
//! `DequantizeLinear(QuantizeLinear(x)) (*) DequantizeLinear(W_int8) + bias`:
//! the activation is quantized per tensor (int8 or uint8, any zero point), the weight is int8
//! symmetric per output channel. The products accumulate exactly in i32; zero-point correction,
//! scales and bias are applied in one epilogue, producing f32 again. So a quantized layer costs
//! one integer product plus O(inputs + outputs) work, with nothing left unfused around it.
//!
//! On Intel CPUs with AMX-INT8 the same layouts feed tile products (`tdpbusd`, 16384
//! multiply-adds per instruction) with the AVX-512 epilogue; see `amx`.
//!
//! Float kernels for the ops around them: fused attention ([`attention`]; on AMX-BF16 tiles in
//! `attention_bf16`), bilinear resize, group and layer norm ([`norm`]), the exact GELU of an
//! MLP's epilogue ([`gelu`]) and a few-output 1x1 convolution ([`pointwise`]).
//!
//! Four implementations share one data layout: AVX-512 VNNI (`vpdpbusd`, u8 x s8 -> i32, 64
//! multiply-adds per instruction), AVX2 for x86_64 CPUs without AVX-512 (`vpdpbusd` on ymm with
//! AVX-VNNI, 32 per instruction, else an exact `vpmaddwd` emulation; see `avx2`), aarch64 NEON
//! with FEAT_DotProd (`sdot`, s8 x s8 -> i32, 16 per instruction) and a portable scalar
//! reference, which is also the oracle of the tests. All produce bit-identical results: the
//! same i32 accumulators, the same fused epilogue.

// Builds without a vector path leave its plumbing (thread splitting, packed layouts) unused.
#![cfg_attr(
    not(any(target_arch = "x86_64", target_arch = "aarch64")),
    allow(dead_code, unused_imports, unused_variables)
)]

mod amx;
#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;
#[cfg(target_arch = "aarch64")]
mod neon;
mod aligned;
pub mod attention;
#[cfg(target_arch = "x86_64")]
mod attention_bf16;
pub mod conv;
pub mod gelu;
pub mod isa;
pub mod linear;
pub mod norm;
pub mod pointwise;
pub mod pool;
mod parallel;
pub mod quantize;
pub mod resize;

pub use conv::{Conv2dGeometry, QConv2d};
pub use isa::Isa;
pub use linear::QLinear;
pub use quantize::ActivationQuant;

/// Why a kernel could not be built from the given parameters.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct KernelError(pub String);

impl std::fmt::Display for KernelError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for KernelError {}

pub type Result<T> = std::result::Result<T, KernelError>;

fn err<T>(msg: impl Into<String>) -> Result<T> {
    Err(KernelError(msg.into()))
}
