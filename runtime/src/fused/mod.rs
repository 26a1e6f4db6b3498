//! Float subgraphs that tract runs slowly, replaced by single fused ops on our kernels:
//! `softmax(scale * A.B).V` attention (never materialising the score matrix; bf16 tiles in int8
//! plans on AMX), bilinear `Resize`, GroupNorm and LayerNorm, and fusions into the int8 ops.
//! The rules are in `crate::graph::rules`, the ops in `crate::ops`; this module holds what a
//! user sets (the attention's arithmetic) and what the session reports.

pub use edge_depth_kernels::attention::AttentionPrecision;
/// Whether a family runs float convolutions on our FMA tiles (else they stay tract's).
pub use edge_depth_kernels::float_conv::accelerated as float_convs_on;
use edge_depth_kernels::Isa;

/// The arithmetic of the fused attentions, as asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub enum AttentionPath {
    /// bf16 products on AMX-BF16 in int8 plans that run on AMX (their inputs were quantized to
    /// 8 bits already; the drift this adds is measured in BENCHMARKS.md), f32 everywhere else.
    /// In the other int8 plans and in f16-compute plans, attentions with one key dimension and
    /// many keys (the tiny model's position attention) over 256 bins of their keys: at most 256
    /// exponentials per query, an error below that of the keys' own 8-bit codes or f16
    /// rounding (BENCHMARKS.md). f32 in the f32 plans, the reference.
    #[default]
    Auto,
    /// Always f32, every key.
    F32,
    /// Binned keys wherever an attention has one key dimension and many keys, in any plan.
    Binned,
    /// bf16 wherever the plan has fused attentions (an error on CPUs without AMX-BF16).
    Bf16,
}

impl AttentionPath {
    /// The precision for a plan whose quantized layers run on `int8_isa` (None: no int8 layers)
    /// and that computes in f16 or not.
    pub fn resolve(self, int8_isa: Option<Isa>, f16: bool) -> Result<AttentionPrecision, String> {
        let bf16 = AttentionPrecision::bf16_supported();
        match self {
            AttentionPath::Auto if bf16 && int8_isa == Some(Isa::Amx) => {
                Ok(AttentionPrecision::Bf16)
            }
            AttentionPath::Auto if int8_isa.is_some() || f16 => Ok(AttentionPrecision::BinnedKeys),
            AttentionPath::Binned => Ok(AttentionPrecision::BinnedKeys),
            AttentionPath::Auto | AttentionPath::F32 => Ok(AttentionPrecision::F32),
            AttentionPath::Bf16 if bf16 => Ok(AttentionPrecision::Bf16),
            AttentionPath::Bf16 => {
                Err("--attention bf16 needs AMX-BF16 and AVX512-BF16, which this CPU lacks".into())
            }
        }
    }
}

impl std::str::FromStr for AttentionPath {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(AttentionPath::Auto),
            "f32" | "fp32" => Ok(AttentionPath::F32),
            "bf16" => Ok(AttentionPath::Bf16),
            "binned" => Ok(AttentionPath::Binned),
            _ => Err(format!("{s:?}: expected auto, f32, binned or bf16")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn attention_path_parses_and_resolves() {
        assert_eq!("auto".parse::<AttentionPath>(), Ok(AttentionPath::Auto));
        assert_eq!("fp32".parse::<AttentionPath>(), Ok(AttentionPath::F32));
        assert_eq!("bf16".parse::<AttentionPath>(), Ok(AttentionPath::Bf16));
        assert_eq!("binned".parse::<AttentionPath>(), Ok(AttentionPath::Binned));
        assert!("half"
            .parse::<AttentionPath>()
            .unwrap_err()
            .contains("expected auto, f32, binned or bf16"));
        // f32 is always available; plans without int8 layers stay f32 on auto, int8 plans off
        // AMX bin one-dimensional keys.
        assert_eq!(AttentionPath::F32.resolve(Some(Isa::Amx), false), Ok(AttentionPrecision::F32));
        assert_eq!(AttentionPath::F32.resolve(Some(Isa::Avx2), false), Ok(AttentionPrecision::F32));
        assert_eq!(AttentionPath::Auto.resolve(None, false), Ok(AttentionPrecision::F32));
        assert_eq!(
            AttentionPath::Auto.resolve(Some(Isa::Avx512Vnni), false),
            Ok(AttentionPrecision::BinnedKeys)
        );
        assert_eq!(AttentionPath::Binned.resolve(None, false), Ok(AttentionPrecision::BinnedKeys));
        assert_eq!(AttentionPath::Auto.resolve(None, true), Ok(AttentionPrecision::BinnedKeys));
        assert_eq!(AttentionPath::F32.resolve(None, true), Ok(AttentionPrecision::F32));
        let bf16 = AttentionPrecision::bf16_supported();
        let auto_amx = AttentionPath::Auto.resolve(Some(Isa::Amx), false);
        assert_eq!(
            auto_amx,
            Ok(if bf16 { AttentionPrecision::Bf16 } else { AttentionPrecision::BinnedKeys })
        );
        match AttentionPath::Bf16.resolve(None, false) {
            Ok(p) => assert!(bf16 && p == AttentionPrecision::Bf16),
            Err(e) => assert!(!bf16 && e.contains("AMX-BF16"), "{e}"),
        }
    }
}

/// What the fusion passes did (`crate::graph::pipeline::fuse`).
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct FuseReport {
    pub attentions: usize,
    pub resizes: usize,
    pub group_norms: usize,
    pub layer_norms: usize,
    /// Gated channel transformations (15 exported nodes each).
    pub gcts: usize,
    pub max_pools: usize,
    /// Attentions reading interleaved heads in place (no head-split transposes and slices).
    pub interleaved_attentions: usize,
    /// Exact GELUs applied in the epilogue of the int8 matrix product before them.
    pub gelus_in_matmul: usize,
    /// Float 1x1 convolutions to a few channels (a depth head's last layer) on our kernel.
    pub pointwise_heads: usize,
    /// 1x1 convolutions moved before the bilinear up-sample that fed them.
    pub pointwise_before_resize: usize,
    /// Bilinear up-samples done inside the int8 convolution they fed (never written in f32).
    pub resizes_into_conv: usize,
    /// Layer norms done by the int8 matrix product they fed, while it quantizes each row.
    pub layer_norms_into_matmul: usize,
    /// Relus whose only reader is an int8 convolution, clamped in its quantization instead.
    pub relus_into_conv: usize,
    /// Residual Adds done in the epilogue of the int8 matrix product they read.
    pub residuals_in_matmul: usize,
    /// Float convolutions with stride 1 and a kernel larger than 1x1 on our FMA tiles (x86).
    pub float_convs: usize,
    /// A peer tool's quantize-dequantize pairs inside a fused float op, which computes without
    /// their rounding.
    pub absorbed_quant_dequants: usize,
    /// The attentions compute their products in bf16 (AMX-BF16) rather than f32.
    pub bf16_attention: bool,
    /// Attentions with one key dimension and many keys run over 256 bins of their keys.
    pub binned_key_attention: bool,
    /// Casts of constants to float (an fp16 file's weights) folded before the fusions, so that
    /// they see float constants.
    pub constant_casts: usize,
    /// Set when the fused graph did not load and the session fell back to the original.
    pub fallback: Option<String>,
}

impl FuseReport {
    pub fn fused(&self) -> usize {
        self.attentions
            + self.resizes
            + self.group_norms
            + self.layer_norms
            + self.gcts
            + self.max_pools
            + self.float_convs
    }
}
