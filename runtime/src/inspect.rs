//! What `edge-depth info` reports about any ONNX file: inputs, outputs, parameters, compute
//! (from tract's own cost model), op histogram and numeric precision.

use std::collections::BTreeMap;

use tract_onnx::pb::tensor_proto::DataType;
use tract_onnx::prelude::*;

use crate::model::LoadedModel;
use crate::{Error, Result};

#[derive(Debug, Clone, serde::Serialize)]
pub struct TensorInfo {
    pub name: String,
    pub shape: String,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct ModelInfo {
    pub path: String,
    pub file_bytes: u64,
    pub inputs: Vec<TensorInfo>,
    pub outputs: Vec<TensorInfo>,
    /// Values in initializers of rank >= 1 (weights), as the builder counts them.
    pub parameters: u64,
    /// Multiply-adds at the analysed input size, from tract's per-op cost model.
    pub macs: Option<u64>,
    pub gflops: Option<f64>,
    /// (width, height) the compute was counted at.
    pub analysed_size: Option<(usize, usize)>,
    pub op_histogram: BTreeMap<String, usize>,
    pub precision: String,
    pub metadata: BTreeMap<String, String>,
}

fn shape_text(v: &tract_onnx::pb::ValueInfoProto) -> String {
    use tract_onnx::pb::{tensor_shape_proto::dimension, type_proto};
    let Some(type_proto::Value::TensorType(t)) = v.r#type.as_ref().and_then(|t| t.value.as_ref())
    else {
        return "?".into();
    };
    let Some(shape) = &t.shape else { return "?".into() };
    shape
        .dim
        .iter()
        .map(|d| match &d.value {
            Some(dimension::Value::DimValue(v)) => v.to_string(),
            Some(dimension::Value::DimParam(p)) => p.clone(),
            None => "?".into(),
        })
        .collect::<Vec<_>>()
        .join("x")
}

/// Storage precision of the graph: int8 when it holds quantize/dequantize or integer ops, fp16
/// when most weight values are half floats, fp32 otherwise.
pub fn precision_of(proto: &tract_onnx::pb::ModelProto) -> &'static str {
    let Some(g) = &proto.graph else { return "unknown" };
    let int8_ops = [
        "QuantizeLinear",
        "DequantizeLinear",
        "QLinearConv",
        "QLinearMatMul",
        "ConvInteger",
        "MatMulInteger",
    ];
    if g.node.iter().any(|n| int8_ops.contains(&n.op_type.as_str())) {
        return "int8";
    }
    let (mut f16, mut f32) = (0u64, 0u64);
    for t in &g.initializer {
        let n: i64 = t.dims.iter().product();
        if t.data_type == DataType::Float16 as i32 {
            f16 += n as u64;
        } else if t.data_type == DataType::Float as i32 {
            f32 += n as u64;
        }
    }
    if f16 > f32 {
        "fp16"
    } else {
        "fp32"
    }
}

/// Inspects a loaded model; compute is counted at the model's fixed size or at `size` (w, h).
pub fn inspect(model: &LoadedModel, size: Option<(usize, usize)>) -> Result<ModelInfo> {
    let g = model.proto.graph.as_ref().ok_or_else(|| Error::InvalidModel {
        path: model.path.clone(),
        reason: "no graph".into(),
    })?;
    let init_names: std::collections::HashSet<&str> =
        g.initializer.iter().map(|t| t.name.as_str()).collect();
    let mut parameters = 0u64;
    for t in &g.initializer {
        let is_weight = [
            DataType::Float,
            DataType::Float16,
            DataType::Bfloat16,
            DataType::Double,
            DataType::Int8,
            DataType::Uint8,
        ]
        .iter()
        .any(|d| *d as i32 == t.data_type);
        if is_weight && !t.dims.is_empty() {
            parameters += t.dims.iter().product::<i64>().max(0) as u64;
        }
    }
    let mut op_histogram = BTreeMap::new();
    for n in &g.node {
        *op_histogram.entry(n.op_type.clone()).or_insert(0) += 1;
    }
    let analysed = match (model.fixed_size(), size) {
        (_, Some((w, h))) => Some((w, h)),
        (Some((h, w)), None) => Some((w, h)),
        (None, None) => None,
    };
    let macs = match analysed {
        Some((w, h)) => Some(count_macs(model, w, h)?),
        None => None,
    };
    Ok(ModelInfo {
        path: model.path.display().to_string(),
        file_bytes: model.file_bytes,
        inputs: g
            .input
            .iter()
            .filter(|i| !init_names.contains(i.name.as_str()))
            .map(|i| TensorInfo { name: i.name.clone(), shape: shape_text(i) })
            .collect(),
        outputs: g
            .output
            .iter()
            .map(|o| TensorInfo { name: o.name.clone(), shape: shape_text(o) })
            .collect(),
        parameters,
        macs,
        gflops: macs.map(|m| 2.0 * m as f64 / 1e9),
        analysed_size: analysed,
        op_histogram,
        precision: precision_of(&model.proto).into(),
        metadata: model.metadata.clone(),
    })
}

/// Sums tract's FMA cost of the convolution and matrix-product ops over the decluttered typed
/// graph at 1x3xHxW. Activations and norms, which tract also costs in FMAs, are left out: the
/// paper-style GFLOPs count multiply-adds of Conv, ConvTranspose and MatMul only.
fn count_macs(model: &LoadedModel, w: usize, h: usize) -> Result<u64> {
    let ctx = model.path.display().to_string();
    // 16-bit quantize-dequantize pairs, which tract cannot read, become our exact op first.
    let mut onnx = tract_onnx::onnx();
    crate::ops::register(&mut onnx);
    let wide = crate::graph::pipeline::lower_wide_pairs(&model.proto)?.map(|(mut p, _)| {
        crate::ops::stamp_family(&mut p, edge_depth_kernels::Isa::Portable);
        p
    });
    let typed = onnx
        .model_for_proto_model(wide.as_ref().unwrap_or(&model.proto))
        .and_then(|m| m.with_input_fact(0, f32::fact([1, 3, h, w]).into()))
        .and_then(|m| m.into_typed())
        .map_err(|e| Error::tract(format!("{ctx}: analysing the graph"), e))?;
    // Decluttered, the products are tract's canonical ops. Some files tract analyses but cannot
    // declutter as written (ONNX Runtime's Q/DQ inside an exported GroupNorm), though the
    // session's rewrites make them run: count on the typed graph as it is then.
    let typed = match typed.clone().into_decluttered() {
        Ok(decluttered) => decluttered,
        Err(_) => typed,
    };
    let mut total = 0u64;
    for node in typed.nodes() {
        let inputs: Vec<&TypedFact> = node
            .inputs
            .iter()
            .map(|i| typed.outlet_fact(*i))
            .collect::<TractResult<_>>()
            .map_err(|e| Error::tract(&ctx, e))?;
        let costs = node
            .op
            .cost(&inputs)
            .map_err(|e| Error::tract(format!("{ctx}: cost of {}", node.name), e))?;
        let op_name = node.op.name();
        let is_product =
            ["Conv", "Deconv", "EinSum", "MatMul", "Gemm"].iter().any(|k| op_name.contains(k));
        for (cost, n) in costs {
            if let (true, tract_onnx::tract_core::ops::Cost::FMA(_)) = (is_product, cost) {
                total += n
                    .to_i64()
                    .map_err(|e| Error::tract(format!("{ctx}: cost of {}", node.name), e))?
                    .max(0) as u64;
            }
        }
    }
    Ok(total)
}
