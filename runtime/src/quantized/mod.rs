//! Integer execution of QDQ models. tract 0.23 folds a QDQ graph back to f32 (it runs, but as
//! fast as fp32); this path keeps the int8 weights and runs the products in integers with a
//! fused dequantising epilogue. The rules that lower the QDQ Conv/MatMul pattern are in
//! `crate::graph::rules`, the ops in `crate::ops`; this module holds what a user sets (which
//! path) and what the session reports.

pub use edge_depth_kernels::Isa;

/// What the int8 passes did (`crate::graph::pipeline::lower_int8`).
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct LowerReport {
    pub convs: usize,
    /// Of `convs`, those with 16-bit weights (two int8 planes).
    #[serde(default)]
    pub wide_weight_convs: usize,
    pub matmuls: usize,
    /// Of `convs` and `matmuls`, those whose weights are all within +-32 (`calibrate
    /// --weight-bits 6`): on AVX2 without VNNI they run the byte-pair step.
    #[serde(default)]
    pub six_bit_weight_products: usize,
    /// Bias `Add`s folded into a MatMul's epilogue.
    pub fused_bias_adds: usize,
    /// `Relu`s folded into a convolution's epilogue.
    #[serde(default)]
    pub fused_relus: usize,
    /// Q -> DQ pairs left around float ops (the quantized input of a layer that stays float, a
    /// quantized output), computed exactly by one op instead of tract's reciprocal product.
    #[serde(default)]
    pub quant_dequants: usize,
    /// Constants stored as integer codes (a bias, a norm's scale) dequantized once at load.
    #[serde(default)]
    pub dequantized_constants: usize,
    /// Quantized-looking nodes left to tract, with the reason.
    pub left_to_tract: Vec<(String, String)>,
}

impl LowerReport {
    pub fn lowered(&self) -> usize {
        self.convs + self.matmuls
    }
}

/// How a session runs the quantized layers of a QDQ model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub enum Int8Path {
    /// The integer kernels where the CPU has a fast one (AMX, AVX-512 VNNI or AVX2 on x86_64,
    /// NEON dotprod on aarch64), else tract's float path.
    #[default]
    Auto,
    /// Always the integer kernels (the portable reference on CPUs without a fast one).
    Integer,
    /// tract's own handling: the QDQ graph runs in f32.
    Float,
}

impl Int8Path {
    /// The family to lower for when the session runs on `isa`, or None to leave the graph to
    /// tract.
    pub fn isa(self, isa: Isa) -> Option<Isa> {
        match self {
            Int8Path::Auto if isa.is_fast() => Some(isa),
            Int8Path::Auto | Int8Path::Float => None,
            Int8Path::Integer => Some(isa),
        }
    }
}

impl std::str::FromStr for Int8Path {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(Int8Path::Auto),
            "int8" | "integer" => Ok(Int8Path::Integer),
            "float" | "tract" => Ok(Int8Path::Float),
            _ => Err(format!("{s:?}: expected auto, int8 or float")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auto_takes_the_integer_path_where_a_vector_kernel_exists() {
        for isa in Isa::supported() {
            assert_eq!(Int8Path::Float.isa(isa), None);
            assert_eq!(Int8Path::Integer.isa(isa), Some(isa));
            assert_eq!(Int8Path::Auto.isa(isa), isa.is_fast().then_some(isa));
        }
        // On an aarch64 core with dotprod (qemu -cpu cortex-a76 in scripts/cross-check) the
        // default must be the SDOT kernels, not tract's f32 fallback.
        #[cfg(target_arch = "aarch64")]
        if std::arch::is_aarch64_feature_detected!("dotprod") {
            assert_eq!(Int8Path::Auto.isa(Isa::best()), Some(Isa::NeonDotprod));
        }
    }
}
