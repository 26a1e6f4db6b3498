//! Every rewrite rule, one per file, and the ordered lists the pipeline's stages run. Order is
//! the only way overlaps are settled (see `rewrite`): a rule listed earlier claims its nodes
//! first.

pub(crate) mod attention;
pub(crate) mod bilinear_resize;
pub(crate) mod constant_cast;
pub(crate) mod constant_dequantize;
pub(crate) mod float_conv;
pub(crate) mod gct;
pub(crate) mod gelu_into_matmul;
pub(crate) mod group_norm;
pub(crate) mod int8_conv;
pub(crate) mod int8_matmul;
pub(crate) mod layer_norm;
pub(crate) mod layer_norm_into_matmul;
pub(crate) mod max_pool;
pub(crate) mod pointwise_before_resize;
pub(crate) mod pointwise_head;
pub(crate) mod qdq;
pub(crate) mod qdq_before_reshape;
pub(crate) mod quant_dequant;
pub(crate) mod relu_into_int8_conv;
pub(crate) mod residual_into_matmul;
pub(crate) mod resize_into_int8_conv;

use edge_depth_kernels::attention::AttentionPrecision;

use tract_onnx::pb::NodeProto;

use super::index::GraphIndex;
use super::rewrite::{Rewrite, Rule};

/// Node `at` (the op `n`) as one new node that also takes the Relu reading only it, if there
/// is one: `build(relu, output)` makes the node, placed where the Relu was (after everything
/// the op reads) or at `at`.
pub(crate) fn with_sole_relu(
    ix: &GraphIndex,
    n: &NodeProto,
    at: usize,
    count: &'static str,
    build: impl FnOnce(bool, String) -> NodeProto,
) -> Rewrite {
    let relu = ix.sole_reader_of(&n.output[0], "Relu");
    let output = relu.map_or(n.output[0].clone(), |(_, r)| r.output[0].clone());
    let node = build(relu.is_some(), output);
    match relu {
        Some((ri, _)) => Rewrite::one(node, ri, vec![at, ri], count),
        None => Rewrite::one(node, at, vec![at], count),
    }
}

/// Counted by the fusions that take a peer tool's quantize-dequantize pairs inside the float
/// subgraph they replace (computed in f32 by the fused op).
pub(crate) const ABSORBED: &str = "quantize-dequantize inside a fused float op";

/// Before the products: constants stored as codes that no product reads as its weight.
/// And a pair before a product's flattening Reshape moved after it.
pub(crate) const CONSTANTS: &[&dyn Rule] = &[
    &constant_dequantize::ConstantDequantize { only_wide: false, leave_wide_conv_weights: true },
    &qdq_before_reshape::QdqBeforeReshape,
];

/// Before the fusions: an fp16 file's constants behind casts become float constants.
pub(crate) const CASTS: &[&dyn Rule] = &[&constant_cast::ConstantCast];

/// The int8 stage: QDQ products onto the integer kernels.
pub(crate) const INT8: &[&dyn Rule] = &[&int8_conv::ALL, &int8_matmul::Int8MatMul];

/// After the products: the 16-bit weights no product took, and the Q/DQ pairs left, exact.
pub(crate) const EXACT_QDQ: &[&dyn Rule] = &[
    &constant_dequantize::ConstantDequantize { only_wide: true, leave_wide_conv_weights: false },
    &quant_dequant::QuantDequant { only_wide: false },
];

/// For tract's float path: only the 16-bit constants and pairs, which tract cannot read.
pub(crate) const WIDE_QDQ: &[&dyn Rule] = &[
    &constant_dequantize::ConstantDequantize { only_wide: true, leave_wide_conv_weights: false },
    &quant_dequant::QuantDequant { only_wide: true },
];

/// The fusion stage, in claiming order. A resize goes before a 1x1 conv after it, else into an
/// int8 conv after it, else becomes our op; a group norm takes its Relu before a following
/// int8 conv could. Float convolutions become ours only where `float_convs` (the family has
/// FMA tiles).
pub(crate) fn fusions(
    attention: &attention::Attention,
    float_convs: float_conv::FloatConvs,
) -> Vec<&dyn Rule> {
    let mut rules: Vec<&dyn Rule> = vec![
        attention,
        &pointwise_before_resize::PointwiseBeforeResize,
        &resize_into_int8_conv::ResizeIntoInt8Conv,
        &bilinear_resize::BilinearResize,
        &max_pool::MaxPool,
        &layer_norm::LayerNorm,
        &pointwise_head::PointwiseHead,
        &gelu_into_matmul::GeluIntoMatMul,
        &group_norm::GroupNorm,
        &relu_into_int8_conv::ReluIntoInt8Conv,
        &gct::Gct,
        &residual_into_matmul::ResidualIntoMatMul,
    ];
    match float_convs {
        float_conv::FloatConvs::Tract => {}
        float_conv::FloatConvs::F32 => rules.push(&float_conv::FloatConv { half: false }),
        float_conv::FloatConvs::F16 => rules.push(&float_conv::FloatConv { half: true }),
    }
    rules
}

/// After the fusions: what folds into a fused node.
pub(crate) const FOLD: &[&dyn Rule] = &[&layer_norm_into_matmul::LayerNormIntoMatMul];

/// The attention rule for `precision`.
pub(crate) fn attention_rule(precision: AttentionPrecision) -> attention::Attention {
    attention::Attention { precision }
}
