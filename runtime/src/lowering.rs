//! What the two proto-level lowerings ([`crate::quantized`], [`crate::fused`]) share: an index
//! of who produces and who reads each value, constant decoding, and splicing the replacement
//! nodes into a copy of the model.

use std::collections::{HashMap, HashSet};

use tract_onnx::pb::{tensor_proto::DataType, GraphProto, ModelProto, NodeProto, TensorProto};

use edge_depth_kernels::Isa;
use tract_onnx::pb::{attribute_proto::AttributeType, AttributeProto};

use crate::prepare::PrepareReport;
use crate::quantized::lower::DOMAIN;

/// The attribute of each of our nodes that names the kernel family it runs on.
pub(crate) const KERNELS_ATTR: &str = "kernels";

/// Names `isa` in every node of our domain: the op builders read it there, so one session's
/// family cannot leak into another's (tract's op builders are plain functions).
pub(crate) fn stamp_family(model: &mut ModelProto, isa: Isa) {
    let Some(g) = model.graph.as_mut() else { return };
    for n in g.node.iter_mut().filter(|n| n.domain == DOMAIN) {
        n.attribute.retain(|a| a.name != KERNELS_ATTR);
        n.attribute.push(AttributeProto { name: KERNELS_ATTR.into(), r#type: AttributeType::String as i32, s: isa.name().as_bytes().to_vec(), ..Default::default() });
    }
}

/// `model` with every node of our domain naming `isa`: itself when they all do already (the
/// lowerings' own copies), a stamped copy otherwise (a file that carries our ops itself).
pub(crate) fn with_family(model: &ModelProto, isa: Isa) -> std::borrow::Cow<'_, ModelProto> {
    let named = |n: &NodeProto| n.attribute.iter().any(|a| a.name == KERNELS_ATTR && a.s == isa.name().as_bytes());
    let nodes = model.graph.iter().flat_map(|g| g.node.iter());
    if nodes.filter(|n| n.domain == DOMAIN).all(named) {
        return std::borrow::Cow::Borrowed(model);
    }
    let mut copy = model.clone();
    stamp_family(&mut copy, isa);
    std::borrow::Cow::Owned(copy)
}

/// The kernel family `node` names (see [`stamp_family`]).
pub(crate) fn family(node: &NodeProto) -> tract_onnx::prelude::TractResult<Isa> {
    let a = node.attribute.iter().find(|a| a.name == KERNELS_ATTR);
    let name = a.map(|a| String::from_utf8_lossy(&a.s).into_owned());
    let name = name.ok_or_else(|| tract_hir::internal::format_err!("{}: no {KERNELS_ATTR} attribute naming its kernel family", node.name))?;
    Isa::by_name(&name).map_err(|e| tract_hir::internal::format_err!("{}: {e}", node.name))
}

pub(crate) struct GraphIndex<'a> {
    pub graph: &'a GraphProto,
    /// Value name -> index of the node writing it.
    pub producer: HashMap<&'a str, usize>,
    /// Value name -> indices of the nodes reading it.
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

    /// The standard-domain node of type `op` that writes `value`.
    pub fn produced_by(&self, value: &str, op: &str) -> Option<&'a NodeProto> {
        let g: &'a GraphProto = self.graph;
        self.producer.get(value).map(|&i| &g.node[i]).filter(|n| n.op_type == op && is_standard(n))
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

    /// A constant scalar f32 initializer.
    pub fn scalar(&self, value: &str) -> Option<f32> {
        self.init.get(value).and_then(|t| float_values(t)).filter(|v| v.len() == 1).map(|v| v[0])
    }
}

pub(crate) fn is_standard(n: &NodeProto) -> bool {
    n.domain.is_empty() || n.domain == "ai.onnx"
}

/// The values of a float32 initializer, or None for another type.
pub(crate) fn float_values(t: &TensorProto) -> Option<Vec<f32>> {
    if t.data_type != DataType::Float as i32 {
        return None;
    }
    if t.raw_data.is_empty() {
        Some(t.float_data.clone())
    } else {
        Some(t.raw_data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
    }
}

/// A copy of `model` where node i is replaced by `replacement[i]`, the `removed` nodes are
/// dropped, this project's domain is imported and whatever no longer has a reader is removed.
/// Replacements sit at the place of the node they replace, which keeps the order topological
/// as long as their inputs were defined before that node.
pub(crate) fn splice(model: &ModelProto, mut replacement: HashMap<usize, NodeProto>, removed: &HashSet<usize>) -> ModelProto {
    let mut out = model.clone();
    if replacement.is_empty() {
        return out;
    }
    if let Some(graph) = out.graph.as_mut() {
        let nodes = std::mem::take(&mut graph.node);
        for (i, n) in nodes.into_iter().enumerate() {
            if !removed.contains(&i) {
                graph.node.push(replacement.remove(&i).unwrap_or(n));
            }
        }
        crate::prepare::remove_dead(graph, &mut PrepareReport::default());
    }
    if !out.opset_import.iter().any(|o| o.domain == DOMAIN) {
        out.opset_import.push(tract_onnx::pb::OperatorSetIdProto { domain: DOMAIN.into(), version: 1 });
    }
    out
}
