//! `Add(product, r)` (either order) on the output of an int8 matrix product that nothing else
//! reads, r not a constant: the product adds r in its epilogue (a transformer block's
//! `x + proj(...)`), without a pass over three tensors.

use tract_onnx::pb::GraphProto;

use crate::graph::index::GraphIndex;
use crate::graph::proto::is_op;
use crate::graph::rewrite::{Claims, Outcome, Rewrite, Rule};
use crate::ops::{is_ours, Int8MatMulAttrs, INT8_MATMUL};

pub(crate) struct ResidualIntoMatMul;

pub(crate) const COUNT: &str = "residual into int8 matmul epilogue";

impl Rule for ResidualIntoMatMul {
    fn name(&self) -> &'static str {
        "residual_into_matmul"
    }

    fn apply(&self, g: &GraphProto, ix: &GraphIndex, at: usize, _: &Claims) -> Outcome {
        let add = &g.node[at];
        if !is_op(add, "Add") || add.input.len() != 2 || add.input[0] == add.input[1] {
            return Outcome::No;
        }
        let product = |i: usize| {
            let mm_i = ix.producer_of(&add.input[i])?;
            let mm = &g.node[mm_i];
            (is_ours(mm, INT8_MATMUL)
                && !Int8MatMulAttrs::has_residual(mm)
                && ix.sole_reader(&add.input[i]) == Some(at))
            .then_some(mm_i)
        };
        let (mm_i, other) = match (product(0), product(1)) {
            (Some(mm_i), _) => (mm_i, &add.input[1]),
            (None, Some(mm_i)) => (mm_i, &add.input[0]),
            _ => return Outcome::No,
        };
        if ix.init.contains_key(other.as_str()) {
            return Outcome::No; // a constant: a bias, which the int8 rule folds already
        }
        // At the Add's place: after r is computed.
        let node =
            Int8MatMulAttrs::fuse_residual(&g.node[mm_i], other.clone(), add.output[0].clone());
        Outcome::Rewrite(Rewrite::one(node, at, vec![mm_i, at], COUNT))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::rules::int8_matmul::Int8MatMul;
    use crate::graph::testing::{Built, Net};

    fn block(tap: bool) -> Built {
        let mut net = Net::new(&[1, 5, 16]);
        let x = net.quantized("image");
        let w = net.int8_weight("w", &[16, 16], 1);
        let y = net.node("MatMul", &[&x, &w], &[]);
        let s = net.node("Add", &["image", &y], &[]);
        let out = if tap { net.node("Mul", &[&s, &y], &[]) } else { s };
        Built(net.finish(&out).run(&[&Int8MatMul]).0)
    }

    #[test]
    fn a_residual_add_goes_into_the_products_epilogue() {
        let (model, report) = block(false).run(&[&ResidualIntoMatMul]);
        assert_eq!(report.count(COUNT), 1);
        assert_eq!(Net::ops(&model), ["EdgeDepthInt8MatMul"]);
        let node = &model.graph.as_ref().unwrap().node[0];
        assert_eq!(node.input, ["image", "image"]);
        assert!(Int8MatMulAttrs::from_node(node).unwrap().residual);
    }

    #[test]
    fn a_product_read_elsewhere_keeps_its_add() {
        let (model, report) = block(true).run(&[&ResidualIntoMatMul]);
        assert_eq!(report.count(COUNT), 0);
        assert_eq!(Net::ops(&model), ["EdgeDepthInt8MatMul", "Add", "Mul"]);
    }
}
