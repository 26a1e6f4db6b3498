//! fp16 storage: every float weight (initializer of rank >= 1 with more than 16 values) is
//! stored as IEEE half (`half`) and read through a `Cast` to float, so the file is about half
//! the size and any ONNX runtime loads it.
//!
//! Compute stays f32: tract folds the casts at load, so on x86 the graph runs on the f32 kernels
//! (tract's f16 kernels are ~300x slower there). The only cost is the weights' rounding to
//! 11 significant bits, which the drift figures measure.

use half::f16;
use tract_onnx::pb::{
    attribute_proto::AttributeType, tensor_proto::DataType, AttributeProto, ModelProto, NodeProto,
    TensorProto,
};

use crate::{Error, Result};

/// Weights smaller than this stay f32 (scales, shapes, scalars: no size to gain).
const MIN_VALUES: usize = 16;

/// What [`to_fp16_storage`] changed.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Fp16Report {
    pub converted_tensors: usize,
    pub converted_values: usize,
    /// Values whose magnitude exceeds the f16 range (saturated to +-65504).
    pub saturated_values: usize,
    /// Largest relative rounding error of a value in f16's normal range.
    pub max_relative_error: f32,
    /// Non-zero values below f16's normal range (6.1e-5), kept with reduced precision or as 0.
    pub subnormal_values: usize,
}

fn floats(t: &TensorProto) -> Vec<f32> {
    if t.raw_data.is_empty() {
        t.float_data.clone()
    } else {
        t.raw_data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
    }
}

/// Rewrites `model` in place (see the module comment). A model without float weights is left
/// as it is.
pub fn to_fp16_storage(model: &mut ModelProto) -> Result<Fp16Report> {
    let g = model.graph.as_mut().ok_or_else(|| Error::Invalid("model has no graph".into()))?;
    let mut report = Fp16Report::default();
    let mut casts = Vec::new();
    for t in g.initializer.iter_mut() {
        let n: i64 = t.dims.iter().product();
        if t.data_type != DataType::Float as i32 || t.dims.is_empty() || (n as usize) < MIN_VALUES {
            continue;
        }
        let values = floats(t);
        let mut raw = Vec::with_capacity(values.len() * 2);
        for &v in &values {
            let h = f16::from_f32(v);
            if v.is_finite() && h.is_infinite() {
                report.saturated_values += 1;
            }
            let h = if h.is_infinite() && v.is_finite() {
                f16::from_f32(65504.0f32.copysign(v))
            } else {
                h
            };
            if v != 0.0 && v.abs() < 6.1e-5 {
                report.subnormal_values += 1;
            } else if v != 0.0 && v.is_finite() {
                report.max_relative_error =
                    report.max_relative_error.max(((h.to_f32() - v) / v).abs());
            }
            raw.extend_from_slice(&h.to_le_bytes());
        }
        let original = std::mem::take(&mut t.name);
        t.name = format!("{original}_fp16");
        t.data_type = DataType::Float16 as i32;
        t.raw_data = raw;
        t.float_data.clear();
        report.converted_tensors += 1;
        report.converted_values += values.len();
        casts.push(NodeProto {
            name: format!("{original}_cast"),
            op_type: "Cast".into(),
            input: vec![t.name.clone()],
            output: vec![original],
            attribute: vec![AttributeProto {
                name: "to".into(),
                r#type: AttributeType::Int as i32,
                i: DataType::Float as i64,
                ..Default::default()
            }],
            ..Default::default()
        });
    }
    // Graph inputs that named a converted initializer (old IR style) would now dangle.
    let renamed: std::collections::HashSet<String> =
        casts.iter().map(|c| c.output[0].clone()).collect();
    g.input.retain(|i| !renamed.contains(&i.name));
    casts.append(&mut g.node);
    g.node = casts;
    Ok(report)
}
