//! Native f16 compute for fp16 files on aarch64 cores with FEAT_FP16 (half-precision `fmla`:
//! Cortex-A55, A75, A76 and later).
//!
//! An fp16 file stores half weights behind `Cast` nodes. By default tract folds the casts and
//! computes in f32, which is what x86 must do (tract's f16 kernels there are portable Rust, ~300x
//! slower). On a FEAT_FP16 core the session can instead translate the decluttered graph to f16
//! (tract's float-precision translator) so that tract's half kernels run. Ops that take f32 only
//! stay in f32 with casts around them: this project's fused attention, resize and int8 ops, and
//! tract's `Resize`.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::floats::FloatPrecisionTranslator;
use tract_onnx::tract_core::transform::ModelTransform;

/// How a session computes an fp16 file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub enum F16Path {
    /// f16 where the file stores fp16 and the CPU has FEAT_FP16 with tract's half kernels for
    /// it, f32 elsewhere.
    #[default]
    Auto,
    /// Always f16 (on CPUs without FEAT_FP16 tract's portable f16 kernels: slow, for checks).
    Half,
    /// Always f32 (the weights widened at load).
    Single,
}

impl F16Path {
    /// Whether a session for a file of `precision` (see `inspect::precision_of`) computes in f16.
    pub fn computes_in_f16(self, precision: &str) -> bool {
        match self {
            F16Path::Half => true,
            F16Path::Single => false,
            F16Path::Auto => precision == "fp16" && cpu_has_fp16(),
        }
    }
}

impl std::str::FromStr for F16Path {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(F16Path::Auto),
            "f16" | "half" => Ok(F16Path::Half),
            "f32" | "single" => Ok(F16Path::Single),
            _ => Err(format!("{s:?}: expected auto, f16 or f32")),
        }
    }
}

/// FEAT_FP16 (half-precision arithmetic on NEON registers) from the kernel's HWCAP bits, and
/// tract's own detection (from /proc/cpuinfo) that selects its half kernels: without the
/// latter tract would run its portable f16 code, far slower than f32. (qemu-user passes the
/// host's cpuinfo through, so under qemu both agree only with `TRACT_CPU_AARCH64_KIND=a55`.)
pub fn cpu_has_fp16() -> bool {
    #[cfg(target_arch = "aarch64")]
    {
        std::arch::is_aarch64_feature_detected!("fp16") && tract_linalg::has_fp16()
    }
    #[cfg(not(target_arch = "aarch64"))]
    {
        false
    }
}

/// The ops that take f32 only.
fn keeps_f32(node: &TypedNode) -> bool {
    let op = node.op.name();
    op.starts_with("EdgeDepth") || op == "Resize"
}

/// Translates a typed, decluttered model to f16 (its input and output become f16 too).
pub fn to_f16(model: TypedModel) -> TractResult<TypedModel> {
    FloatPrecisionTranslator::with_filter(f32::datum_type(), f16::datum_type(), |node| {
        !keeps_f32(node)
    })
    .transform_into(model)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auto_computes_in_f16_only_for_fp16_files_on_fp16_cores() {
        assert!(!F16Path::Auto.computes_in_f16("fp32"));
        assert!(!F16Path::Auto.computes_in_f16("int8"));
        assert_eq!(F16Path::Auto.computes_in_f16("fp16"), cpu_has_fp16());
        assert!(F16Path::Half.computes_in_f16("fp32"));
        assert!(!F16Path::Single.computes_in_f16("fp16"));
        // x86 never picks tract's slow f16 path by itself.
        #[cfg(target_arch = "x86_64")]
        assert!(!cpu_has_fp16());
        assert_eq!("f16".parse::<F16Path>(), Ok(F16Path::Half));
        assert!("fp16".parse::<F16Path>().unwrap_err().contains("expected auto, f16 or f32"));
    }
}
