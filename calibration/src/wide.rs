//! Which activations get 16-bit codes: the two ends of the network.
//!
//! On the trained tiny model most of int8's drift comes from a few layers' 8-bit activations
//! (BENCHMARKS.md, "where the drift is"): the layers the sensitivity scan ranks first are the
//! convolution that reads the image and the convolutions of the output tail, the chain from the
//! last merge of the decoder to the depth map, where no later layer averages their rounding
//! away. Keeping the first and last layers at higher precision is the usual practice of low-bit
//! quantization; here they keep int8 weights and take 16-bit activations, which AVX2's word
//! kernel multiplies at the cost of 8-bit ones (see the kernels' `conv`).
//!
//! Found from the graph alone (no extra pass over the frames):
//! - input convolutions: a quantized `Conv` whose input is a graph input, or made from one by
//!   element-wise ops with constants (the normalisation);
//! - the output tail: from each graph output back through nodes with one non-constant input
//!   (convolutions, resizes, activations), up to the first node that merges two tensors.
//!
//! A tensor goes 16-bit when every quantized node reading it is such a `Conv` whose product
//! fits the 16-bit kernel's exact i32 sum (`wide_max_products`): a tensor read by a matrix
//! product, or a wider convolution, stays 8-bit.

use std::collections::{BTreeSet, HashMap, HashSet};

use edge_depth_kernels::conv::wide_max_products;
use tract_onnx::pb::{GraphProto, ModelProto, NodeProto};

use crate::plan::Target;

/// Element-wise ops with constants that may sit between the image and the first convolution.
const NORMALISATION: &[&str] = &["Sub", "Div", "Mul", "Add", "Identity", "Cast"];

/// The activation tensors (by name) that get 16-bit codes, each with the quantized nodes that
/// read it.
pub fn choose(model: &ModelProto, targets: &[Target]) -> Vec<(String, Vec<String>)> {
    let Some(g) = model.graph.as_ref() else { return vec![] };
    let constants: HashSet<&str> = g
        .initializer
        .iter()
        .map(|t| t.name.as_str())
        .chain(g.node.iter().filter(|n| n.op_type == "Constant").flat_map(constant_outputs))
        .collect();
    let producer: HashMap<&str, &NodeProto> =
        g.node.iter().flat_map(|n| n.output.iter().map(move |o| (o.as_str(), n))).collect();

    let mut chosen: BTreeSet<&str> = BTreeSet::new();
    // Input convolutions.
    let graph_inputs: HashSet<&str> = g.input.iter().map(|i| i.name.as_str()).collect();
    for t in targets.iter().filter(|t| t.op == "Conv") {
        let mut value = t.activation.as_str();
        loop {
            if graph_inputs.contains(value) {
                chosen.insert(t.node.as_str());
                break;
            }
            match producer.get(value) {
                Some(p) if NORMALISATION.contains(&p.op_type.as_str()) => {
                    match dynamic_inputs(p, &constants)[..] {
                        [one] => value = one,
                        _ => break,
                    }
                }
                _ => break,
            }
        }
    }
    // The output tail.
    let target_nodes: HashSet<&str> = targets.iter().map(|t| t.node.as_str()).collect();
    for out in &g.output {
        let mut value = out.name.as_str();
        while let Some(p) = producer.get(value) {
            if target_nodes.contains(p.name.as_str()) {
                chosen.insert(p.name.as_str());
            }
            match dynamic_inputs(p, &constants)[..] {
                [one] => value = one,
                _ => break,
            }
        }
    }

    let mut readers: HashMap<&str, Vec<&Target>> = HashMap::new();
    for t in targets {
        readers.entry(t.activation.as_str()).or_default().push(t);
    }
    let mut wide = vec![];
    let mut seen = HashSet::new();
    for t in targets.iter().filter(|t| chosen.contains(t.node.as_str())) {
        if !seen.insert(t.activation.as_str()) {
            continue;
        }
        let all = &readers[t.activation.as_str()];
        if all.iter().all(|r| fits_wide(g, r)) {
            wide.push((t.activation.clone(), all.iter().map(|r| r.node.clone()).collect()));
        }
    }
    wide
}

/// The inputs of `n` that are not constants.
fn dynamic_inputs<'a>(n: &'a NodeProto, constants: &HashSet<&str>) -> Vec<&'a str> {
    n.input.iter().map(|s| s.as_str()).filter(|s| !s.is_empty() && !constants.contains(s)).collect()
}

fn constant_outputs(n: &NodeProto) -> impl Iterator<Item = &str> {
    n.output.iter().map(|s| s.as_str())
}

/// A `Conv` whose products per output (input channels x kernel taps) fit the exact 16-bit sum.
fn fits_wide(g: &GraphProto, t: &Target) -> bool {
    if t.op != "Conv" {
        return false;
    }
    let Some(w) = g.initializer.iter().find(|i| i.name == t.weight) else { return false };
    let products: i64 = w.dims.iter().skip(1).product();
    w.dims.len() == 4 && products > 0 && products as usize <= wide_max_products(0)
}
