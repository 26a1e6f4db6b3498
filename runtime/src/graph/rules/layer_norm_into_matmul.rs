//! A layer norm whose only reader is an int8 matrix product (as its data input) is done by that
//! product while it quantizes each row, so the normalised tensor is never written. A stage of
//! its own after the fusions, so that the product's other fusions (GELU, residual) are in its
//! node already.

use tract_onnx::pb::GraphProto;

use crate::graph::index::GraphIndex;
use crate::graph::rewrite::{Claims, Outcome, Rewrite, Rule};
use crate::ops::int8::InputNorm;
use crate::ops::{is_ours, Int8MatMulAttrs, LayerNormAttrs, INT8_MATMUL, LAYER_NORM};

pub(crate) struct LayerNormIntoMatMul;

pub(crate) const COUNT: &str = "layer norm into int8 matmul quantization";

impl Rule for LayerNormIntoMatMul {
    fn name(&self) -> &'static str {
        "layer_norm_into_matmul"
    }

    fn apply(&self, g: &GraphProto, ix: &GraphIndex, at: usize, _: &Claims) -> Outcome {
        let n = &g.node[at];
        if !is_ours(n, LAYER_NORM) {
            return Outcome::No;
        }
        let Some(j) = ix
            .sole_reader_ours(&n.output[0], INT8_MATMUL)
            .filter(|&j| !Int8MatMulAttrs::has_input_norm(&g.node[j]))
        else {
            return Outcome::No;
        };
        let Some(gamma) = n.input.get(1).and_then(|v| ix.floats(v)) else { return Outcome::No };
        let beta = match n.input.get(2).filter(|b| !b.is_empty()) {
            Some(b) => match ix.floats(b) {
                Some(b) => b,
                None => return Outcome::No,
            },
            None => vec![0.0; gamma.len()],
        };
        let norm = InputNorm { epsilon: LayerNormAttrs::from_node(n).epsilon, gamma, beta };
        let node = Int8MatMulAttrs::fuse_input_norm(&g.node[j], n.input[0].clone(), &norm);
        Outcome::Rewrite(Rewrite::one(node, j, vec![at, j], COUNT))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::rules::{int8_matmul::Int8MatMul, layer_norm::LayerNorm};
    use crate::graph::testing::{Built, Net};

    fn norm_then_product(tap: bool) -> Built {
        let mut net = Net::new(&[1, 5, 16]);
        let (s, b) = (net.f32_const("s", &[16], &[1.5; 16]), net.f32_const("b", &[16], &[0.1; 16]));
        let ln = net.node("LayerNormalization", &["image", &s, &b], &[]);
        let x = net.quantized(&ln);
        let w = net.int8_weight("w", &[16, 8], 1);
        let y = net.node("MatMul", &[&x, &w], &[]);
        let out =
            if tap { net.node("ReduceMean", &[&ln], &[("axes", vec![2])]) } else { y.clone() };
        let out = if tap { net.node("Add", &[&y, &out], &[]) } else { out };
        let built = net.finish(&out);
        let (m, _) = built.run(&[&Int8MatMul]);
        Built(Built(m).run(&[&LayerNorm]).0)
    }

    #[test]
    fn a_layer_norm_feeding_an_int8_product_is_done_by_the_product() {
        let (model, report) = norm_then_product(false).run(&[&LayerNormIntoMatMul]);
        assert_eq!(report.count(COUNT), 1);
        assert_eq!(Net::ops(&model), ["EdgeDepthInt8MatMul"]);
        let node = &model.graph.as_ref().unwrap().node[0];
        assert_eq!(node.input, ["image"]);
        assert_eq!(
            Int8MatMulAttrs::from_node(node).unwrap().input_norm.map(|n| n.gamma.len()),
            Some(16)
        );
    }

    #[test]
    fn a_norm_read_elsewhere_stays() {
        let (model, report) = norm_then_product(true).run(&[&LayerNormIntoMatMul]);
        assert_eq!(report.count(COUNT), 0);
        assert_eq!(
            Net::ops(&model),
            ["EdgeDepthLayerNorm", "EdgeDepthInt8MatMul", "ReduceMean", "Add"]
        );
    }
}
