//! Finds the QDQ pattern around Conv and MatMul and replaces each occurrence by one integer
//! node of this project's domain, before tract sees the graph:
//!
//! ```text
//! x -> QuantizeLinear -> DequantizeLinear --\
//! W_int8 -> DequantizeLinear ---------------+-> Conv / MatMul (-> Add bias) -> y
//! ```
//! becomes `x -> EdgeDepthInt8Conv / EdgeDepthInt8MatMul -> y`, the int8 weight, its scales,
//! the bias and the activation's quantization carried as attributes. Q/DQ nodes left without a
//! reader disappear; any other QDQ use (e.g. a quantized residual add) stays for tract, which
//! runs it in float.

use std::collections::HashMap;

use tract_onnx::pb::{attribute_proto::AttributeType, tensor_proto::DataType, AttributeProto, GraphProto, ModelProto, NodeProto, TensorProto};

use crate::lowering::{float_values, splice, GraphIndex};
use crate::{Error, Result};

pub const DOMAIN: &str = "edge_depth";
pub const INT8_CONV: &str = "EdgeDepthInt8Conv";
pub const INT8_MATMUL: &str = "EdgeDepthInt8MatMul";
/// A `DequantizeLinear(QuantizeLinear(x))` pair left after the products were lowered.
pub const QUANT_DEQUANT: &str = "EdgeDepthQuantDequant";

/// What [`lower`] did.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct LowerReport {
    pub convs: usize,
    pub matmuls: usize,
    /// Bias `Add`s folded into a MatMul's epilogue.
    pub fused_bias_adds: usize,
    /// `Relu`s folded into a convolution's epilogue.
    #[serde(default)]
    pub fused_relus: usize,
    /// Q -> DQ pairs left around float ops (the quantized input of a layer that stays float, a
    /// quantized output), computed exactly by one op instead of tract's reciprocal product.
    #[serde(default)]
    pub quant_dequants: usize,
    /// Quantized-looking nodes left to tract, with the reason.
    pub left_to_tract: Vec<(String, String)>,
}

impl LowerReport {
    pub fn lowered(&self) -> usize {
        self.convs + self.matmuls
    }
}

type Index<'a> = GraphIndex<'a>;

fn floats(t: &TensorProto) -> Option<Vec<f32>> {
    float_values(t)
}

/// Integer values of an int8/uint8 tensor, with whether it is unsigned.
fn bytes(t: &TensorProto) -> Option<(Vec<i32>, bool)> {
    let unsigned = match t.data_type {
        x if x == DataType::Int8 as i32 => false,
        x if x == DataType::Uint8 as i32 => true,
        _ => return None,
    };
    let v = if !t.raw_data.is_empty() {
        t.raw_data.iter().map(|&b| if unsigned { b as i32 } else { b as i8 as i32 }).collect()
    } else {
        t.int32_data.clone()
    };
    Some((v, unsigned))
}

fn attr<'n>(n: &'n NodeProto, name: &str) -> Option<&'n AttributeProto> {
    n.attribute.iter().find(|a| a.name == name)
}

/// The activation side: `DQ(Q(x))` with one scalar scale and zero point shared by both.
struct Activation {
    x: String,
    scale: f32,
    zero_point: i32,
    unsigned: bool,
}

fn activation(ix: &Index, value: &str) -> std::result::Result<Activation, String> {
    let dq = ix.produced_by(value, "DequantizeLinear").ok_or("input is not dequantized")?;
    let q = ix.produced_by(&dq.input[0], "QuantizeLinear").ok_or("input is dequantized from a non-QuantizeLinear")?;
    let scalar = |n: &NodeProto, i: usize| -> std::result::Result<(f32, i32, bool), String> {
        let s = n.input.get(1).and_then(|s| ix.init.get(s.as_str())).and_then(|t| floats(t)).ok_or("activation scale is not a constant")?;
        if s.len() != 1 {
            return Err("activation scale is not per tensor".into());
        }
        let (z, unsigned) = match n.input.get(2).filter(|s| !s.is_empty()) {
            Some(name) => bytes(ix.init.get(name.as_str()).ok_or("activation zero point is not a constant")?)
                .ok_or("activation zero point is not int8/uint8")?,
            None => (vec![0], true),
        };
        if z.len() != 1 {
            return Err("activation zero point is not per tensor".into());
        }
        let _ = i;
        Ok((s[0], z[0], unsigned))
    };
    let (s, z, u) = scalar(q, 0)?;
    let (s2, z2, u2) = scalar(dq, 0)?;
    if (s, z, u) != (s2, z2, u2) {
        return Err("QuantizeLinear and DequantizeLinear disagree on scale or zero point".into());
    }
    if !(s.is_finite() && s > 0.0) {
        return Err(format!("activation scale {s} is not positive"));
    }
    Ok(Activation { x: q.input[0].clone(), scale: s, zero_point: z, unsigned: u })
}

/// The weight side: `DQ(W_int8)` with symmetric scales per tensor or along `channel_axis`.
struct Weight {
    dims: Vec<i64>,
    values: Vec<i8>,
    scales: Vec<f32>,
}

fn weight(ix: &Index, value: &str, channel_axis: usize) -> std::result::Result<Weight, String> {
    let dq = ix.produced_by(value, "DequantizeLinear").ok_or("weight is not dequantized")?;
    let w = ix.init.get(dq.input[0].as_str()).ok_or("weight is not a constant")?;
    let (values, unsigned) = bytes(w).ok_or("weight is not int8")?;
    if unsigned {
        return Err("weight is uint8 (only symmetric int8 weights run on the integer kernels)".into());
    }
    let scales = dq.input.get(1).and_then(|s| ix.init.get(s.as_str())).and_then(|t| floats(t)).ok_or("weight scale is not a float constant")?;
    if let Some(zn) = dq.input.get(2).filter(|s| !s.is_empty()) {
        let (z, _) = ix.init.get(zn.as_str()).and_then(|t| bytes(t)).ok_or("weight zero point is not a constant")?;
        if z.iter().any(|&v| v != 0) {
            return Err("weight zero point is not 0".into());
        }
    }
    let rank = w.dims.len() as i64;
    if scales.len() > 1 {
        let axis = attr(dq, "axis").map(|a| a.i).unwrap_or(1);
        let axis = if axis < 0 { axis + rank } else { axis };
        if axis != channel_axis as i64 {
            return Err(format!("weight is quantized along axis {axis}, not the output channels"));
        }
        if w.dims.get(channel_axis).copied() != Some(scales.len() as i64) {
            return Err("weight scale count does not match the output channels".into());
        }
    }
    Ok(Weight { dims: w.dims.clone(), values: values.into_iter().map(|v| v as i8).collect(), scales })
}

fn tensor_attr(name: &str, t: TensorProto) -> AttributeProto {
    AttributeProto { name: name.into(), r#type: AttributeType::Tensor as i32, t: Some(t), ..Default::default() }
}

fn ints_attr(name: &str, v: Vec<i64>) -> AttributeProto {
    AttributeProto { name: name.into(), r#type: AttributeType::Ints as i32, ints: v, ..Default::default() }
}

fn int_attr(name: &str, v: i64) -> AttributeProto {
    AttributeProto { name: name.into(), r#type: AttributeType::Int as i32, i: v, ..Default::default() }
}

fn float_tensor(v: &[f32], dims: Vec<i64>) -> TensorProto {
    TensorProto { dims, data_type: DataType::Float as i32, raw_data: v.iter().flat_map(|x| x.to_le_bytes()).collect(), ..Default::default() }
}

fn common_attrs(a: &Activation, w: &Weight, bias: Option<Vec<f32>>) -> Vec<AttributeProto> {
    let mut attrs = vec![
        tensor_attr(
            "weight",
            TensorProto { dims: w.dims.clone(), data_type: DataType::Int8 as i32, raw_data: w.values.iter().map(|&v| v as u8).collect(), ..Default::default() },
        ),
        tensor_attr("weight_scale", float_tensor(&w.scales, vec![w.scales.len() as i64])),
        AttributeProto { name: "x_scale".into(), r#type: AttributeType::Float as i32, f: a.scale, ..Default::default() },
        int_attr("x_zero_point", a.zero_point as i64),
        int_attr("x_unsigned", a.unsigned as i64),
    ];
    if let Some(b) = bias {
        let n = b.len() as i64;
        attrs.push(tensor_attr("bias", float_tensor(&b, vec![n])));
    }
    attrs
}

fn lower_conv(ix: &Index, g: &GraphProto, n: &NodeProto) -> std::result::Result<(NodeProto, Option<usize>), String> {
    let a = activation(ix, &n.input[0])?;
    let w = weight(ix, n.input.get(1).ok_or("no weight")?, 0)?;
    if w.dims.len() != 4 {
        return Err("not a 2-D convolution".into());
    }
    if attr(n, "group").map(|g| g.i).unwrap_or(1) != 1 {
        return Err("grouped convolution".into());
    }
    if let Some(p) = attr(n, "auto_pad") {
        let s = String::from_utf8_lossy(&p.s);
        if !(s.is_empty() || s == "NOTSET") {
            return Err(format!("auto_pad {s}"));
        }
    }
    let bias = match n.input.get(2).filter(|s| !s.is_empty()) {
        Some(b) => {
            let v = ix.init.get(b.as_str()).and_then(|t| floats(t)).ok_or("bias is not a float constant")?;
            if v.len() as i64 != w.dims[0] {
                return Err("bias length does not match the output channels".into());
            }
            Some(v)
        }
        None => None,
    };
    let get = |name: &str, default: Vec<i64>| attr(n, name).map(|a| a.ints.clone()).unwrap_or(default);
    let kernel = get("kernel_shape", vec![w.dims[2], w.dims[3]]);
    let strides = get("strides", vec![1, 1]);
    let dilations = get("dilations", vec![1, 1]);
    let pads = get("pads", vec![0; 4]);
    if kernel != [w.dims[2], w.dims[3]] || strides.len() != 2 || dilations.len() != 2 || pads.len() != 4 {
        return Err("unsupported kernel_shape / strides / dilations / pads".into());
    }
    if strides.iter().chain(&dilations).any(|&v| v < 1) || pads.iter().any(|&p| p < 0) {
        return Err("negative or zero stride, dilation or pad".into());
    }
    let mut attrs = common_attrs(&a, &w, bias);
    let a_x = a.x;
    attrs.push(ints_attr("strides", strides));
    attrs.push(ints_attr("dilations", dilations));
    attrs.push(ints_attr("pads", pads));
    // A Relu that is the convolution's only reader becomes a max(0) in the epilogue.
    let mut output = n.output[0].clone();
    let mut fused = None;
    let readers = ix.readers.get(n.output[0].as_str()).cloned().unwrap_or_default();
    if readers.len() == 1 && !ix.outputs.contains(&n.output[0].as_str()) {
        let r = &g.node[readers[0]];
        if r.op_type == "Relu" && (r.domain.is_empty() || r.domain == "ai.onnx") {
            attrs.push(int_attr("relu", 1));
            output = r.output[0].clone();
            fused = Some(readers[0]);
        }
    }
    Ok((
        NodeProto {
            name: n.name.clone(),
            op_type: INT8_CONV.into(),
            domain: DOMAIN.into(),
            input: vec![a_x],
            output: vec![output],
            attribute: attrs,
            ..Default::default()
        },
        fused,
    ))
}

/// Lowers a MatMul; returns the new node and, when a bias Add was fused, that Add's index.
fn lower_matmul(ix: &Index, g: &GraphProto, n: &NodeProto) -> std::result::Result<(NodeProto, Option<usize>), String> {
    let a = activation(ix, &n.input[0])?;
    let w = weight(ix, n.input.get(1).ok_or("no weight")?, 1)?;
    if w.dims.len() != 2 {
        return Err("weight is not a matrix".into());
    }
    let cols = w.dims[1] as usize;
    // Fuse `+ bias` when this MatMul's only reader is an Add of a constant vector.
    let mut bias = None;
    let mut fused = None;
    let mut output = n.output[0].clone();
    let readers = ix.readers.get(n.output[0].as_str()).cloned().unwrap_or_default();
    if readers.len() == 1 && !ix.outputs.contains(&n.output[0].as_str()) {
        let add = &g.node[readers[0]];
        if add.op_type == "Add" && add.input.len() == 2 {
            let other = if add.input[0] == n.output[0] { &add.input[1] } else { &add.input[0] };
            if let Some(t) = ix.init.get(other.as_str()) {
                let b = floats(t).filter(|b| b.len() == cols && t.dims.iter().rev().skip(1).all(|&d| d == 1));
                if let Some(b) = b {
                    bias = Some(b);
                    fused = Some(readers[0]);
                    output = add.output[0].clone();
                }
            }
        }
    }
    Ok((
        NodeProto {
            name: n.name.clone(),
            op_type: INT8_MATMUL.into(),
            domain: DOMAIN.into(),
            attribute: common_attrs(&a, &w, bias),
            input: vec![a.x],
            output: vec![output],
            ..Default::default()
        },
        fused,
    ))
}

/// Returns a copy of `model` with every lowerable QDQ Conv/MatMul replaced (see module docs).
pub fn lower(model: &ModelProto) -> Result<(ModelProto, LowerReport)> {
    let g = model.graph.as_ref().ok_or_else(|| Error::Prepare("the model has no graph".into()))?;
    let ix = Index::new(g);
    let mut report = LowerReport::default();
    let mut replacement: HashMap<usize, NodeProto> = HashMap::new();
    let mut removed: Vec<usize> = Vec::new();
    for (i, n) in g.node.iter().enumerate() {
        let quantized_input = n.input.first().map(|x| ix.produced_by(x, "DequantizeLinear").is_some()).unwrap_or(false);
        if !quantized_input || !(n.domain.is_empty() || n.domain == "ai.onnx") {
            continue;
        }
        let lowered = match n.op_type.as_str() {
            "Conv" => lower_conv(&ix, g, n),
            "MatMul" => lower_matmul(&ix, g, n),
            _ => continue,
        };
        match lowered {
            Ok((node, fused)) => {
                if node.op_type == INT8_CONV {
                    report.convs += 1;
                } else {
                    report.matmuls += 1;
                }
                if let Some(f) = fused {
                    if g.node[f].op_type == "Relu" {
                        report.fused_relus += 1;
                    } else {
                        report.fused_bias_adds += 1;
                    }
                    removed.push(f);
                }
                replacement.insert(i, node);
            }
            Err(why) => report.left_to_tract.push((n.name.clone(), why)),
        }
    }
    let removed: std::collections::HashSet<usize> = removed.into_iter().collect();
    let lowered = splice(model, replacement, &removed);
    let (lowered, pairs) = lower_quant_dequants(lowered);
    report.quant_dequants = pairs;
    Ok((lowered, report))
}

/// Every `DequantizeLinear(QuantizeLinear(x))` with one shared scale and zero point that the
/// product lowering did not take becomes one [`QUANT_DEQUANT`] node reading x (the
/// QuantizeLinear goes once no other node reads it). tract rounds `x * (1 / scale)`, which puts
/// values next to a rounding boundary on the other code; ONNX divides.
fn lower_quant_dequants(model: ModelProto) -> (ModelProto, usize) {
    let Some(g) = model.graph.as_ref() else { return (model, 0) };
    let ix = Index::new(g);
    let mut replacement: HashMap<usize, NodeProto> = HashMap::new();
    for (i, n) in g.node.iter().enumerate() {
        if n.op_type != "DequantizeLinear" || !(n.domain.is_empty() || n.domain == "ai.onnx") {
            continue;
        }
        let Ok(a) = activation(&ix, &n.output[0]) else { continue };
        let attribute = vec![
            AttributeProto { name: "x_scale".into(), r#type: AttributeType::Float as i32, f: a.scale, ..Default::default() },
            int_attr("x_zero_point", a.zero_point as i64),
            int_attr("x_unsigned", a.unsigned as i64),
        ];
        let node = NodeProto { name: n.name.clone(), op_type: QUANT_DEQUANT.into(), domain: DOMAIN.into(), input: vec![a.x], output: vec![n.output[0].clone()], attribute, ..Default::default() };
        replacement.insert(i, node);
    }
    let count = replacement.len();
    if count == 0 {
        return (model, 0);
    }
    (splice(&model, replacement, &Default::default()), count)
}
