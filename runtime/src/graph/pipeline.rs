//! The passes a session runs over the prepared ONNX graph before tract sees it, in order:
//! int8 (QDQ products onto the integer kernels) -> exact Q/DQ (the pairs left) -> fuse (float
//! subgraphs and fusions into the int8 ops) -> fold (what folds into a fused node). Each stage is
//! one ordered list of rules (`rules`); the reports say what each did.

use std::borrow::Cow;

use edge_depth_kernels::attention::AttentionPrecision;
use tract_onnx::pb::ModelProto;

use super::rewrite::{run_stage, StageReport};
use super::rules::{self, *};
use crate::fused::FuseReport;
use crate::quantized::LowerReport;
use crate::Result;

/// The int8 and exact-Q/DQ stages (an owned model is rewritten in place, a borrowed one copied
/// once).
pub(crate) fn lower_int8(model: Cow<'_, ModelProto>) -> Result<(ModelProto, LowerReport)> {
    let (lowered, constants) = run_stage(model, rules::CONSTANTS)?;
    let (lowered, products) = run_stage(Cow::Owned(lowered), rules::INT8)?;
    let (lowered, pairs) = run_stage(Cow::Owned(lowered), rules::EXACT_QDQ)?;
    let report = LowerReport {
        convs: products.count(int8_conv::COUNT),
        wide_weight_convs: products.count(int8_conv::WIDE_WEIGHTS),
        matmuls: products.count(int8_matmul::COUNT),
        six_bit_weight_products: products.count(int8_conv::SIX_BIT_WEIGHTS),
        fused_bias_adds: products.count(int8_matmul::BIAS),
        fused_relus: products.count(int8_conv::RELU),
        quant_dequants: pairs.count(quant_dequant::COUNT),
        dequantized_constants: constants.count(constant_dequantize::COUNT),
        left_to_tract: products.refused,
    };
    Ok((lowered, report))
}

/// Tract's float path for a QDQ file: only its 16-bit pairs become exact ops and its 16-bit
/// constants floats, since tract reads 8-bit codes only. None when there are none. (The count:
/// pairs and constants.)
pub(crate) fn lower_wide_pairs(model: &ModelProto) -> Result<Option<(ModelProto, usize)>> {
    let Some(g) = model.graph.as_ref() else { return Ok(None) };
    let int16 = tract_onnx::pb::tensor_proto::DataType::Int16 as i32;
    // A 16-bit pair (its zero point) or constant (its codes) anywhere.
    let int16_names: std::collections::HashSet<&str> =
        g.initializer.iter().filter(|t| t.data_type == int16).map(|t| t.name.as_str()).collect();
    let wide = g.node.iter().any(|n| {
        crate::graph::proto::is_qdq_op(n, "DequantizeLinear")
            && n.input.iter().any(|i| int16_names.contains(i.as_str()))
    });
    if !wide {
        return Ok(None);
    }
    let (lowered, done) = run_stage(Cow::Borrowed(model), rules::WIDE_QDQ)?;
    Ok(Some((lowered, done.count(quant_dequant::COUNT) + done.count(constant_dequantize::COUNT))))
}

/// The fuse and fold stages, attentions computing in `attention`, float convolutions on our
/// kernels when `float_convs` (an owned model is rewritten in place, a borrowed one copied
/// once).
pub(crate) fn fuse(
    model: Cow<'_, ModelProto>,
    attention: AttentionPrecision,
    float_convs: float_conv::FloatConvs,
) -> Result<(ModelProto, FuseReport)> {
    let attention_rule = rules::attention_rule(attention);
    let (model, casts) = run_stage(model, rules::CASTS)?;
    let (fused, f) = run_stage(Cow::Owned(model), &rules::fusions(&attention_rule, float_convs))?;
    let (fused, folded) = run_stage(Cow::Owned(fused), rules::FOLD)?;
    let mut report = fuse_report(&f, &folded, attention);
    report.constant_casts = casts.count(constant_cast::COUNT);
    Ok((fused, report))
}

fn fuse_report(f: &StageReport, folded: &StageReport, attention: AttentionPrecision) -> FuseReport {
    FuseReport {
        attentions: f.count(attention::COUNT),
        resizes: f.count(bilinear_resize::COUNT),
        group_norms: f.count(group_norm::COUNT),
        layer_norms: f.count(layer_norm::COUNT),
        gcts: f.count(gct::COUNT),
        max_pools: f.count(max_pool::COUNT),
        interleaved_attentions: f.count(attention::INTERLEAVED),
        gelus_in_matmul: f.count(gelu_into_matmul::COUNT),
        pointwise_heads: f.count(pointwise_head::COUNT),
        pointwise_before_resize: f.count(pointwise_before_resize::COUNT),
        resizes_into_conv: f.count(resize_into_int8_conv::COUNT),
        layer_norms_into_matmul: folded.count(layer_norm_into_matmul::COUNT),
        relus_into_conv: f.count(relu_into_int8_conv::COUNT),
        residuals_in_matmul: f.count(residual_into_matmul::COUNT),
        float_convs: f.count(float_conv::COUNT),
        absorbed_quant_dequants: f.count(rules::ABSORBED),
        bf16_attention: attention == AttentionPrecision::Bf16,
        binned_key_attention: attention == AttentionPrecision::BinnedKeys,
        constant_casts: 0,
        fallback: None,
    }
}
