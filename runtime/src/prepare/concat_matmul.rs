//! The DPT readout rewrite.
//!
//! DPT's "project" readout concatenates every patch token with the (broadcast) class token and
//! projects the result:
//! `MatMul(Concat([t, Expand(Unsqueeze(r, 1), shape(t))], axis=-1), W) (+ bias)`.
//! tract 0.23 fails in its EinSum declutter on this. Since
//! `concat([a_0, .., a_k], -1) @ W == sum_j a_j @ W[rows_j]`, the concat is replaced by one MatMul
//! per input against its row block of the constant `W`, summed with broadcasting Adds. An input
//! that is an `Expand` of something whose last axis already has the right size is used
//! unexpanded: the broadcasting Add restores the shape (at least one input stays full-sized).
//! Whatever consumed the MatMul output (the bias Add, ...) now reads the sum, under the same name.

use std::collections::HashMap;

use tract_onnx::pb::{GraphProto, ModelProto, NodeProto, TensorProto};

use super::fold::{attr_i, is_standard};
use super::shapes::Shapes;
use super::tensor::{Data, Tensor};
use super::{node_label, subgraph_reads, Names};
use crate::Result;

/// One rewrite: the MatMul at `matmul_index` is replaced by `nodes`, which read `initializers`.
pub(crate) struct Plan {
    matmul_index: usize,
    nodes: Vec<NodeProto>,
    initializers: Vec<TensorProto>,
}

/// Finds every rewritable `Concat -> MatMul` and prepares its replacement.
pub(crate) fn plan(model: &ModelProto) -> Result<Vec<Plan>> {
    let Some(graph) = model.graph.as_ref() else { return Ok(vec![]) };
    let mut producer: HashMap<&str, usize> = HashMap::new();
    let mut readers: HashMap<String, usize> = HashMap::new();
    for (i, n) in graph.node.iter().enumerate() {
        for o in n.output.iter().filter(|o| !o.is_empty()) {
            producer.insert(o.as_str(), i);
        }
        for inp in n.input.iter().filter(|s| !s.is_empty()) {
            *readers.entry(inp.clone()).or_default() += 1;
        }
        let mut nested = Default::default();
        subgraph_reads(n, &mut nested);
        for s in nested {
            *readers.entry(s).or_default() += 1;
        }
    }
    for o in &graph.output {
        *readers.entry(o.name.clone()).or_default() += 1;
    }
    let inits: HashMap<&str, &TensorProto> =
        graph.initializer.iter().map(|t| (t.name.as_str(), t)).collect();
    // a MatMul is only worth the (possibly costly) shape analysis if it reads a Concat
    let candidates: Vec<usize> = graph
        .node
        .iter()
        .enumerate()
        .filter(|(_, n)| {
            n.op_type == "MatMul"
                && is_standard(n)
                && n.input.len() == 2
                && n.output.len() == 1
                && !n.output[0].is_empty()
                && weight_of(graph, &producer, &inits, &n.input[1]).is_some()
                && concat_of(graph, &producer, &readers, &inits, &n.input[0]).is_some()
        })
        .map(|(i, _)| i)
        .collect();
    if candidates.is_empty() {
        return Ok(vec![]);
    }
    let mut shapes = Shapes::new(model, graph);
    let mut names = Names::of(graph);
    let mut plans = vec![];
    for i in candidates {
        let mm = &graph.node[i];
        let Some((ci, flattened)) = concat_of(graph, &producer, &readers, &inits, &mm.input[0])
        else {
            continue;
        };
        let concat = &graph.node[ci];
        let concat_out = &concat.output[0];
        let Some((k, n, weight)) = weight_of(graph, &producer, &inits, &mm.input[1]) else {
            continue;
        };
        let parts: Vec<&String> = concat.input.iter().filter(|s| !s.is_empty()).collect();
        if parts.len() < 2 || parts.len() != concat.input.len() {
            continue;
        }
        let Some(axis) = attr_i(concat, "axis") else { continue };
        if axis != -1 {
            let rank =
                shapes.rank(concat_out).or_else(|| parts.iter().find_map(|p| shapes.rank(p)));
            let Some(rank) = rank else { continue };
            if rank < 2 || (axis != rank as i64 - 1 && axis != -1) {
                continue;
            }
        }
        // row block sizes
        let mut sizes: Vec<Option<i64>> = parts.iter().map(|p| shapes.last_dim(p)).collect();
        let unknown: Vec<usize> = (0..sizes.len()).filter(|&j| sizes[j].is_none()).collect();
        if unknown.len() == 1 {
            let known: i64 = sizes.iter().flatten().sum();
            sizes[unknown[0]] = Some(k as i64 - known);
        }
        let Some(sizes) = sizes
            .into_iter()
            .map(|s| s.filter(|&s| s > 0).map(|s| s as usize))
            .collect::<Option<Vec<usize>>>()
        else {
            continue;
        };
        if sizes.iter().sum::<usize>() != k {
            continue;
        }
        // what each block multiplies: the concat input, or what its Expand broadcasts
        let mut sources: Vec<(String, bool)> = vec![];
        for (p, &size) in parts.iter().zip(&sizes) {
            let pre_expand = producer.get(p.as_str()).map(|&e| &graph.node[e]).filter(|e| {
                e.op_type == "Expand"
                    && is_standard(e)
                    && e.input.len() == 2
                    && !e.input[0].is_empty()
            });
            let unexpanded = pre_expand.and_then(|e| {
                let src = &e.input[0];
                let dims = shapes.dims(src)?;
                (!dims.is_empty() && dims.last().copied().flatten() == Some(size as i64))
                    .then(|| src.clone())
            });
            match unexpanded {
                Some(src) => sources.push((src, true)),
                None => sources.push(((*p).clone(), false)),
            }
        }
        if sources.iter().all(|s| s.1) {
            sources[0] = (parts[0].clone(), false);
        }

        // flattened to [.., K] first (onnxsim's `Reshape -> Gemm`): the sum is flattened to
        // [.., N] the same way, which keeps the last axis, so it is the same reshape
        if flattened.as_ref().is_some_and(|shape| shape.last() != Some(&(k as i64))) {
            continue;
        }
        let base = node_label(mm);
        let out_name = if flattened.is_some() {
            names.fresh(&format!("{}_unflattened", mm.output[0]))
        } else {
            mm.output[0].clone()
        };
        let mut nodes = vec![];
        let mut initializers = vec![];
        let mut partials = vec![];
        let mut row = 0;
        for (j, ((src, _), &size)) in sources.iter().zip(&sizes).enumerate() {
            let wname = names.fresh(&format!("{}_rows{}_{}", mm.input[1], row, row + size));
            match &weight {
                Weight::Float(wv) => {
                    let block = Tensor::f32(vec![size, n], wv[row * n..(row + size) * n].to_vec());
                    initializers.push(block.to_proto(&wname));
                }
                Weight::Codes { codes, dequantize } => {
                    // the row block's codes, dequantized as the whole was (scales per column)
                    let codes_name = names.fresh(&format!("{wname}_codes"));
                    initializers.push(TensorProto {
                        name: codes_name.clone(),
                        dims: vec![size as i64, n as i64],
                        data_type: codes.data_type,
                        raw_data: codes.raw_data[row * n..(row + size) * n].to_vec(),
                        ..Default::default()
                    });
                    let mut input = dequantize.input.clone();
                    input[0] = codes_name;
                    nodes.push(NodeProto {
                        name: names.fresh(&format!("{base}_rows{j}_dequantize")),
                        op_type: "DequantizeLinear".into(),
                        input,
                        output: vec![wname.clone()],
                        attribute: dequantize.attribute.clone(),
                        ..Default::default()
                    });
                }
            }
            row += size;
            let pname = names.fresh(&format!("{out_name}_part{j}"));
            nodes.push(NodeProto {
                name: names.fresh(&format!("{base}_part{j}")),
                op_type: "MatMul".into(),
                input: vec![src.clone(), wname],
                output: vec![pname.clone()],
                ..Default::default()
            });
            partials.push(pname);
        }
        let mut acc = partials[0].clone();
        for (j, p) in partials.iter().enumerate().skip(1) {
            let last = j == partials.len() - 1;
            let sum =
                if last { out_name.clone() } else { names.fresh(&format!("{out_name}_sum{j}")) };
            nodes.push(NodeProto {
                name: names.fresh(&format!("{base}_sum{j}")),
                op_type: "Add".into(),
                input: vec![acc, p.clone()],
                output: vec![sum.clone()],
                ..Default::default()
            });
            acc = sum;
        }
        if let Some(mut shape) = flattened {
            if let Some(last) = shape.last_mut() {
                *last = n as i64;
            }
            let shape_name = names.fresh(&format!("{base}_shape"));
            initializers.push(Tensor::i64(vec![shape.len()], shape).to_proto(&shape_name));
            nodes.push(NodeProto {
                name: names.fresh(&format!("{base}_flatten")),
                op_type: "Reshape".into(),
                input: vec![out_name, shape_name],
                output: vec![mm.output[0].clone()],
                ..Default::default()
            });
        }
        plans.push(Plan { matmul_index: i, nodes, initializers });
    }
    Ok(plans)
}

/// A MatMul's constant weight: float values, or int8 / uint8 codes and the DequantizeLinear
/// that reads them (NNCF and ONNX Runtime quantize the readout's weight).
enum Weight {
    Float(Vec<f32>),
    Codes { codes: Box<TensorProto>, dequantize: Box<NodeProto> },
}

/// The [K, N] weight `value` of a MatMul: a float initializer, or `DequantizeLinear` of rank-2
/// byte codes with inline data whose scales are per tensor or per column (axis 1), so that
/// a block of rows dequantizes with the same scale and zero point inputs.
fn weight_of(
    graph: &GraphProto,
    producer: &HashMap<&str, usize>,
    inits: &HashMap<&str, &TensorProto>,
    value: &str,
) -> Option<(usize, usize, Weight)> {
    if let Some(t) = inits.get(value) {
        let w = Tensor::from_proto(t)?;
        let Data::F32(v) = w.data else { return None };
        return (w.shape.len() == 2).then(|| (w.shape[0], w.shape[1], Weight::Float(v)));
    }
    let dq = &graph.node[*producer.get(value)?];
    if dq.op_type != "DequantizeLinear" || !is_standard(dq) || dq.input.len() < 2 {
        return None;
    }
    let codes = *inits.get(dq.input[0].as_str())?;
    let byte_codes = codes.data_type == 2 || codes.data_type == 3;
    let (k, n) = match codes.dims[..] {
        [k, n] if k > 0 && n > 0 => (k as usize, n as usize),
        _ => return None,
    };
    if !byte_codes || codes.raw_data.len() != k * n {
        return None;
    }
    let scales = inits.get(dq.input[1].as_str())?;
    let per_tensor = scales.dims.iter().product::<i64>() == 1;
    let axis = attr_i(dq, "axis").unwrap_or(1);
    if !per_tensor && axis != 1 && axis != -1 {
        return None;
    }
    Some((k, n, Weight::Codes { codes: Box::new(codes.clone()), dequantize: Box::new(dq.clone()) }))
}

/// The Concat a MatMul's input comes from, read by nothing else: directly, or through a
/// `Reshape` to a constant shape (then also that shape). A shape with a 0 (copy a dimension)
/// is not taken: copying from an input of another rank is not what the rewrite can repeat.
fn concat_of(
    graph: &GraphProto,
    producer: &HashMap<&str, usize>,
    readers: &HashMap<String, usize>,
    inits: &HashMap<&str, &TensorProto>,
    value: &str,
) -> Option<(usize, Option<Vec<i64>>)> {
    let sole = |v: &str| readers.get(v).copied() == Some(1);
    let p = *producer.get(value)?;
    let node = &graph.node[p];
    if !is_standard(node) || !sole(value) {
        return None;
    }
    match node.op_type.as_str() {
        "Concat" => Some((p, None)),
        "Reshape" if node.input.len() == 2 => {
            let shape = Tensor::from_proto(inits.get(node.input[1].as_str())?)?.as_i64s()?;
            if shape.is_empty() || shape.contains(&0) || attr_i(node, "allowzero") == Some(1) {
                return None;
            }
            let c = *producer.get(node.input[0].as_str())?;
            let concat = &graph.node[c];
            (concat.op_type == "Concat" && is_standard(concat) && sole(&node.input[0]))
                .then_some((c, Some(shape)))
        }
        _ => None,
    }
}

/// Applies the plans; returns how many were applied. The replaced Concat (and Expand) nodes are
/// left for dead code elimination.
pub(crate) fn apply(graph: &mut GraphProto, plans: Vec<Plan>) -> usize {
    let count = plans.len();
    let mut by_index: HashMap<usize, Plan> =
        plans.into_iter().map(|p| (p.matmul_index, p)).collect();
    let old = std::mem::take(&mut graph.node);
    for (i, node) in old.into_iter().enumerate() {
        match by_index.remove(&i) {
            Some(plan) => {
                graph.node.extend(plan.nodes);
                graph.initializer.extend(plan.initializers);
            }
            None => graph.node.push(node),
        }
    }
    count
}
