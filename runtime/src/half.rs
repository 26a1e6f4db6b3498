//! Native f16 compute for fp16 files on aarch64 cores with FEAT_FP16 (half-precision `fmla`:
//! Cortex-A55, A75, A76 and later).
//!
//! An fp16 file stores half weights behind `Cast` nodes. By default tract folds the casts and
//! computes in f32, which is what x86 must do (tract's f16 kernels there are portable Rust, ~300x
//! slower). On a FEAT_FP16 core the session can instead translate the decluttered graph to f16
//! (tract's float-precision translator) so that tract's half kernels run its products; the rest
//! of the graph computes in f32 as the fp32 plan does (see `f16_nodes`).

use tract_onnx::prelude::*;
use tract_onnx::tract_core::floats::FloatPrecisionTranslator;
use tract_onnx::tract_core::ops::binary::TypedBinOp;
use tract_onnx::tract_core::ops::konst::Const;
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

/// Whether f16 plans run their 3x3 (and larger, stride-1) convolutions on our f16 tiles
/// (`edge_depth_kernels::FloatConv::with_f16`: aarch64 with FEAT_FP16) instead of tract's.
pub fn f16_conv_tiles() -> bool {
    edge_depth_kernels::float_conv::f16_accelerated()
}

/// The nodes an f16 plan computes in f16: the products (tract's convolutions and matrix
/// products, where half-precision `fmla` does twice the multiply-adds of f32 per instruction)
/// and the element-wise ops with a constant that tract fuses into their epilogue (a bias, scale
/// or Relu reading a product's only output). Everything else computes in f32 as in the fp32 plan, with
/// casts where the two meet: tract's f16 element-wise and norm ops run one scalar half
/// operation per value on aarch64 (on the tiny model 30 M of the f16 frame's 200 M
/// instructions, more than its casts), and our fused ops take f32 only.
fn f16_nodes(model: &TypedModel) -> TractResult<std::collections::HashSet<usize>> {
    let mut half = std::collections::HashSet::new();
    let float_out = |node: &TypedNode| {
        node.outputs.len() == 1 && node.outputs[0].fact.datum_type == f32::datum_type()
    };
    for &id in &model.eval_order()? {
        let node = model.node(id);
        if !float_out(node) {
            continue;
        }
        let op = node.op.name();
        let product = op == "Conv" || op == "EinSum";
        // A product's only reader, its other operand a constant (a residual of two
        // activations is not fused by tract: in f16 it would be one more scalar pass).
        let from_product = |i: &OutletId| {
            half.contains(&i.node) && model.node(i.node).outputs[i.slot].successors.len() == 1
        };
        let is_const = |i: &OutletId| model.node(i.node).op_is::<Const>();
        let epilogue = node.op_is::<TypedBinOp>()
            && node.inputs.iter().filter(|i| from_product(i)).count() == 1
            && node.inputs.iter().all(|i| from_product(i) || is_const(i));
        if product || epilogue {
            half.insert(id);
        }
    }
    Ok(half)
}

/// Translates a typed, decluttered model's products to f16 (see `f16_nodes`; its input and
/// output become f16 too).
pub fn to_f16(model: TypedModel) -> TractResult<TypedModel> {
    let half = f16_nodes(&model)?;
    FloatPrecisionTranslator::with_filter(f32::datum_type(), f16::datum_type(), move |node| {
        half.contains(&node.id)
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
