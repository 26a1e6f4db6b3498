//! Finds `MatMul -> [Mul/Div by a constant scalar] -> Softmax(last axis) -> MatMul` chains
//! whose intermediates have no other reader, and `Resize` in linear mode with constant sizes or
//! scales, and replaces them by `EdgeDepthAttention` / `EdgeDepthResizeBilinear` nodes.

use std::collections::HashMap;

use tract_onnx::pb::{attribute_proto::AttributeType, tensor_proto::DataType, AttributeProto, GraphProto, ModelProto, NodeProto, TensorProto};

use crate::prepare::PrepareReport;
use crate::quantized::lower::DOMAIN;
use crate::{Error, Result};

pub const ATTENTION: &str = "EdgeDepthAttention";
pub const RESIZE: &str = "EdgeDepthResizeBilinear";

#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct FuseReport {
    pub attentions: usize,
    pub resizes: usize,
    /// Set when the fused graph did not load and the session fell back to the original.
    pub fallback: Option<String>,
}

impl FuseReport {
    pub fn fused(&self) -> usize {
        self.attentions + self.resizes
    }
}

fn attr<'n>(n: &'n NodeProto, name: &str) -> Option<&'n AttributeProto> {
    n.attribute.iter().find(|a| a.name == name)
}

fn floats(t: &TensorProto) -> Option<Vec<f32>> {
    (t.data_type == DataType::Float as i32).then(|| {
        if t.raw_data.is_empty() {
            t.float_data.clone()
        } else {
            t.raw_data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
        }
    })
}

fn int64s(t: &TensorProto) -> Option<Vec<i64>> {
    (t.data_type == DataType::Int64 as i32).then(|| {
        if t.raw_data.is_empty() {
            t.int64_data.clone()
        } else {
            t.raw_data.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap())).collect()
        }
    })
}

fn standard(n: &NodeProto) -> bool {
    n.domain.is_empty() || n.domain == "ai.onnx"
}

struct Index<'a> {
    producer: HashMap<&'a str, usize>,
    readers: HashMap<&'a str, Vec<usize>>,
    init: HashMap<&'a str, &'a TensorProto>,
    outputs: Vec<&'a str>,
}

impl<'a> Index<'a> {
    fn new(g: &'a GraphProto) -> Self {
        let mut producer = HashMap::new();
        let mut readers: HashMap<&str, Vec<usize>> = HashMap::new();
        for (i, n) in g.node.iter().enumerate() {
            for o in &n.output {
                producer.insert(o.as_str(), i);
            }
            for x in &n.input {
                readers.entry(x.as_str()).or_default().push(i);
            }
        }
        Index { producer, readers, init: g.initializer.iter().map(|t| (t.name.as_str(), t)).collect(), outputs: g.output.iter().map(|o| o.name.as_str()).collect() }
    }

    /// The only node reading `value` (and it is not a graph output).
    fn sole_reader(&self, value: &str) -> Option<usize> {
        if self.outputs.contains(&value) {
            return None;
        }
        match self.readers.get(value).map(|r| r.as_slice()) {
            Some([one]) => Some(*one),
            _ => None,
        }
    }

    fn scalar(&self, value: &str) -> Option<f32> {
        self.init.get(value).and_then(|t| floats(t)).filter(|v| v.len() == 1).map(|v| v[0])
    }
}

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

/// A copy of `model` with the fusable subgraphs replaced.
pub fn lower(model: &ModelProto) -> Result<(ModelProto, FuseReport)> {
    let g = model.graph.as_ref().ok_or_else(|| Error::Prepare("the model has no graph".into()))?;
    let ix = Index::new(g);
    let mut report = FuseReport::default();
    let mut replacement: HashMap<usize, NodeProto> = HashMap::new();
    let mut removed = std::collections::HashSet::new();
    for (i, n) in g.node.iter().enumerate() {
        if let Some((a, b, v, scale, nodes)) = attention_at(g, &ix, i) {
            if nodes.iter().any(|k| removed.contains(k)) {
                continue;
            }
            replacement.insert(
                i,
                NodeProto {
                    name: format!("{}.fused_attention", g.node[*nodes.last().unwrap()].name),
                    op_type: ATTENTION.into(),
                    domain: DOMAIN.into(),
                    input: vec![a, b, v],
                    output: vec![n.output[0].clone()],
                    attribute: vec![AttributeProto { name: "scale".into(), r#type: AttributeType::Float as i32, f: scale, ..Default::default() }],
                    ..Default::default()
                },
            );
            removed.extend(nodes.into_iter().filter(|&k| k != i));
            report.attentions += 1;
        } else if let Some(r) = resize_node(&ix, n) {
            replacement.insert(i, r);
            report.resizes += 1;
        }
    }
    let mut out = model.clone();
    if replacement.is_empty() {
        return Ok((out, report));
    }
    let graph = out.graph.as_mut().expect("checked above");
    let nodes = std::mem::take(&mut graph.node);
    for (i, n) in nodes.into_iter().enumerate() {
        if !removed.contains(&i) {
            graph.node.push(replacement.remove(&i).unwrap_or(n));
        }
    }
    if !out.opset_import.iter().any(|o| o.domain == DOMAIN) {
        out.opset_import.push(tract_onnx::pb::OperatorSetIdProto { domain: DOMAIN.into(), version: 1 });
    }
    crate::prepare::remove_dead(out.graph.as_mut().expect("checked above"), &mut PrepareReport::default());
    Ok((out, report))
}
