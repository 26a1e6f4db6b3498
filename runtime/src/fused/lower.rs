//! Finds the float subgraphs our kernels run better than tract and replaces them, each only
//! where the intermediates have no other reader:
//! - `MatMul -> [Mul/Div by a constant scalar] -> Softmax(last axis) -> MatMul` attention
//!   (`EdgeDepthAttention`), reading transformer heads in place when its operands are the
//!   Slice -> Reshape -> Transpose head splits of a fused projection;
//! - `Resize` in linear mode with constant sizes or scales (`EdgeDepthResizeBilinear`), with a
//!   1x1 convolution that it feeds moved before it, or folded into the int8 convolution it
//!   feeds otherwise; likewise a Relu before an int8 convolution;
//! - exported GroupNorm (+ residual Add, + ReLU) and LayerNormalization (`EdgeDepthGroupNorm`,
//!   `EdgeDepthLayerNorm`), the gated channel transformation (`EdgeDepthGct`) and `MaxPool`
//!   (`EdgeDepthMaxPool`);
//! - in int8 graphs, the exact GELU after an int8 matrix product and a residual Add of its
//!   output, into its epilogue, and a layer norm before it, into its quantization;
//! - a float 1x1 convolution to a few channels (+ Relu), a depth head's last layer
//!   (`EdgeDepthPointwiseConv`).

use std::collections::HashMap;

use tract_onnx::pb::{attribute_proto::AttributeType, tensor_proto::DataType, AttributeProto, GraphProto, ModelProto, NodeProto, TensorProto};

use edge_depth_kernels::attention::AttentionPrecision;

use crate::lowering::{float_values, is_standard, splice, GraphIndex};
use crate::quantized::lower::DOMAIN;
use crate::{Error, Result};

pub const ATTENTION: &str = "EdgeDepthAttention";
pub const RESIZE: &str = "EdgeDepthResizeBilinear";
pub const GROUP_NORM: &str = "EdgeDepthGroupNorm";
pub const LAYER_NORM: &str = "EdgeDepthLayerNorm";
pub const POINTWISE: &str = "EdgeDepthPointwiseConv";
pub const GCT: &str = "EdgeDepthGct";
pub const MAX_POOL: &str = "EdgeDepthMaxPool";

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
    /// The attentions compute their products in bf16 (AMX-BF16) rather than f32.
    pub bf16_attention: bool,
    /// Set when the fused graph did not load and the session fell back to the original.
    pub fallback: Option<String>,
}

impl FuseReport {
    pub fn fused(&self) -> usize {
        self.attentions + self.resizes + self.group_norms + self.layer_norms + self.gcts + self.max_pools
    }
}

fn attr<'n>(n: &'n NodeProto, name: &str) -> Option<&'n AttributeProto> {
    n.attribute.iter().find(|a| a.name == name)
}

fn floats(t: &TensorProto) -> Option<Vec<f32>> {
    float_values(t)
}

fn int64s(t: &TensorProto) -> Option<Vec<i64>> {
    (t.data_type == DataType::Int64 as i32).then(|| {
        if t.raw_data.is_empty() {
            t.int64_data.clone()
        } else {
            t.raw_data.chunks_exact(8).map(|c| i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]])).collect()
        }
    })
}

fn standard(n: &NodeProto) -> bool {
    is_standard(n)
}

type Index<'a> = GraphIndex<'a>;

/// softmax(scale * MatMul(a, b)) . v ending at `second` (a MatMul): returns (a, b, v, scale,
/// the nodes replaced).
fn attention_at(g: &GraphProto, ix: &Index, second: usize) -> Option<(String, String, String, f32, Vec<usize>)> {
    let mm2 = &g.node[second];
    if mm2.op_type != "MatMul" || !standard(mm2) || mm2.input.len() != 2 {
        return None;
    }
    let sm_i = *ix.producer.get(mm2.input[0].as_str())?;
    let sm = &g.node[sm_i];
    let axis = attr(sm, "axis").map(|a| a.i).unwrap_or(-1);
    if sm.op_type != "Softmax" || !standard(sm) || axis != -1 || ix.sole_reader(&sm.output[0]) != Some(second) {
        return None;
    }
    let mut replaced = vec![sm_i, second];
    let mut scale = 1.0f32;
    let mut cur = *ix.producer.get(sm.input[0].as_str())?;
    let scaler = &g.node[cur];
    if (scaler.op_type == "Mul" || scaler.op_type == "Div") && standard(scaler) && scaler.input.len() == 2 {
        if ix.sole_reader(&scaler.output[0]) != Some(sm_i) {
            return None;
        }
        let (value, konst) = match (ix.scalar(&scaler.input[1]), ix.scalar(&scaler.input[0])) {
            (Some(k), _) => (&scaler.input[0], k),
            (None, Some(k)) if scaler.op_type == "Mul" => (&scaler.input[1], k),
            _ => return None,
        };
        scale = if scaler.op_type == "Div" { 1.0 / konst } else { konst };
        if !scale.is_finite() {
            return None;
        }
        replaced.push(cur);
        cur = *ix.producer.get(value.as_str())?;
        if ix.sole_reader(value) != Some(replaced[2]) {
            return None;
        }
    } else if ix.sole_reader(&sm.input[0]) != Some(sm_i) {
        return None;
    }
    let mm1 = &g.node[cur];
    if mm1.op_type != "MatMul" || !standard(mm1) || mm1.input.len() != 2 {
        return None;
    }
    replaced.push(cur);
    Some((mm1.input[0].clone(), mm1.input[1].clone(), mm2.input[1].clone(), scale, replaced))
}

fn float_attr(name: &str, f: f32) -> AttributeProto {
    AttributeProto { name: name.into(), r#type: AttributeType::Float as i32, f, ..Default::default() }
}

fn int_attr(name: &str, i: i64) -> AttributeProto {
    AttributeProto { name: name.into(), r#type: AttributeType::Int as i32, i, ..Default::default() }
}

/// The only reader of `value` when it is a standard node of type `op`.
fn sole_reader_of<'a>(g: &'a GraphProto, ix: &Index, value: &str, op: &str) -> Option<(usize, &'a NodeProto)> {
    let i = ix.sole_reader(value)?;
    let n = &g.node[i];
    (n.op_type == op && standard(n)).then_some((i, n))
}

/// For a binary node reading `value`: its constant float operand.
fn other_constant(ix: &Index, n: &NodeProto, value: &str) -> Option<(String, Vec<f32>)> {
    if n.input.len() != 2 {
        return None;
    }
    let other = if n.input[0] == value { &n.input[1] } else if n.input[1] == value { &n.input[0] } else { return None };
    Some((other.clone(), floats(ix.init.get(other.as_str())?)?))
}

/// The gated channel transformation as MonoFormer exports it, found from its `Mul(x, x)` `at`:
/// ReduceSum(hw) -> Add eps -> Sqrt -> Mul alpha = e; Mul(e, e) -> ReduceMean(c) -> Add eps ->
/// Sqrt -> Div(gamma, .) = n; Mul(e, n) -> Add beta -> Tanh -> Add 1 -> Mul(x, .). Every
/// intermediate read only inside the chain. Returns the fused node (inputs x, alpha, gamma,
/// beta) and the nodes it replaces, the last one first.
fn gct_at(g: &GraphProto, ix: &Index, at: usize) -> Option<(NodeProto, Vec<usize>)> {
    let square = &g.node[at];
    if square.op_type != "Mul" || !standard(square) || square.input.len() != 2 || square.input[0] != square.input[1] {
        return None;
    }
    let x = square.input[0].as_str();
    let scalar = |n: &NodeProto, value: &str| other_constant(ix, n, value).filter(|(_, v)| v.len() == 1).map(|(_, v)| v[0]);
    let axes = |n: &NodeProto| match n.input.get(1).filter(|a| !a.is_empty()) {
        Some(a) => ix.init.get(a.as_str()).and_then(|t| int64s(t)),
        None => attr(n, "axes").map(|a| a.ints.clone()),
    };
    let keeps_dims = |n: &NodeProto| attr(n, "keepdims").is_none_or(|a| a.i == 1);
    let (sum_i, sum) = sole_reader_of(g, ix, &square.output[0], "ReduceSum")?;
    if axes(sum)? != [2, 3] || !keeps_dims(sum) {
        return None;
    }
    let (eps_i, eps) = sole_reader_of(g, ix, &sum.output[0], "Add")?;
    let epsilon = scalar(eps, &sum.output[0])?;
    let (l2_i, l2) = sole_reader_of(g, ix, &eps.output[0], "Sqrt")?;
    let (emb_i, emb) = sole_reader_of(g, ix, &l2.output[0], "Mul")?;
    let (alpha, _) = other_constant(ix, emb, &l2.output[0])?;
    let e = emb.output[0].as_str();
    // e is read by Mul(e, e) and by Mul(e, n), nothing else.
    let mut readers = ix.readers.get(e)?.clone();
    readers.sort_unstable();
    readers.dedup();
    let [r0, r1] = readers[..] else { return None };
    let squares_e = |i: usize| g.node[i].op_type == "Mul" && g.node[i].input.iter().all(|v| v == e);
    let (esq_i, scaled_i) = if squares_e(r0) { (r0, r1) } else if squares_e(r1) { (r1, r0) } else { return None };
    let esq = &g.node[esq_i];
    let (mean_i, mean) = sole_reader_of(g, ix, &esq.output[0], "ReduceMean")?;
    if attr(mean, "axes").map(|a| a.ints.clone()).or_else(|| axes(mean))? != [1] || !keeps_dims(mean) {
        return None;
    }
    let (eps2_i, eps2) = sole_reader_of(g, ix, &mean.output[0], "Add")?;
    let epsilon_mean = scalar(eps2, &mean.output[0])?;
    let (rms_i, rms) = sole_reader_of(g, ix, &eps2.output[0], "Sqrt")?;
    let (div_i, div) = sole_reader_of(g, ix, &rms.output[0], "Div")?;
    if div.input.len() != 2 || div.input[1] != rms.output[0] || !ix.init.contains_key(div.input[0].as_str()) {
        return None;
    }
    let gamma = div.input[0].clone();
    let scaled = &g.node[scaled_i];
    if !standard(scaled) || scaled.op_type != "Mul" || ix.sole_reader(&div.output[0]) != Some(scaled_i) || !scaled.input.iter().any(|v| v == e) {
        return None;
    }
    let (shift_i, shift) = sole_reader_of(g, ix, &scaled.output[0], "Add")?;
    let (beta, _) = other_constant(ix, shift, &scaled.output[0])?;
    let (tanh_i, tanh) = sole_reader_of(g, ix, &shift.output[0], "Tanh")?;
    let (gate_i, gate) = sole_reader_of(g, ix, &tanh.output[0], "Add")?;
    let (out_i, out) = sole_reader_of(g, ix, &gate.output[0], "Mul")?;
    if scalar(gate, &tanh.output[0])? != 1.0 || !out.input.iter().any(|v| v == x) {
        return None;
    }
    let node = NodeProto {
        name: out.name.clone(),
        op_type: GCT.into(),
        domain: DOMAIN.into(),
        input: vec![x.to_string(), alpha, gamma, beta],
        output: out.output.clone(),
        attribute: vec![float_attr("epsilon", epsilon), float_attr("epsilon_mean", epsilon_mean)],
        ..Default::default()
    };
    Some((node, vec![out_i, at, sum_i, eps_i, l2_i, emb_i, esq_i, mean_i, eps2_i, rms_i, div_i, scaled_i, shift_i, tanh_i, gate_i]))
}

/// A 2-D `MaxPool` without dilation, ceil rounding, auto padding or indices output.
fn max_pool_node(n: &NodeProto) -> Option<NodeProto> {
    if n.op_type != "MaxPool" || !standard(n) || n.output.iter().skip(1).any(|o| !o.is_empty()) {
        return None;
    }
    let ints = |name: &str| attr(n, name).map(|a| a.ints.clone());
    let kernel = ints("kernel_shape").filter(|k| k.len() == 2 && k.iter().all(|&v| v > 0))?;
    let strides = ints("strides").unwrap_or(vec![1, 1]);
    let pads = ints("pads").unwrap_or(vec![0; 4]);
    let plain = attr(n, "ceil_mode").is_none_or(|a| a.i == 0)
        && attr(n, "storage_order").is_none_or(|a| a.i == 0)
        && attr(n, "auto_pad").is_none_or(|a| a.s.is_empty() || a.s == b"NOTSET")
        && ints("dilations").is_none_or(|d| d.iter().all(|&v| v == 1));
    if !plain || strides.len() != 2 || strides.iter().any(|&v| v < 1) || pads.len() != 4 || pads.iter().any(|&v| v < 0) {
        return None;
    }
    let ints_attr = |name: &str, v: Vec<i64>| AttributeProto { name: name.into(), r#type: AttributeType::Ints as i32, ints: v, ..Default::default() };
    Some(NodeProto {
        name: n.name.clone(),
        op_type: MAX_POOL.into(),
        domain: DOMAIN.into(),
        input: vec![n.input[0].clone()],
        output: vec![n.output[0].clone()],
        attribute: vec![ints_attr("kernel_shape", kernel), ints_attr("strides", strides), ints_attr("pads", pads)],
        ..Default::default()
    })
}

/// GroupNorm as exported: Reshape [n, G, -1] -> InstanceNormalization (identity affine) ->
/// Reshape [n, C, H, W] -> Mul gamma -> Add beta [-> Relu], found from its InstanceNormalization
/// `at`. Returns the fused node and the nodes it replaces, the last one first.
fn group_norm_at(g: &GraphProto, ix: &Index, at: usize, with_residual: bool) -> Option<(NodeProto, Vec<usize>)> {
    let inorm = &g.node[at];
    if inorm.op_type != "InstanceNormalization" || !standard(inorm) || inorm.input.len() != 3 {
        return None;
    }
    let to_groups_i = *ix.producer.get(inorm.input[0].as_str())?;
    let to_groups = &g.node[to_groups_i];
    if to_groups.op_type != "Reshape" || !standard(to_groups) || ix.sole_reader(&inorm.input[0]) != Some(at) {
        return None;
    }
    let group_shape = int64s(ix.init.get(to_groups.input.get(1)?.as_str())?)?;
    let groups = match group_shape[..] {
        [_, g, _] if g > 0 => g as usize,
        _ => return None,
    };
    let (scale, bias) = (floats(ix.init.get(inorm.input[1].as_str())?)?, floats(ix.init.get(inorm.input[2].as_str())?)?);
    if scale.len() != groups || bias.len() != groups || scale.iter().any(|&s| s != 1.0) || bias.iter().any(|&b| b != 0.0) {
        return None;
    }
    let epsilon = attr(inorm, "epsilon").map(|a| a.f).unwrap_or(1e-5);
    let (back_i, back) = sole_reader_of(g, ix, &inorm.output[0], "Reshape")?;
    let shape = int64s(ix.init.get(back.input.get(1)?.as_str())?)?;
    if shape.len() != 4 || shape.iter().any(|&d| d < 1) {
        return None;
    }
    let channels = shape[1] as usize;
    let (mul_i, mul) = sole_reader_of(g, ix, &back.output[0], "Mul")?;
    let (gamma, gamma_values) = other_constant(ix, mul, &back.output[0])?;
    let (add_i, add) = sole_reader_of(g, ix, &mul.output[0], "Add")?;
    let (beta, beta_values) = other_constant(ix, add, &mul.output[0])?;
    if gamma_values.len() != channels || beta_values.len() != channels || channels % groups != 0 {
        return None;
    }
    let mut replaced = vec![add_i, mul_i, back_i, at, to_groups_i];
    // A residual added next (a ResNet block's norm3(conv3) + shortcut): the other operand of an
    // Add that is not a constant; it is defined before that Add, so before the fused node.
    let mut tail = add.output[0].clone();
    let mut residual = None;
    if let Some((res_i, res)) = sole_reader_of(g, ix, &tail, "Add").filter(|_| with_residual) {
        let other = if res.input.first() == Some(&tail) { res.input.get(1) } else { res.input.first() };
        if let Some(other) = other.filter(|o| res.input.len() == 2 && !o.is_empty() && !ix.init.contains_key(o.as_str()) && o.as_str() != tail) {
            residual = Some(other.clone());
            replaced.insert(0, res_i);
            tail = res.output[0].clone();
        }
    }
    let relu = sole_reader_of(g, ix, &tail, "Relu");
    let output = match relu {
        Some((relu_i, r)) => {
            replaced.insert(0, relu_i);
            r.output[0].clone()
        }
        None => tail,
    };
    let node = NodeProto {
        name: format!("{}.group_norm", inorm.name),
        op_type: GROUP_NORM.into(),
        domain: DOMAIN.into(),
        input: [to_groups.input[0].clone(), gamma, beta].into_iter().chain(residual).collect(),
        output: vec![output],
        attribute: vec![int_attr("groups", groups as i64), float_attr("epsilon", epsilon), int_attr("relu", relu.is_some() as i64)],
        ..Default::default()
    };
    Some((node, replaced))
}

/// LayerNormalization over the last axis with constant scale (and bias), only its first output read.
fn layer_norm_node(ix: &Index, n: &NodeProto) -> Option<NodeProto> {
    if n.op_type != "LayerNormalization" || !standard(n) || !(2..=3).contains(&n.input.len()) {
        return None;
    }
    if attr(n, "axis").map(|a| a.i).unwrap_or(-1) != -1 || n.output.iter().skip(1).any(|o| !o.is_empty() && ix.readers.contains_key(o.as_str())) {
        return None;
    }
    let scale = floats(ix.init.get(n.input[1].as_str())?)?;
    let bias = n.input.get(2).filter(|b| !b.is_empty());
    if let Some(b) = bias {
        if floats(ix.init.get(b.as_str())?)?.len() != scale.len() {
            return None;
        }
    }
    let epsilon = attr(n, "epsilon").map(|a| a.f).unwrap_or(1e-5);
    let mut input = vec![n.input[0].clone(), n.input[1].clone()];
    input.extend(bias.cloned());
    Some(NodeProto {
        name: n.name.clone(),
        op_type: LAYER_NORM.into(),
        domain: DOMAIN.into(),
        input,
        output: vec![n.output[0].clone()],
        attribute: vec![float_attr("epsilon", epsilon)],
        ..Default::default()
    })
}

/// One head-split operand of an attention: `Transpose(perm)` of `Reshape([n, t, H, D])` of an
/// optional last-axis `Slice` of X [n, t, W], each the only reader of the one before. Returns
/// (X, the slice's first column, H, D, the nodes to remove).
fn head_split(g: &GraphProto, ix: &Index, value: &str, perm: &[i64]) -> Option<(String, i64, i64, i64, Vec<usize>)> {
    let t_i = *ix.producer.get(value)?;
    let t = &g.node[t_i];
    if t.op_type != "Transpose" || !standard(t) || attr(t, "perm").map(|a| a.ints.as_slice()) != Some(perm) || ix.sole_reader(value).is_none() {
        return None;
    }
    let r_i = *ix.producer.get(t.input[0].as_str())?;
    let r = &g.node[r_i];
    if r.op_type != "Reshape" || !standard(r) || ix.sole_reader(&t.input[0]) != Some(t_i) {
        return None;
    }
    let (heads, dim) = match int64s(ix.init.get(r.input.get(1)?.as_str())?)?[..] {
        [n, t, h, d] if n > 0 && t > 0 && h > 0 && d > 0 => (h, d),
        _ => return None,
    };
    let mut removed = vec![t_i, r_i];
    let (x, offset) = match ix.produced_by(&r.input[0], "Slice") {
        Some(s) if ix.sole_reader(&r.input[0]) == Some(r_i) => {
            let konst = |i: usize| s.input.get(i).filter(|n| !n.is_empty()).and_then(|n| ix.init.get(n.as_str())).and_then(|t| int64s(t));
            let (starts, ends, axes) = (konst(1)?, konst(2)?, konst(3)?);
            let steps = konst(4).unwrap_or(vec![1]);
            if starts.len() != 1 || ends.len() != 1 || !(axes == [-1] || axes == [2]) || steps != [1] || starts[0] < 0 || ends[0] - starts[0] != heads * dim {
                return None;
            }
            removed.push(*ix.producer.get(r.input[0].as_str())?);
            (s.input[0].clone(), starts[0])
        }
        Some(_) => return None,
        None => (r.input[0].clone(), 0),
    };
    Some((x, offset, heads, dim, removed))
}

/// An attention whose operands are the interleaved heads of [n, t, W] tensors (transformer
/// style: Slice -> Reshape -> Transpose of a fused QKV projection) and whose output is
/// transposed back to [n, t, H, dv]: the fused op reads and writes the heads in place, and the
/// four transposes (copies) and three slices (copies) go. Returns the inputs, the attributes,
/// the output value and the extra nodes replaced.
fn interleaved_heads(g: &GraphProto, ix: &Index, a: &str, b: &str, v: &str, context: &str) -> Option<([String; 3], Vec<AttributeProto>, String, Vec<usize>)> {
    let (xq, oq, hq, dq, mut removed) = head_split(g, ix, a, &[0, 2, 1, 3])?;
    let (xk, ok, hk, dk, rk) = head_split(g, ix, b, &[0, 2, 3, 1])?;
    let (xv, ov, hv, dv, rv) = head_split(g, ix, v, &[0, 2, 1, 3])?;
    let (back_i, back) = sole_reader_of(g, ix, context, "Transpose")?;
    if hq != hk || hq != hv || dq != dk || attr(back, "perm").map(|a| a.ints.as_slice()) != Some(&[0, 2, 1, 3][..]) {
        return None;
    }
    removed.extend(rk);
    removed.extend(rv);
    removed.push(back_i);
    let attrs = vec![
        int_attr("heads", hq),
        int_attr("head_dim", dq),
        int_attr("value_dim", dv),
        AttributeProto { name: "offsets".into(), r#type: AttributeType::Ints as i32, ints: vec![oq, ok, ov], ..Default::default() },
    ];
    Some(([xq, xk, xv], attrs, back.output[0].clone(), removed))
}

/// Exact GELU as exported, `Mul(Mul(x, Add(Erf(Div(x, sqrt 2)), 1)), 0.5)`, found from its Erf
/// `at`, on the output x of an int8 matrix product that nothing else reads: that product with
/// GELU in its epilogue, and the five nodes it replaces (the product's index first).
fn gelu_after_matmul(g: &GraphProto, ix: &Index, at: usize) -> Option<(NodeProto, Vec<usize>)> {
    let erf = &g.node[at];
    if erf.op_type != "Erf" || !standard(erf) {
        return None;
    }
    let div_i = *ix.producer.get(erf.input[0].as_str())?;
    let div = &g.node[div_i];
    let close = |v: Option<f32>, want: f32| v.is_some_and(|v| (v - want).abs() <= 1e-6 * want);
    if div.op_type != "Div" || !standard(div) || div.input.len() != 2 || !close(ix.scalar(&div.input[1]), std::f32::consts::SQRT_2) || ix.sole_reader(&erf.input[0]) != Some(at) {
        return None;
    }
    let x = div.input[0].as_str();
    let mm_i = *ix.producer.get(x)?;
    let mm = &g.node[mm_i];
    if mm.op_type != crate::quantized::lower::INT8_MATMUL || mm.domain != DOMAIN || attr(mm, "gelu").is_some() || ix.outputs.contains(&x) {
        return None;
    }
    let (add_i, add) = sole_reader_of(g, ix, &erf.output[0], "Add")?;
    let (_, one) = other_constant(ix, add, &erf.output[0])?;
    let (mul_i, mul) = sole_reader_of(g, ix, &add.output[0], "Mul")?;
    let (half_i, half) = sole_reader_of(g, ix, &mul.output[0], "Mul")?;
    let (_, halves) = other_constant(ix, half, &mul.output[0])?;
    let mul_reads_x = mul.input.len() == 2 && mul.input.iter().any(|i| i == x);
    // x feeds exactly the Div and the first Mul.
    let readers = ix.readers.get(x).map(|r| { let mut r = r.clone(); r.sort_unstable(); r }).unwrap_or_default();
    let mut expected = vec![div_i, mul_i];
    expected.sort_unstable();
    if one != [1.0] || halves != [0.5] || !mul_reads_x || readers != expected {
        return None;
    }
    let mut node = mm.clone();
    node.attribute.push(int_attr("gelu", 1));
    node.output = vec![half.output[0].clone()];
    Some((node, vec![mm_i, div_i, at, add_i, mul_i, half_i]))
}

/// `Add(product, r)` (either order) on the output of an int8 matrix product that nothing else
/// reads: that product adding r in its epilogue, and the two nodes it replaces (the product
/// first). The fused node must sit at the Add, after r is computed.
fn residual_after_matmul(g: &GraphProto, ix: &Index, at: usize) -> Option<(NodeProto, Vec<usize>)> {
    let add = &g.node[at];
    if add.op_type != "Add" || !standard(add) || add.input.len() != 2 || add.input[0] == add.input[1] {
        return None;
    }
    let product = |i: usize| {
        let mm_i = *ix.producer.get(add.input[i].as_str())?;
        let mm = &g.node[mm_i];
        let fusable = mm.op_type == crate::quantized::lower::INT8_MATMUL && mm.domain == DOMAIN && attr(mm, "residual").is_none();
        (fusable && ix.sole_reader(&add.input[i]) == Some(at)).then_some(mm_i)
    };
    let (mm_i, other) = match (product(0), product(1)) {
        (Some(mm_i), _) => (mm_i, &add.input[1]),
        (None, Some(mm_i)) => (mm_i, &add.input[0]),
        _ => return None,
    };
    if ix.init.contains_key(other.as_str()) {
        return None; // a constant: a bias, which the int8 lowering folds already
    }
    let mut node = g.node[mm_i].clone();
    node.input = vec![node.input[0].clone(), other.clone()];
    node.output = add.output.clone();
    node.attribute.push(int_attr("residual", 1));
    Some((node, vec![mm_i, at]))
}

/// A float 1x1 convolution (stride 1, no padding, one group) to at most
/// `pointwise::MAX_OUTPUTS` channels with constant weights (and bias), and a Relu that is its
/// only reader: the fused node and the nodes it replaces (the last one first).
fn pointwise_head_at(g: &GraphProto, ix: &Index, at: usize) -> Option<(NodeProto, Vec<usize>)> {
    let n = &g.node[at];
    if n.op_type != "Conv" || !standard(n) || !(2..=3).contains(&n.input.len()) {
        return None;
    }
    let w = ix.init.get(n.input[1].as_str())?;
    let outputs = *w.dims.first()? as usize;
    if w.dims.len() != 4 || w.dims[2] != 1 || w.dims[3] != 1 || outputs == 0 || outputs > edge_depth_kernels::pointwise::MAX_OUTPUTS || floats(w).is_none() {
        return None;
    }
    if let Some(b) = n.input.get(2).filter(|b| !b.is_empty()) {
        if floats(ix.init.get(b.as_str())?)?.len() != outputs {
            return None;
        }
    }
    let ints = |name: &str| attr(n, name).map(|a| a.ints.clone());
    let unit = ints("strides").is_none_or(|s| s.iter().all(|&v| v == 1))
        && ints("pads").is_none_or(|p| p.iter().all(|&v| v == 0))
        && ints("dilations").is_none_or(|d| d.iter().all(|&v| v == 1))
        && attr(n, "group").is_none_or(|a| a.i == 1)
        && attr(n, "auto_pad").is_none_or(|a| a.s.is_empty() || a.s == b"NOTSET");
    if !unit {
        return None;
    }
    let mut replaced = vec![at];
    let mut output = n.output[0].clone();
    let relu = sole_reader_of(g, ix, &n.output[0], "Relu");
    if let Some((relu_i, r)) = relu {
        replaced.insert(0, relu_i);
        output = r.output[0].clone();
    }
    let node = NodeProto {
        name: n.name.clone(),
        op_type: POINTWISE.into(),
        domain: DOMAIN.into(),
        input: n.input.iter().filter(|i| !i.is_empty()).cloned().collect(),
        output: vec![output],
        attribute: vec![int_attr("relu", relu.is_some() as i64)],
        ..Default::default()
    };
    Some((node, replaced))
}

fn resize_node(ix: &Index, n: &NodeProto) -> Option<NodeProto> {
    if n.op_type != "Resize" || !standard(n) {
        return None;
    }
    let s = |name: &str| attr(n, name).map(|a| String::from_utf8_lossy(&a.s).into_owned());
    if s("mode").as_deref() != Some("linear") || attr(n, "antialias").map(|a| a.i).unwrap_or(0) != 0 {
        return None;
    }
    let mode = match s("coordinate_transformation_mode").as_deref().unwrap_or("half_pixel") {
        "half_pixel" | "pytorch_half_pixel" => "half_pixel",
        "align_corners" => "align_corners",
        _ => return None,
    };
    let mut attrs = vec![AttributeProto { name: "mode".into(), r#type: AttributeType::String as i32, s: mode.as_bytes().to_vec(), ..Default::default() }];
    let konst = |i: usize| n.input.get(i).filter(|s| !s.is_empty()).and_then(|s| ix.init.get(s.as_str()));
    if let Some(sizes) = konst(3) {
        let v = int64s(sizes)?;
        if v.len() != 4 || v.iter().any(|&d| d < 1) {
            return None;
        }
        attrs.push(AttributeProto { name: "sizes".into(), r#type: AttributeType::Ints as i32, ints: v, ..Default::default() });
    } else if let Some(scales) = konst(2) {
        let v = floats(scales)?;
        if v.len() != 4 || v[0] != 1.0 || v[1] != 1.0 || v[2] <= 0.0 || v[3] <= 0.0 {
            return None;
        }
        attrs.push(AttributeProto { name: "scales".into(), r#type: AttributeType::Floats as i32, floats: v, ..Default::default() });
    } else {
        return None;
    }
    Some(NodeProto { name: n.name.clone(), op_type: RESIZE.into(), domain: DOMAIN.into(), input: vec![n.input[0].clone()], output: n.output.clone(), attribute: attrs, ..Default::default() })
}

/// A 1x1 convolution (stride 1, no padding, no fused activation) that is the only reader of
/// `value`, float or on the integer kernels: its index.
///
/// Such a convolution commutes with a bilinear resize: both are linear, one mixes channels per
/// pixel, the other pixels per channel, and the interpolation weights sum to 1, which carries the
/// bias through. DPT's fusion blocks up-sample 2x and then apply a 1x1 conv; the other order
/// does the conv on a quarter of the pixels. In int8 the input is then quantized before the
/// interpolation instead of after it (the same scale): at most half a step either way.
fn pointwise_reader(g: &GraphProto, ix: &Index, value: &str) -> Option<usize> {
    let i = ix.sole_reader(value)?;
    let n = &g.node[i];
    if n.input.first().map(String::as_str) != Some(value) {
        return None;
    }
    let ints = |name: &str| attr(n, name).map(|a| a.ints.clone());
    let unit_geometry = ints("strides").is_none_or(|s| s.iter().all(|&v| v == 1))
        && ints("pads").is_none_or(|p| p.iter().all(|&v| v == 0))
        && attr(n, "group").is_none_or(|a| a.i == 1)
        && attr(n, "auto_pad").is_none_or(|a| a.s.is_empty() || a.s == b"NOTSET");
    let one_by_one = |dims: &[i64]| dims.len() == 4 && dims[2] == 1 && dims[3] == 1;
    let pointwise = if n.op_type == crate::quantized::lower::INT8_CONV && n.domain == DOMAIN {
        attr(n, "relu").is_none_or(|a| a.i == 0) && attr(n, "weight").and_then(|a| a.t.as_ref()).is_some_and(|t| one_by_one(&t.dims))
    } else {
        n.op_type == "Conv" && standard(n) && n.input.get(1).and_then(|w| ix.init.get(w.as_str())).is_some_and(|t| one_by_one(&t.dims))
    };
    (pointwise && unit_geometry).then_some(i)
}

/// A Relu whose only reader is an int8 convolution (as its data input): the convolution's
/// index. The conv clamps its input codes at the zero point instead.
fn relu_before_int8_conv(g: &GraphProto, ix: &Index, n: &NodeProto) -> Option<usize> {
    if n.op_type != "Relu" || !standard(n) || n.input.len() != 1 {
        return None;
    }
    int8_conv_reader(g, ix, &n.output[0]).filter(|&j| attr(&g.node[j], "input_relu").is_none())
}

/// An int8 convolution that is the only reader of `value`, as its data input: its index.
fn int8_conv_reader(g: &GraphProto, ix: &Index, value: &str) -> Option<usize> {
    let i = ix.sole_reader(value)?;
    let n = &g.node[i];
    (n.op_type == crate::quantized::lower::INT8_CONV && n.domain == DOMAIN && n.input.first().map(String::as_str) == Some(value)).then_some(i)
}

/// A copy of `model` with the fusable subgraphs replaced; the attentions compute in `attention`.
pub fn lower(model: &ModelProto, attention: AttentionPrecision) -> Result<(ModelProto, FuseReport)> {
    let g = model.graph.as_ref().ok_or_else(|| Error::Prepare("the model has no graph".into()))?;
    let ix = Index::new(g);
    let bf16_attention = attention == AttentionPrecision::Bf16;
    let mut report = FuseReport { bf16_attention, ..Default::default() };
    let mut replacement: HashMap<usize, NodeProto> = HashMap::new();
    let mut removed = std::collections::HashSet::new();
    for (i, n) in g.node.iter().enumerate() {
        if let Some((a, b, v, scale, mut nodes)) = attention_at(g, &ix, i) {
            if nodes.iter().any(|k| removed.contains(k)) {
                continue;
            }
            let mut attribute: Vec<AttributeProto> = [
                Some(AttributeProto { name: "scale".into(), r#type: AttributeType::Float as i32, f: scale, ..Default::default() }),
                bf16_attention.then(|| AttributeProto { name: "precision".into(), r#type: AttributeType::String as i32, s: b"bf16".to_vec(), ..Default::default() }),
            ]
            .into_iter()
            .flatten()
            .collect();
            let name = format!("{}.fused_attention", nodes.last().map(|&k| g.node[k].name.as_str()).unwrap_or("attention"));
            let (input, output, at) = match interleaved_heads(g, &ix, &a, &b, &v, &n.output[0]).filter(|(_, _, _, extra)| !extra.iter().any(|k| removed.contains(k) || replacement.contains_key(k))) {
                Some((inputs, layout, output, extra)) => {
                    attribute.extend(layout);
                    // The fused node sits where the output transpose was: after all its inputs.
                    let at = *extra.last().unwrap_or(&i);
                    nodes.extend(extra);
                    report.interleaved_attentions += 1;
                    (inputs.to_vec(), output, at)
                }
                None => (vec![a, b, v], n.output[0].clone(), i),
            };
            replacement.insert(at, NodeProto { name, op_type: ATTENTION.into(), domain: DOMAIN.into(), input, output: vec![output], attribute, ..Default::default() });
            removed.extend(nodes.into_iter().filter(|&k| k != at));
            report.attentions += 1;
        } else if let Some(mut r) = resize_node(&ix, n) {
            match pointwise_reader(g, &ix, &n.output[0]).filter(|j| !replacement.contains_key(j)) {
                Some(j) => {
                    // conv(resize(x)) -> resize(conv(x)): the conv takes the resize's place,
                    // the resize the conv's, writing the conv's output.
                    let mut conv = g.node[j].clone();
                    let low = format!("{}.before_resize", conv.output[0]);
                    conv.input[0] = n.input[0].clone();
                    r.input[0] = low.clone();
                    r.output[0] = std::mem::replace(&mut conv.output[0], low);
                    replacement.insert(i, conv);
                    replacement.insert(j, r);
                    report.pointwise_before_resize += 1;
                }
                None => match int8_conv_reader(g, &ix, &n.output[0]).filter(|j| !replacement.contains_key(j)) {
                    Some(j) => {
                        // The int8 conv makes its resized input itself, row by row.
                        let mut conv = g.node[j].clone();
                        conv.input[0] = n.input[0].clone();
                        conv.attribute.extend(r.attribute.into_iter().map(|mut a| {
                            a.name = format!("resize_{}", a.name);
                            a
                        }));
                        replacement.insert(j, conv);
                        removed.insert(i);
                        report.resizes_into_conv += 1;
                    }
                    None => {
                        replacement.insert(i, r);
                    }
                },
            }
            report.resizes += 1;
        } else if let Some(p) = max_pool_node(n) {
            replacement.insert(i, p);
            report.max_pools += 1;
        } else if let Some(r) = layer_norm_node(&ix, n) {
            replacement.insert(i, r);
            report.layer_norms += 1;
        } else if let Some((node, nodes)) = pointwise_head_at(g, &ix, i) {
            if claim(&mut replacement, &mut removed, node, nodes[0], &nodes) {
                report.pointwise_heads += 1;
            }
        } else if let Some((node, nodes)) = gelu_after_matmul(g, &ix, i) {
            // The product keeps its place (before its readers); it now writes the GELU's output,
            // which only later nodes read.
            if claim(&mut replacement, &mut removed, node, nodes[0], &nodes) {
                report.gelus_in_matmul += 1;
            }
        } else if let Some(j) = relu_before_int8_conv(g, &ix, n).filter(|j| !replacement.contains_key(j) && !removed.contains(&i) && !replacement.contains_key(&i)) {
            // (A Relu that a fused norm took already stays there.)
            let mut conv = g.node[j].clone();
            conv.input[0] = n.input[0].clone();
            conv.attribute.push(int_attr("input_relu", 1));
            replacement.insert(j, conv);
            removed.insert(i);
            report.relus_into_conv += 1;
        } else if let Some((node, nodes)) = gct_at(g, &ix, i) {
            if claim(&mut replacement, &mut removed, node, nodes[0], &nodes) {
                report.gcts += 1;
            }
        } else if let Some((node, nodes)) = residual_after_matmul(g, &ix, i) {
            if claim(&mut replacement, &mut removed, node, nodes[1], &nodes) {
                report.residuals_in_matmul += 1;
            }
        } else if let Some((node, nodes)) = group_norm_at(g, &ix, i, true) {
            let taken = |nodes: &[usize]| nodes.iter().any(|k| removed.contains(k) || replacement.contains_key(k));
            // Two norms meeting in one residual Add (a ResNet downsample block): the first takes
            // the Add, the second is fused without it.
            let (node, nodes) = match (taken(&nodes), group_norm_at(g, &ix, i, false)) {
                (false, _) => (node, nodes),
                (true, Some((n, ns))) if !taken(&ns) => (n, ns),
                _ => continue,
            };
            // The fused node takes the place of the last one; its input is defined before the first.
            replacement.insert(nodes[0], node);
            removed.extend(nodes[1..].iter().copied());
            report.group_norms += 1;
        }
    }
    let fused = splice(model, replacement, &removed);
    let (fused, folded) = fold_layer_norms(fused);
    report.layer_norms_into_matmul = folded;
    Ok((fused, report))
}

/// Puts `node` at index `at` and drops the other `nodes`, unless another fusion took one of
/// them first: whether it did so.
fn claim(replacement: &mut HashMap<usize, NodeProto>, removed: &mut std::collections::HashSet<usize>, node: NodeProto, at: usize, nodes: &[usize]) -> bool {
    if nodes.iter().any(|k| removed.contains(k) || replacement.contains_key(k)) {
        return false;
    }
    replacement.insert(at, node);
    removed.extend(nodes.iter().copied().filter(|&k| k != at));
    true
}

/// A second pass over the fused graph: a layer norm whose only reader is an int8 matrix
/// product (as its data input) is done by that product while it quantizes each row, so the
/// normalised tensor is never written. A pass of its own, so that the product's other fusions
/// (GELU, residual) are in place already.
fn fold_layer_norms(mut model: ModelProto) -> (ModelProto, usize) {
    let Some(g) = model.graph.as_ref() else { return (model, 0) };
    let ix = Index::new(g);
    let mut replacement: HashMap<usize, NodeProto> = HashMap::new();
    let mut removed = std::collections::HashSet::new();
    for (i, n) in g.node.iter().enumerate() {
        if n.op_type != LAYER_NORM || n.domain != DOMAIN {
            continue;
        }
        let Some(j) = ix.sole_reader(&n.output[0]) else { continue };
        let mm = &g.node[j];
        if mm.op_type != crate::quantized::lower::INT8_MATMUL || mm.domain != DOMAIN || mm.input.first() != Some(&n.output[0]) || attr(mm, "ln_epsilon").is_some() {
            continue;
        }
        let constant = |k: usize| n.input.get(k).and_then(|v| ix.init.get(v.as_str())).and_then(|t| floats(t));
        let Some(gamma) = constant(1) else { continue };
        let beta = match n.input.get(2) {
            Some(b) if !b.is_empty() => match constant(2) {
                Some(b) => b,
                None => continue,
            },
            _ => vec![0.0; gamma.len()],
        };
        let tensor = |name: &str, v: &[f32]| AttributeProto {
            name: name.into(),
            r#type: AttributeType::Tensor as i32,
            t: Some(TensorProto { dims: vec![v.len() as i64], data_type: DataType::Float as i32, raw_data: v.iter().flat_map(|x| x.to_le_bytes()).collect(), ..Default::default() }),
            ..Default::default()
        };
        let mut folded = mm.clone();
        folded.input[0] = n.input[0].clone();
        folded.attribute.push(float_attr("ln_epsilon", attr(n, "epsilon").map(|a| a.f).unwrap_or(1e-5)));
        folded.attribute.push(tensor("ln_gamma", &gamma));
        folded.attribute.push(tensor("ln_beta", &beta));
        replacement.insert(j, folded);
        removed.insert(i);
    }
    let count = removed.len();
    if count > 0 {
        model = splice(&model, replacement, &removed);
    }
    (model, count)
}
