//! ONNX-level graph preparation: rewrites the patterns `torch.onnx.export` emits for MonoFormer
//! (timm hybrid ViT + DPT decoder) that tract 0.23 cannot load, before the graph reaches tract.
//!
//! Four steps, in order:
//! 1. constant folding: every node whose inputs are all constants (initializers, `Constant`
//!    nodes, values folded earlier) and whose op the folder knows is evaluated and its consumed
//!    outputs become initializers. This removes the training-mode `BatchNormalization` timm's
//!    weight-standardised convolutions apply to constant weights. Then the shape arithmetic
//!    of exporters (`Shape -> Gather -> Unsqueeze -> Concat -> Reshape`): a `Shape` of a value
//!    whose dimensions tract's analysis knows (the input size is fixed) becomes a constant, and
//!    folding runs again, a few rounds until nothing changes;
//! 2. `Gemm` with a constant weight becomes `MatMul` (+ `Add`), the one form of a product every
//!    later pass knows (see [`gemm`]);
//! 3. the DPT readout rewrite: `MatMul(Concat([a, Expand(b)], -1), W)` becomes
//!    `MatMul(a, W[rows of a]) + MatMul(b, W[rows of b])` (see [`concat_matmul`]);
//! 4. dead code elimination: unconsumed nodes and initializers disappear (graph outputs stay).
//!
//! Names of surviving nodes, values and initializers are unchanged; new ones are unique. The node
//! order stays topological. A graph without these patterns comes out unchanged, and the pass is
//! idempotent.

mod concat_matmul;
mod fold;
mod gemm;
mod shapes;
mod tensor;

#[cfg(test)]
mod tests;

use std::collections::{HashMap, HashSet};
use std::rc::Rc;

use prost::Message;
use tract_onnx::pb::{GraphProto, ModelProto, NodeProto};

use crate::{Error, Result};

/// What [`prepare`] did to a graph.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct PrepareReport {
    /// Nodes evaluated at preparation time and replaced by initializers (`Constant` included).
    pub folded_nodes: usize,
    /// Of those, `BatchNormalization` nodes (training-mode ones are the StdConv pattern).
    pub folded_batch_norms: usize,
    /// Of those, `Shape` nodes of activations whose dimensions are known.
    pub folded_shapes: usize,
    /// Initializers created for folded values still consumed by the graph.
    pub added_initializers: usize,
    /// Nodes with only constant inputs that the folder left for tract (op, type or size not
    /// handled), by node name.
    pub unfolded_constant_nodes: Vec<String>,
    /// `Gemm` nodes with a constant weight rewritten as `MatMul` (+ `Add`).
    pub rewritten_gemms: usize,
    /// `Concat -> MatMul` readout patterns rewritten into a sum of MatMuls.
    pub rewritten_concat_matmuls: usize,
    /// Nodes removed because nothing consumed them any more (after folding and rewriting).
    pub removed_nodes: usize,
    /// Initializers removed because nothing consumed them any more.
    pub removed_initializers: usize,
    /// Node count before and after.
    pub nodes_before: usize,
    pub nodes_after: usize,
}

impl PrepareReport {
    /// True if the pass changed nothing.
    pub fn is_noop(&self) -> bool {
        self.folded_nodes == 0
            && self.rewritten_gemms == 0
            && self.rewritten_concat_matmuls == 0
            && self.removed_nodes == 0
            && self.removed_initializers == 0
            && self.added_initializers == 0
    }
}

/// Prepares `model` in place for tract. See the module documentation.
pub fn prepare(model: &mut ModelProto) -> Result<PrepareReport> {
    let mut report = PrepareReport::default();
    let graph =
        model.graph.as_mut().ok_or_else(|| Error::Prepare("the model has no graph".to_string()))?;
    report.nodes_before = graph.node.len();

    fold_constants(graph, &mut report)?;
    fold_shapes(model, &mut report)?;
    let graph =
        model.graph.as_mut().ok_or_else(|| Error::Prepare("the model has no graph".to_string()))?;
    report.rewritten_gemms = gemm::rewrite(graph);

    let plans = concat_matmul::plan(model)?;
    if !plans.is_empty() {
        let graph = model
            .graph
            .as_mut()
            .ok_or_else(|| Error::Prepare("the model has no graph".to_string()))?;
        report.rewritten_concat_matmuls = concat_matmul::apply(graph, plans);
    }

    let graph =
        model.graph.as_mut().ok_or_else(|| Error::Prepare("the model has no graph".to_string()))?;
    remove_dead(graph, &mut report);
    report.nodes_after = graph.node.len();
    Ok(report)
}

/// Decodes ONNX bytes, prepares the model, and returns it with the report.
pub fn prepare_bytes(bytes: &[u8]) -> Result<(ModelProto, PrepareReport)> {
    let mut model = ModelProto::decode(bytes)
        .map_err(|e| Error::Prepare(format!("cannot decode the ONNX protobuf: {e}")))?;
    let report = prepare(&mut model)?;
    Ok((model, report))
}

/// [`prepare_bytes`], re-encoded.
pub fn prepare_to_bytes(bytes: &[u8]) -> Result<(Vec<u8>, PrepareReport)> {
    let (model, report) = prepare_bytes(bytes)?;
    Ok((model.encode_to_vec(), report))
}

/// A printable name for a node: its name, else its first output.
pub(crate) fn node_label(node: &NodeProto) -> String {
    if !node.name.is_empty() {
        node.name.clone()
    } else {
        node.output.first().cloned().unwrap_or_default()
    }
}

/// Every value name the nested graphs (If/Loop/Scan bodies) of `node` read. Over-approximated:
/// all inputs of inner nodes, which keeps outer values they capture alive.
pub(crate) fn subgraph_reads(node: &NodeProto, out: &mut HashSet<String>) {
    fn graph_reads(g: &GraphProto, out: &mut HashSet<String>) {
        for n in &g.node {
            out.extend(n.input.iter().filter(|s| !s.is_empty()).cloned());
            subgraph_reads(n, out);
        }
        out.extend(g.output.iter().map(|o| o.name.clone()));
    }
    for a in &node.attribute {
        if let Some(g) = &a.g {
            graph_reads(g, out);
        }
        for g in &a.graphs {
            graph_reads(g, out);
        }
    }
}

fn has_subgraph(node: &NodeProto) -> bool {
    node.attribute.iter().any(|a| a.g.is_some() || !a.graphs.is_empty())
}

fn fold_constants(graph: &mut GraphProto, report: &mut PrepareReport) -> Result<()> {
    let protected: HashSet<&str> = graph.output.iter().map(|o| o.name.as_str()).collect();
    let mut consts: HashMap<String, Rc<tensor::Tensor>> = HashMap::new();
    for init in &graph.initializer {
        if let Some(t) = tensor::Tensor::from_proto(init) {
            consts.insert(init.name.clone(), Rc::new(t));
        }
    }
    let initializer_names: HashSet<String> =
        graph.initializer.iter().map(|i| i.name.clone()).collect();
    let mut folded_order: Vec<String> = vec![];
    let mut kept = Vec::with_capacity(graph.node.len());
    for node in std::mem::take(&mut graph.node) {
        let standard = node.domain.is_empty() || node.domain == "ai.onnx";
        let candidate = standard
            && fold::is_foldable_op(&node.op_type)
            && !has_subgraph(&node)
            && !node.output.iter().any(|o| protected.contains(o.as_str()))
            && node.input.iter().all(|i| i.is_empty() || consts.contains_key(i));
        if !candidate {
            if standard
                && !node.input.is_empty()
                && node.input.iter().all(|i| i.is_empty() || consts.contains_key(i))
                && !node.output.iter().any(|o| protected.contains(o.as_str()))
            {
                report.unfolded_constant_nodes.push(node_label(&node));
            }
            kept.push(node);
            continue;
        }
        let inputs: Vec<Option<Rc<tensor::Tensor>>> = node
            .input
            .iter()
            .map(|i| if i.is_empty() { None } else { consts.get(i).cloned() })
            .collect();
        let outputs = fold::eval(&node, &inputs).map_err(|reason| {
            Error::Prepare(format!("node '{}' ({}): {reason}", node_label(&node), node.op_type))
        })?;
        let usable = outputs.filter(|outs| {
            let last_needed = node.output.iter().rposition(|o| !o.is_empty()).map_or(0, |p| p + 1);
            outs.len() >= last_needed && outs.iter().all(|t| t.len() <= fold::MAX_FOLDED_ELEMENTS)
        });
        match usable {
            Some(outs) => {
                for (name, t) in node.output.iter().zip(outs) {
                    if !name.is_empty() {
                        consts.insert(name.clone(), Rc::new(t));
                        folded_order.push(name.clone());
                    }
                }
                report.folded_nodes += 1;
                if node.op_type == "BatchNormalization" {
                    report.folded_batch_norms += 1;
                }
            }
            None => {
                report.unfolded_constant_nodes.push(node_label(&node));
                kept.push(node);
            }
        }
    }
    graph.node = kept;

    // materialise the folded values something still reads
    let mut needed: HashSet<String> = graph.output.iter().map(|o| o.name.clone()).collect();
    for n in &graph.node {
        needed.extend(n.input.iter().filter(|s| !s.is_empty()).cloned());
        subgraph_reads(n, &mut needed);
    }
    for name in folded_order {
        if needed.contains(&name) && !initializer_names.contains(&name) {
            if let Some(t) = consts.get(&name) {
                graph.initializer.push(t.to_proto(&name));
                report.added_initializers += 1;
            }
        }
    }
    Ok(())
}

/// Rounds of shape folding: each analyses the graph once (the costly part), so a few at most;
/// one is usually enough, since folding follows every chain from a known shape to its end.
const SHAPE_ROUNDS: usize = 3;

/// `Shape` nodes of values with known dimensions become `Constant`s, then constants fold again.
fn fold_shapes(model: &mut ModelProto, report: &mut PrepareReport) -> Result<()> {
    for _ in 0..SHAPE_ROUNDS {
        let has_shape =
            |m: &ModelProto| m.graph.as_ref().is_some_and(|g| g.node.iter().any(is_shape_node));
        if !has_shape(model) {
            break;
        }
        let known = shapes::tract_shapes(model);
        let graph = model
            .graph
            .as_mut()
            .ok_or_else(|| Error::Prepare("the model has no graph".to_string()))?;
        let mut replaced = 0;
        for node in graph.node.iter_mut().filter(|n| is_shape_node(n)) {
            let Some(dims) = known.get(&node.input[0]) else { continue };
            let Some(dims) = dims
                .iter()
                .map(|d| d.and_then(|d| usize::try_from(d).ok()))
                .collect::<Option<Vec<usize>>>()
            else {
                continue;
            };
            let value = fold::shape_value(node, &dims).to_proto("");
            *node = NodeProto {
                name: node.name.clone(),
                op_type: "Constant".into(),
                output: node.output.clone(),
                attribute: vec![tract_onnx::pb::AttributeProto {
                    name: "value".into(),
                    r#type: tract_onnx::pb::attribute_proto::AttributeType::Tensor as i32,
                    t: Some(value),
                    ..Default::default()
                }],
                ..Default::default()
            };
            replaced += 1;
        }
        if replaced == 0 {
            break;
        }
        report.folded_shapes += replaced;
        fold_constants(graph, report)?;
    }
    Ok(())
}

fn is_shape_node(n: &NodeProto) -> bool {
    n.op_type == "Shape" && fold::is_standard(n) && n.input.len() == 1 && n.output.len() == 1
}

/// Removes nodes none of whose outputs is read (by a node, a nested graph or a graph output),
/// then initializers nobody reads (with the graph input entries naming them) and `value_info`
/// entries of values that no longer exist.
pub(crate) fn remove_dead(graph: &mut GraphProto, report: &mut PrepareReport) {
    let mut used: HashSet<String> = graph.output.iter().map(|o| o.name.clone()).collect();
    let mut live = vec![false; graph.node.len()];
    for (i, node) in graph.node.iter().enumerate().rev() {
        if node.output.iter().any(|o| !o.is_empty() && used.contains(o)) {
            live[i] = true;
            used.extend(node.input.iter().filter(|s| !s.is_empty()).cloned());
            subgraph_reads(node, &mut used);
        }
    }
    let before = graph.node.len();
    let mut it = live.iter();
    graph.node.retain(|_| it.next().copied().unwrap_or(true));
    report.removed_nodes += before - graph.node.len();

    let mut removed: HashSet<String> = HashSet::new();
    graph.initializer.retain(|init| {
        let keep = used.contains(&init.name);
        if !keep {
            removed.insert(init.name.clone());
        }
        keep
    });
    report.removed_initializers += removed.len();
    if !removed.is_empty() {
        graph.input.retain(|i| !removed.contains(&i.name));
    }

    let mut existing: HashSet<&str> = HashSet::new();
    for n in &graph.node {
        existing.extend(n.output.iter().map(|s| s.as_str()));
    }
    existing.extend(graph.initializer.iter().map(|i| i.name.as_str()));
    existing.extend(graph.input.iter().map(|i| i.name.as_str()));
    let existing: HashSet<String> = existing.into_iter().map(|s| s.to_string()).collect();
    graph.value_info.retain(|v| existing.contains(&v.name));
}

/// Hands out names not used yet by any node, value or initializer of a graph.
pub(crate) struct Names {
    taken: HashSet<String>,
}

impl Names {
    pub(crate) fn of(graph: &GraphProto) -> Names {
        let mut taken = HashSet::new();
        for n in &graph.node {
            taken.insert(n.name.clone());
            taken.extend(n.output.iter().cloned());
            taken.extend(n.input.iter().cloned());
        }
        taken.extend(graph.initializer.iter().map(|i| i.name.clone()));
        taken.extend(graph.input.iter().map(|i| i.name.clone()));
        taken.extend(graph.output.iter().map(|i| i.name.clone()));
        taken.extend(graph.value_info.iter().map(|i| i.name.clone()));
        Names { taken }
    }

    pub(crate) fn fresh(&mut self, base: &str) -> String {
        let mut candidate = base.to_string();
        let mut k = 1;
        while self.taken.contains(&candidate) {
            k += 1;
            candidate = format!("{base}_{k}");
        }
        self.taken.insert(candidate.clone());
        candidate
    }
}
