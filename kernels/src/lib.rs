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
//! `amx::attention`), bilinear resize, group and layer norm ([`norm`]), the exact GELU of an
//! MLP's epilogue ([`gelu`]), a few-output 1x1 convolution ([`pointwise`]) and, on the x86
//! families, float convolutions with stride 1 in FMA tiles ([`float_conv`], the tiles in
//! `avx2::float_conv`).
//!
//! Five folders of kernels share one data layout plan, each with its primitives, its
//! convolution tiles, its matrix-product panels and its attention block: `amx` (`tdpbusd`),
//! `avx512` (`vpdpbusd`, u8 x s8 -> i32, 64 multiply-adds per instruction), `avx2` (`vpdpbusd`
//! on ymm with AVX-VNNI; without it 16-bit words and `vpmaddwd`, exact, and for layers whose
//! weights are all within +-32, `calibrate --weight-bits 6`, the VNNI layout's bytes with paired
//! `vpmaddubsw`, exact for those codes), `neon` (FEAT_DotProd
//! `sdot`, s8 x s8 -> i32; without it the same layouts on widening multiplies, exact) and
//! `portable` (scalar, the oracle of the tests). The blocking,
//! packing and epilogue plans they share are written once in [`conv`] and [`linear`]; what each
//! family's epilogue fuses is data ([`isa::Epilogue`]). All produce bit-identical results: the
//! same i32 accumulators, the same fused epilogue. The family is chosen once per session
//! ([`Isa::select`]) and passed to every kernel.

// Builds without a vector path leave its plumbing (thread splitting, packed layouts) unused.
#![cfg_attr(
    not(any(target_arch = "x86_64", target_arch = "aarch64")),
    allow(dead_code, unused_imports, unused_variables)
)]

// One folder per kernel family, each holding its primitives and its convolution tiles, matrix
// product panels and attention block; the blocking, packing and epilogue plans they share are
// in `conv`, `linear` and `attention` above them.
mod aligned;
mod amx;
pub mod attention;
#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;
pub mod conv;
pub mod conv_w16;
pub mod float_conv;
pub mod gelu;
pub mod isa;
pub mod linear;
#[cfg(target_arch = "aarch64")]
mod neon;
pub mod norm;
mod parallel;
pub mod pointwise;
pub mod pool;
mod portable;
pub mod quantize;
pub mod resize;

pub use conv::{Conv2dGeometry, QConv2d};
pub use conv_w16::QConv2dW16;
pub use float_conv::FloatConv;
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
