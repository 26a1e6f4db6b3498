//! Which nodes get int8: every Conv and every MatMul with a constant weight, except those kept
//! in float by default because they quantize badly (activation x activation products such as the
//! attention energies, and the final head convolution) or by the user's `--exclude` patterns.
//! Softmax, LayerNorm and GCT are never Conv/MatMul, so they stay float by construction.

use std::collections::{BTreeMap, HashMap, HashSet};

use tract_onnx::pb::ModelProto;

use crate::{Error, Result};

const QUANTIZED_OPS: [&str; 6] = [
    "QuantizeLinear",
    "DequantizeLinear",
    "QLinearConv",
    "QLinearMatMul",
    "ConvInteger",
    "MatMulInteger",
];

/// One node to quantize: its activation input and its constant weight.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Target {
    pub node: String,
    pub op: String,
    pub activation: String,
    pub weight: String,
    /// Axis of the weight's output channels (0 for Conv [O, I, kh, kw], 1 for MatMul [in, out]).
    pub weight_axis: usize,
    /// 8; 6 with `--weight-bits 6` (int8 codes within +-32: AVX2's faster exact step); or 16
    /// for a Conv that `--wide-weights` or `--max-drift` lifted (int16 codes, two int8 planes).
    #[serde(default = "eight_bits")]
    pub weight_bits: u8,
}

fn eight_bits() -> u8 {
    8
}

impl Target {
    /// True for a Conv with 8- or 6-bit weights, which can take 16-bit weights.
    pub fn can_widen(&self) -> bool {
        self.op == "Conv" && self.weight_bits <= 8
    }
}

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Exclusion {
    pub node: String,
    pub op: String,
    pub reason: String,
}

#[derive(Debug, Clone, Default)]
pub struct PlanOptions {
    /// Node-name substrings to keep in float.
    pub exclude: Vec<String>,
    /// Quantize the head's last convolution too (off by default).
    pub quantize_head: bool,
    /// Node-name substrings of convolutions to give 16-bit weights.
    pub wide_weights: Vec<String>,
    /// Every other quantized weight within +-32 (6 bits) instead of +-127: the weights that
    /// AVX2 CPUs without VNNI multiply with `vpmaddubsw` exactly, 1.3-1.6x faster (BENCHMARKS.md),
    /// at a quarter of the weight resolution.
    pub six_bit_weights: bool,
}

#[derive(Debug, Clone)]
pub struct Plan {
    pub targets: Vec<Target>,
    pub excluded: Vec<Exclusion>,
    /// Ops that stay float because they are not Conv/MatMul, with their counts.
    pub float_ops: BTreeMap<String, usize>,
}

pub fn ensure_float_model(model: &ModelProto, path: &std::path::Path) -> Result<()> {
    let g = model
        .graph
        .as_ref()
        .ok_or_else(|| Error::Invalid(format!("{}: no graph", path.display())))?;
    if let Some(n) = g.node.iter().find(|n| QUANTIZED_OPS.contains(&n.op_type.as_str())) {
        return Err(Error::AlreadyQuantized {
            path: path.into(),
            op: n.op_type.clone(),
            node: n.name.clone(),
        });
    }
    Ok(())
}

/// Names of nodes whose output reaches a graph output through element-wise tail ops only.
fn head_convs(model: &ModelProto) -> HashSet<String> {
    let Some(g) = &model.graph else { return HashSet::new() };
    let producer: HashMap<&str, &tract_onnx::pb::NodeProto> =
        g.node.iter().flat_map(|n| n.output.iter().map(move |o| (o.as_str(), n))).collect();
    let mut heads = HashSet::new();
    for out in &g.output {
        let mut name = out.name.as_str();
        while let Some(n) = producer.get(name) {
            if n.op_type == "Conv" {
                heads.insert(n.name.clone());
                break;
            }
            if !["Relu", "Identity", "Sigmoid", "Squeeze", "Reshape"].contains(&n.op_type.as_str())
            {
                break;
            }
            match n.input.first() {
                Some(i) => name = i.as_str(),
                None => break,
            }
        }
    }
    heads
}

pub fn plan(model: &ModelProto, opts: &PlanOptions) -> Result<Plan> {
    let g = model.graph.as_ref().ok_or_else(|| Error::Invalid("model has no graph".into()))?;
    let init: HashMap<&str, &tract_onnx::pb::TensorProto> =
        g.initializer.iter().map(|t| (t.name.as_str(), t)).collect();
    let heads = if opts.quantize_head { HashSet::new() } else { head_convs(model) };
    let mut targets = vec![];
    let mut excluded = vec![];
    let mut float_ops = BTreeMap::new();
    for n in &g.node {
        let op = n.op_type.as_str();
        if op != "Conv" && op != "MatMul" {
            *float_ops.entry(op.to_string()).or_insert(0) += 1;
            continue;
        }
        let exclude =
            |reason: &str| Exclusion { node: n.name.clone(), op: op.into(), reason: reason.into() };
        let (Some(a), Some(w)) = (n.input.first(), n.input.get(1)) else { continue };
        let Some(wt) = init.get(w.as_str()) else {
            excluded.push(exclude("activation x activation product (attention energy or context)"));
            continue;
        };
        if init.contains_key(a.as_str()) {
            excluded.push(exclude("constant input"));
            continue;
        }
        if let Some(p) = opts.exclude.iter().find(|p| n.name.contains(p.as_str())) {
            excluded.push(exclude(&format!("excluded by pattern {p:?}")));
            continue;
        }
        if heads.contains(&n.name) {
            excluded.push(exclude("final head convolution"));
            continue;
        }
        let weight_axis = match (op, wt.dims.len()) {
            ("Conv", 4) => 0,
            ("MatMul", 2) => 1,
            _ => {
                excluded.push(exclude(&format!("weight of rank {}", wt.dims.len())));
                continue;
            }
        };
        targets.push(Target {
            node: n.name.clone(),
            op: op.into(),
            activation: a.clone(),
            weight: w.clone(),
            weight_axis,
            weight_bits: if op == "Conv"
                && opts.wide_weights.iter().any(|w| n.name.contains(w.as_str()))
            {
                16
            } else if opts.six_bit_weights {
                6
            } else {
                8
            },
        });
    }
    if let Some(w) = opts
        .wide_weights
        .iter()
        .find(|w| !targets.iter().any(|t| t.weight_bits == 16 && t.node.contains(w.as_str())))
    {
        return Err(Error::Invalid(format!(
            "--wide-weights {w}: no quantized convolution's name contains it (16-bit weights are for Conv nodes)"
        )));
    }
    Ok(Plan { targets, excluded, float_ops })
}
