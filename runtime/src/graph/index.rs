//! Who writes and who reads each value of a graph, and the splice that puts a pass's
//! replacements into a copy of the model.

use std::collections::{HashMap, HashSet};

use tract_onnx::pb::{GraphProto, ModelProto, NodeProto, TensorProto};

use super::proto::{float_values, is_op};
use crate::ops::DOMAIN;
use crate::prepare::PrepareReport;

pub(crate) struct GraphIndex<'a> {
    pub graph: &'a GraphProto,
    /// Value name -> index of the node writing it.
    pub producer: HashMap<&'a str, usize>,
    /// Value name -> indices of the nodes reading it (a node reading a value twice is listed
    /// twice).
    pub readers: HashMap<&'a str, Vec<usize>>,
    pub init: HashMap<&'a str, &'a TensorProto>,
    pub outputs: Vec<&'a str>,
}

impl<'a> GraphIndex<'a> {
    pub fn new(graph: &'a GraphProto) -> Self {
        let mut producer = HashMap::new();
        let mut readers: HashMap<&str, Vec<usize>> = HashMap::new();
        for (i, n) in graph.node.iter().enumerate() {
            for o in &n.output {
                producer.insert(o.as_str(), i);
            }
            for x in &n.input {
                readers.entry(x.as_str()).or_default().push(i);
            }
        }
        GraphIndex {
            graph,
            producer,
            readers,
            init: graph.initializer.iter().map(|t| (t.name.as_str(), t)).collect(),
            outputs: graph.output.iter().map(|o| o.name.as_str()).collect(),
        }
    }

    pub fn node(&self, i: usize) -> &'a NodeProto {
        let g: &'a GraphProto = self.graph;
        &g.node[i]
    }

    /// The index of the node writing `value`.
    pub fn producer_of(&self, value: &str) -> Option<usize> {
        self.producer.get(value).copied()
    }

    /// The standard-domain node of type `op` that writes `value`.
    pub fn produced_by(&self, value: &str, op: &str) -> Option<&'a NodeProto> {
        self.producer_of(value).map(|i| self.node(i)).filter(|n| is_op(n, op))
    }

    /// The only node reading `value` (and it is not a graph output).
    pub fn sole_reader(&self, value: &str) -> Option<usize> {
        if self.outputs.contains(&value) {
            return None;
        }
        match self.readers.get(value).map(|r| r.as_slice()) {
            Some([one]) => Some(*one),
            _ => None,
        }
    }

    /// The only reader of `value` when it is a standard node of type `op`.
    pub fn sole_reader_of(&self, value: &str, op: &str) -> Option<(usize, &'a NodeProto)> {
        let i = self.sole_reader(value)?;
        let n = self.node(i);
        is_op(n, op).then_some((i, n))
    }

    /// The only reader of `value` when it is our op `op`, reading `value` as its data input:
    /// its index.
    pub fn sole_reader_ours(&self, value: &str, op: &str) -> Option<usize> {
        let i = self.sole_reader(value)?;
        let n = self.node(i);
        (n.op_type == op
            && n.domain == DOMAIN
            && n.input.first().map(String::as_str) == Some(value))
        .then_some(i)
    }

    /// From `value` forward through exact quantize-dequantize nodes, each the only reader of
    /// the value before: the value reached and the nodes passed. A fused float op that takes
    /// them computes without their rounding (a peer tool's pairs inside a norm).
    pub fn past_quant_dequants(&self, value: &str) -> (String, Vec<usize>) {
        let (mut v, mut passed) = (value.to_string(), vec![]);
        while let Some(i) = self.sole_reader_ours(&v, crate::ops::QUANT_DEQUANT) {
            passed.push(i);
            v = self.node(i).output[0].clone();
        }
        (v, passed)
    }

    /// From `value` back through exact quantize-dequantize nodes whose output only the next
    /// node reads: the value reached and the nodes passed.
    pub fn before_quant_dequants(&self, value: &str) -> (String, Vec<usize>) {
        let (mut v, mut passed) = (value.to_string(), vec![]);
        while let Some(i) = self.producer_of(&v) {
            let n = self.node(i);
            let ours = n.op_type == crate::ops::QUANT_DEQUANT && n.domain == DOMAIN;
            if !ours || self.readers.get(v.as_str()).map_or(0, |r| r.len()) != 1 {
                break;
            }
            passed.push(i);
            v = n.input[0].clone();
        }
        (v, passed)
    }

    /// A constant f32 tensor's values.
    pub fn floats(&self, value: &str) -> Option<Vec<f32>> {
        self.init.get(value).and_then(|t| float_values(t))
    }

    /// A constant scalar f32 initializer.
    pub fn scalar(&self, value: &str) -> Option<f32> {
        self.floats(value).filter(|v| v.len() == 1).map(|v| v[0])
    }

    /// For a binary node reading `value`: its other operand when it is a constant f32 tensor
    /// (name and values).
    pub fn other_constant(&self, n: &NodeProto, value: &str) -> Option<(String, Vec<f32>)> {
        if n.input.len() != 2 {
            return None;
        }
        let other = if n.input[0] == value {
            &n.input[1]
        } else if n.input[1] == value {
            &n.input[0]
        } else {
            return None;
        };
        Some((other.clone(), self.floats(other)?))
    }
}

/// `model` with node i replaced by the nodes `replacement[i]`, the `removed` nodes dropped,
/// `initializers` added, this project's domain imported and whatever no longer has a reader
/// removed. Takes the model by value: a hybrid's graph is 160-640 MB, and a copy per stage was
/// where loading peaked.
/// Replacements sit at the place of the node they replace, which keeps the order topological
/// as long as their inputs were defined before that node.
pub(crate) fn splice(
    mut out: ModelProto,
    mut replacement: HashMap<usize, Vec<NodeProto>>,
    removed: &HashSet<usize>,
    initializers: Vec<TensorProto>,
) -> ModelProto {
    if replacement.is_empty() && removed.is_empty() {
        return out;
    }
    if let Some(graph) = out.graph.as_mut() {
        graph.initializer.extend(initializers);
        let nodes = std::mem::take(&mut graph.node);
        for (i, n) in nodes.into_iter().enumerate() {
            if !removed.contains(&i) {
                match replacement.remove(&i) {
                    Some(placed) => graph.node.extend(placed),
                    None => graph.node.push(n),
                }
            }
        }
        crate::prepare::remove_dead(graph, &mut PrepareReport::default());
    }
    if !out.opset_import.iter().any(|o| o.domain == DOMAIN) {
        out.opset_import
            .push(tract_onnx::pb::OperatorSetIdProto { domain: DOMAIN.into(), version: 1 });
    }
    out
}
