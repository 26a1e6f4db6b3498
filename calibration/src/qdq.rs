//! Writes the standard QDQ form: `QuantizeLinear -> DequantizeLinear` on each quantized node's
//! activation (per tensor: int8 symmetric, or uint8 with a zero point; see `range`) and an int8
//! weight behind `DequantizeLinear` (per output channel). Any QDQ-aware runtime (ONNX Runtime,
//! tract) can load it; integer kernels recognise the pattern. The 16-bit activations of
//! `crate::wide` and the 16-bit weights of the layers `--max-drift` lifts use ONNX Runtime's
//! contrib-domain ops, as its own quantizer writes `QInt16`.

use std::collections::{BTreeMap, HashMap, HashSet};

use tract_onnx::pb::{
    attribute_proto::AttributeType, tensor_proto::DataType, AttributeProto, ModelProto, NodeProto,
    OperatorSetIdProto, TensorProto,
};

use crate::plan::Target;
use crate::range::{ActivationQuantizer, LEVELS};
use crate::{Error, Result};

fn scalar_f32(name: String, v: f32) -> TensorProto {
    TensorProto {
        name,
        data_type: DataType::Float as i32,
        raw_data: v.to_le_bytes().to_vec(),
        ..Default::default()
    }
}

fn int8_tensor(name: String, dims: Vec<i64>, v: &[i8]) -> TensorProto {
    TensorProto {
        name,
        dims,
        data_type: DataType::Int8 as i32,
        raw_data: v.iter().map(|&x| x as u8).collect(),
        ..Default::default()
    }
}

pub(crate) fn f32_values(t: &TensorProto) -> Result<Vec<f32>> {
    if t.data_type != DataType::Float as i32 {
        return Err(Error::Invalid(format!("weight {} is not float32", t.name)));
    }
    if !t.raw_data.is_empty() {
        Ok(t.raw_data
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    } else {
        Ok(t.float_data.clone())
    }
}

fn int16_tensor(name: String, dims: Vec<i64>, v: &[i16]) -> TensorProto {
    TensorProto {
        name,
        dims,
        data_type: DataType::Int16 as i32,
        raw_data: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        ..Default::default()
    }
}

fn zero_point_tensor(name: String, q: &ActivationQuantizer) -> TensorProto {
    let (data_type, raw_data) = match (q.bits, q.unsigned) {
        (16, _) => (DataType::Int16, (q.zero_point as i16).to_le_bytes().to_vec()),
        (_, true) => (DataType::Uint8, vec![q.zero_point as u8]),
        _ => (DataType::Int8, vec![q.zero_point as i8 as u8]),
    };
    TensorProto { name, data_type: data_type as i32, raw_data, ..Default::default() }
}

/// ONNX Runtime's contrib domain: 16-bit `QuantizeLinear`/`DequantizeLinear` in a graph below
/// opset 21, as its own quantizer writes them (the standard ops take 16 bits from opset 21 on,
/// which would change the meaning of other ops in an opset-17 export).
pub const CONTRIB_DOMAIN: &str = "com.microsoft";

/// Symmetric per-channel int8 quantization of a weight along `axis`: (values, scales).
pub fn quantize_weight(values: &[f32], dims: &[i64], axis: usize) -> (Vec<i8>, Vec<f32>) {
    let (q, s) = quantize_weight_levels(values, dims, axis, LEVELS as f32);
    (q.into_iter().map(|v| v as i8).collect(), s)
}

/// Weight codes and per-channel scales chosen by the calibration (`crate::gptq`) rather than by
/// rounding to nearest, by (weight name, bits).
pub type RoundedWeights = BTreeMap<(String, u8), (Vec<i8>, Vec<f32>)>;

/// The largest code of `bits`-bit weights (6 or 8).
pub fn weight_levels(bits: u8) -> f32 {
    if bits == 6 {
        WEIGHT6_LEVELS as f32
    } else {
        LEVELS as f32
    }
}

/// Round-to-nearest codes and scales of 6- or 8-bit weights.
pub fn quantize_weight_bits(
    values: &[f32],
    dims: &[i64],
    axis: usize,
    bits: u8,
) -> (Vec<i8>, Vec<f32>) {
    if bits == 6 {
        quantize_weight6(values, dims, axis)
    } else {
        quantize_weight(values, dims, axis)
    }
}

/// Codes of 6-bit weights (`--weight-bits 6`): symmetric over +-32, the range within which
/// AVX2's `vpmaddubsw` step cannot saturate (`edge_depth_kernels::conv::AVX2_BYTE_STEP_MAX_WEIGHT`).
pub const WEIGHT6_LEVELS: u8 = edge_depth_kernels::conv::AVX2_BYTE_STEP_MAX_WEIGHT;

/// Symmetric per-channel quantization of a weight along `axis` to int8 codes within
/// +-`WEIGHT6_LEVELS`: (values, scales). With so few levels each channel's range is clipped
/// where the squared rounding error is least (`CLIP_RATIOS` of its absolute maximum).
pub fn quantize_weight6(values: &[f32], dims: &[i64], axis: usize) -> (Vec<i8>, Vec<f32>) {
    let (q, s) = quantize_weight_clipped(values, dims, axis, WEIGHT6_LEVELS as f32);
    (q.into_iter().map(|v| v as i8).collect(), s)
}

/// The clipping ratios the 6-bit weights try per channel, in fiftieths: 0.50, 0.52, .., 1.00.
const CLIP_RATIOS: std::ops::RangeInclusive<u32> = 25..=50;

/// As `quantize_weight_levels`, each channel's scale the one of `CLIP_RATIOS` x its absolute
/// maximum / levels with the least squared error over the channel's values.
fn quantize_weight_clipped(
    values: &[f32],
    dims: &[i64],
    axis: usize,
    levels: f32,
) -> (Vec<i32>, Vec<f32>) {
    let (_, max_scales) = quantize_weight_levels(values, dims, axis, levels);
    let dims: Vec<usize> = dims.iter().map(|&d| d as usize).collect();
    let channels = dims[axis];
    let inner: usize = dims[axis + 1..].iter().product();
    let channel_of = |i: usize| (i / inner) % channels;
    let rounded = |v: f32, s: f32| (v / s).round().clamp(-levels, levels);
    let mut errors = vec![vec![0f64; CLIP_RATIOS.count()]; channels];
    for (i, &v) in values.iter().enumerate() {
        let c = channel_of(i);
        for (e, r) in errors[c].iter_mut().zip(CLIP_RATIOS) {
            let s = max_scales[c] * r as f32 / 50.0;
            *e += ((v - rounded(v, s) * s) as f64).powi(2);
        }
    }
    let scales: Vec<f32> = errors
        .iter()
        .zip(&max_scales)
        .map(|(e, &s)| {
            let best = (0..e.len()).min_by(|&a, &b| e[a].total_cmp(&e[b])).unwrap_or(e.len() - 1);
            s * (*CLIP_RATIOS.start() + best as u32) as f32 / 50.0
        })
        .collect();
    let q =
        values.iter().enumerate().map(|(i, &v)| rounded(v, scales[channel_of(i)]) as i32).collect();
    (q, scales)
}

/// Codes of 16-bit weights: symmetric over +-32639, the largest code that splits into two int8
/// planes without the kernels' extra channel of ones (`edge_depth_kernels::conv_w16`).
pub const WEIGHT16_LEVELS: i16 = edge_depth_kernels::conv_w16::BALANCED_MAX;

/// Symmetric per-channel 16-bit quantization of a weight along `axis`: (values, scales).
pub fn quantize_weight16(values: &[f32], dims: &[i64], axis: usize) -> (Vec<i16>, Vec<f32>) {
    let (q, s) = quantize_weight_levels(values, dims, axis, WEIGHT16_LEVELS as f32);
    (q.into_iter().map(|v| v as i16).collect(), s)
}

/// Per-channel codes in [-levels, levels] (scale: the channel's absolute maximum / levels).
fn quantize_weight_levels(
    values: &[f32],
    dims: &[i64],
    axis: usize,
    levels: f32,
) -> (Vec<i32>, Vec<f32>) {
    let dims: Vec<usize> = dims.iter().map(|&d| d as usize).collect();
    let channels = dims[axis];
    let inner: usize = dims[axis + 1..].iter().product();
    let channel_of = |i: usize| (i / inner) % channels;
    let mut absmax = vec![0f32; channels];
    for (i, &v) in values.iter().enumerate() {
        let c = channel_of(i);
        absmax[c] = absmax[c].max(v.abs());
    }
    let scales: Vec<f32> = absmax.iter().map(|&m| if m > 0.0 { m / levels } else { 1.0 }).collect();
    let q = values
        .iter()
        .enumerate()
        .map(|(i, &v)| (v / scales[channel_of(i)]).round().clamp(-levels, levels) as i32)
        .collect();
    (q, scales)
}

fn node(
    op: &str,
    name: String,
    inputs: Vec<String>,
    output: String,
    axis: Option<i64>,
) -> NodeProto {
    let attribute = axis
        .map(|a| {
            vec![AttributeProto {
                name: "axis".into(),
                r#type: AttributeType::Int as i32,
                i: a,
                ..Default::default()
            }]
        })
        .unwrap_or_default();
    NodeProto {
        input: inputs,
        output: vec![output],
        name,
        op_type: op.into(),
        attribute,
        ..Default::default()
    }
}

/// Rewrites `model` in place: `quantizers` maps activation names to their quantization,
/// `bias_corrections` Conv nodes to the amount taken off each output channel's bias (see `bias`),
/// `rounded` the weights whose codes the calibration chose (see `gptq`; the others round to nearest).
pub fn insert_qdq(
    model: &mut ModelProto,
    targets: &[Target],
    quantizers: &BTreeMap<String, ActivationQuantizer>,
    bias_corrections: &BTreeMap<String, Vec<f32>>,
    rounded: &RoundedWeights,
) -> Result<()> {
    let g = model.graph.as_mut().ok_or_else(|| Error::Invalid("model has no graph".into()))?;
    let by_node: HashMap<&str, &Target> = targets.iter().map(|t| (t.node.as_str(), t)).collect();
    let weights: HashMap<String, TensorProto> =
        g.initializer.iter().map(|t| (t.name.clone(), t.clone())).collect();
    let mut new_nodes = Vec::with_capacity(g.node.len() + 4 * targets.len());
    let mut new_inits = Vec::new();
    let mut done_acts: HashMap<String, String> = HashMap::new();
    let mut done_weights: HashMap<(String, u8), String> = HashMap::new();
    let mut wide = false;
    for mut n in std::mem::take(&mut g.node) {
        if let Some(t) = by_node.get(n.name.as_str()) {
            let act_dq = match done_acts.get(&t.activation) {
                Some(dq) => dq.clone(),
                None => {
                    let aq = quantizers.get(&t.activation).ok_or_else(|| {
                        Error::Invalid(format!("no range for activation {}", t.activation))
                    })?;
                    let (sn, zn) =
                        (format!("{}_scale", t.activation), format!("{}_zero_point", t.activation));
                    new_inits.push(scalar_f32(sn.clone(), aq.scale));
                    new_inits.push(zero_point_tensor(zn.clone(), aq));
                    let q = format!("{}_quantized", t.activation);
                    let dq = format!("{}_dequantized", t.activation);
                    let domain = if aq.bits == 16 { CONTRIB_DOMAIN } else { "" };
                    wide |= aq.bits == 16;
                    new_nodes.push(NodeProto {
                        domain: domain.into(),
                        ..node(
                            "QuantizeLinear",
                            format!("{}_QuantizeLinear", t.activation),
                            vec![t.activation.clone(), sn.clone(), zn.clone()],
                            q.clone(),
                            None,
                        )
                    });
                    new_nodes.push(NodeProto {
                        domain: domain.into(),
                        ..node(
                            "DequantizeLinear",
                            format!("{}_DequantizeLinear", t.activation),
                            vec![q, sn, zn],
                            dq.clone(),
                            None,
                        )
                    });
                    done_acts.insert(t.activation.clone(), dq.clone());
                    dq
                }
            };
            let wide_weight = t.weight_bits == 16;
            let w_dq = match done_weights.get(&(t.weight.clone(), t.weight_bits)) {
                Some(dq) => dq.clone(),
                None => {
                    let w = weights.get(&t.weight).ok_or_else(|| {
                        Error::Invalid(format!("weight {} is not an initializer", t.weight))
                    })?;
                    let suffix = match t.weight_bits {
                        16 => "_16",
                        6 => "_6",
                        _ => "",
                    };
                    let (qn, sn, zn) = (
                        format!("{}_quantized{suffix}", t.weight),
                        format!("{}_scale{suffix}", t.weight),
                        format!("{}_zero_point{suffix}", t.weight),
                    );
                    let values = f32_values(w)?;
                    let s = if wide_weight {
                        let (q, s) = quantize_weight16(&values, &w.dims, t.weight_axis);
                        new_inits.push(int16_tensor(qn.clone(), w.dims.clone(), &q));
                        s
                    } else {
                        let (q, s) = match rounded.get(&(t.weight.clone(), t.weight_bits)) {
                            Some((q, s)) => (q.clone(), s.clone()),
                            None => {
                                quantize_weight_bits(&values, &w.dims, t.weight_axis, t.weight_bits)
                            }
                        };
                        new_inits.push(int8_tensor(qn.clone(), w.dims.clone(), &q));
                        s
                    };
                    let c = s.len() as i64;
                    new_inits.push(TensorProto {
                        name: sn.clone(),
                        dims: vec![c],
                        data_type: DataType::Float as i32,
                        raw_data: s.iter().flat_map(|x| x.to_le_bytes()).collect(),
                        ..Default::default()
                    });
                    new_inits.push(if wide_weight {
                        int16_tensor(zn.clone(), vec![c], &vec![0; c as usize])
                    } else {
                        int8_tensor(zn.clone(), vec![c], &vec![0; c as usize])
                    });
                    wide |= wide_weight;
                    let dq = format!("{}_dequantized{suffix}", t.weight);
                    new_nodes.push(NodeProto {
                        domain: if wide_weight { CONTRIB_DOMAIN.into() } else { String::new() },
                        ..node(
                            "DequantizeLinear",
                            format!("{}_DequantizeLinear{suffix}", t.weight),
                            vec![qn, sn, zn],
                            dq.clone(),
                            Some(t.weight_axis as i64),
                        )
                    });
                    done_weights.insert((t.weight.clone(), t.weight_bits), dq.clone());
                    dq
                }
            };
            n.input[0] = act_dq;
            n.input[1] = w_dq;
            // (Bias corrections are measured for 8-bit weights: other layers keep their bias.)
            if let Some(corr) = bias_corrections.get(&n.name).filter(|_| t.weight_bits == 8) {
                let bias = match n.input.get(2).filter(|b| !b.is_empty()) {
                    Some(b) => f32_values(weights.get(b).ok_or_else(|| {
                        Error::Invalid(format!("bias {b} of {} is not an initializer", n.name))
                    })?)?,
                    None => vec![0.0; corr.len()],
                };
                if bias.len() != corr.len() {
                    return Err(Error::Invalid(format!(
                        "bias of {} has {} values for {} output channels",
                        n.name,
                        bias.len(),
                        corr.len()
                    )));
                }
                let name = format!("{}_bias_corrected", n.name);
                let values: Vec<f32> = bias.iter().zip(corr).map(|(b, c)| b - c).collect();
                new_inits.push(TensorProto {
                    name: name.clone(),
                    dims: vec![values.len() as i64],
                    data_type: DataType::Float as i32,
                    raw_data: values.iter().flat_map(|x| x.to_le_bytes()).collect(),
                    ..Default::default()
                });
                n.input.resize(3, String::new());
                n.input[2] = name;
            }
        }
        new_nodes.push(n);
    }
    g.node = new_nodes;
    // Float weights nobody reads any more are dropped: the file shrinks to int8 weights.
    let used: HashSet<&str> =
        g.node.iter().flat_map(|n| n.input.iter().map(|s| s.as_str())).collect();
    let keep: Vec<TensorProto> = std::mem::take(&mut g.initializer)
        .into_iter()
        .filter(|t| used.contains(t.name.as_str()))
        .collect();
    g.initializer = keep;
    g.initializer.extend(new_inits);
    if wide && !model.opset_import.iter().any(|o| o.domain == CONTRIB_DOMAIN) {
        model.opset_import.push(OperatorSetIdProto { domain: CONTRIB_DOMAIN.into(), version: 1 });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn per_channel_weights_round_trip_within_half_a_step() {
        // Conv weight [2, 1, 1, 3]: channel 1 is 10x larger than channel 0.
        let w = [0.1, -0.2, 0.05, 1.0, -2.0, 0.5];
        let (q, s) = quantize_weight(&w, &[2, 1, 1, 3], 0);
        assert_eq!(s.len(), 2);
        assert!((s[0] - 0.2 / 127.0).abs() < 1e-9 && (s[1] - 2.0 / 127.0).abs() < 1e-9);
        assert_eq!(q[1], -127);
        assert_eq!(q[4], -127);
        for (i, &v) in w.iter().enumerate() {
            let back = q[i] as f32 * s[i / 3];
            assert!((back - v).abs() <= s[i / 3] / 2.0 + 1e-7);
        }
        // MatMul weight [in=3, out=2]: channels along axis 1.
        let (q, s) = quantize_weight(&[1.0, 0.0, 0.0, 4.0, -1.0, 2.0], &[3, 2], 1);
        assert_eq!((s[0] * 127.0, s[1] * 127.0), (1.0, 4.0));
        assert_eq!(q, vec![127, 0, 0, 127, -127, 64]);
        // An all-zero channel keeps a valid (positive) scale.
        let (_, s) = quantize_weight(&[0.0, 0.0], &[2, 1, 1, 1], 0);
        assert!(s.iter().all(|&x| x > 0.0));
    }

    #[test]
    fn six_bit_weights_clip_where_the_error_is_least() {
        // Two channels of 2001 values: a uniform spread over +-0.5 with one outlier at 1.0
        // (clipping it costs less than coarse steps for the other 2000), and the same spread
        // without it (which clips little).
        let n = 2001;
        let spread = |i: usize| (i * 7919 % 2000) as f32 / 2000.0 - 0.5;
        let w: Vec<f32> = (0..n)
            .map(|i| if i == 0 { 1.0 } else { spread(i) })
            .chain((0..n).map(|i| if i == 0 { 0.5 } else { spread(i) }))
            .collect();
        let dims = [2, n as i64, 1, 1];
        let (q, s) = quantize_weight6(&w, &dims, 0);
        let (_, unclipped) = quantize_weight_levels(&w, &dims, 0, 32.0);
        assert!(q.iter().all(|c| c.unsigned_abs() <= 32));
        for c in 0..2 {
            let channel = &w[c * n..(c + 1) * n];
            assert!(q[c * n..(c + 1) * n].iter().any(|v| v.unsigned_abs() == 32), "channel {c}");
            let err = |scale: f32| -> f64 {
                channel
                    .iter()
                    .map(|&v| ((v - (v / scale).round().clamp(-32.0, 32.0) * scale) as f64).powi(2))
                    .sum()
            };
            assert!(err(s[c]) <= err(unclipped[c]), "channel {c}");
        }
        assert!(s[0] < 0.9 * unclipped[0], "{} vs {}", s[0], unclipped[0]);
        assert!(s[1] >= 0.9 * unclipped[1], "{} vs {}", s[1], unclipped[1]);
    }
}
