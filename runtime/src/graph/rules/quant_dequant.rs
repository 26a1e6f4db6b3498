//! Every `DequantizeLinear(QuantizeLinear(x))` with one shared scale and zero point that the
//! product rules did not take (the quantized input of a layer that stays float, a quantized
//! output) becomes one `EdgeDepthQuantDequant` reading x; the QuantizeLinear goes once nothing
//! else reads it. tract rounds `x * (1 / scale)`, which puts values next to a rounding boundary
//! on the other code; ONNX divides. A stage after the products', so that the pairs feeding them
//! are gone and not counted.

use tract_onnx::pb::GraphProto;

use super::qdq::activation;
use crate::graph::index::GraphIndex;
use crate::graph::proto::is_qdq_op;
use crate::graph::rewrite::{Claims, Outcome, Rewrite, Rule};
use crate::ops::QuantDequantAttrs;

pub(crate) struct QuantDequant {
    /// Only the 16-bit pairs: what tract's float path cannot run (it reads 8-bit codes only).
    pub only_wide: bool,
}

pub(crate) const COUNT: &str = "exact quantize-dequantize";

impl Rule for QuantDequant {
    fn name(&self) -> &'static str {
        "quant_dequant"
    }

    fn apply(&self, g: &GraphProto, ix: &GraphIndex, at: usize, _: &Claims) -> Outcome {
        let n = &g.node[at];
        if !is_qdq_op(n, "DequantizeLinear") {
            return Outcome::No;
        }
        let Ok((x, act)) = activation(ix, &n.output[0]) else { return Outcome::No };
        if self.only_wide && act.bits == 8 {
            return Outcome::No;
        }
        Outcome::Rewrite(Rewrite::one(
            QuantDequantAttrs { act }.to_node(&n.name, x, n.output[0].clone()),
            at,
            vec![at],
            COUNT,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::testing::Net;

    #[test]
    fn a_q_dq_pair_becomes_one_exact_op_and_a_dq_of_a_constant_stays() {
        let mut net = Net::new(&[1, 3, 4, 4]);
        let x = net.quantized("image");
        let y = net.node("Relu", &[&x], &[]);
        let (model, report) = net.finish(&y).run(&[&QuantDequant { only_wide: false }]);
        assert_eq!(report.count(COUNT), 1, "{report:?}");
        assert_eq!(Net::ops(&model), ["EdgeDepthQuantDequant", "Relu"]);

        let mut net = Net::new(&[1, 16]);
        let w = net.int8_weight("w", &[16, 8], 1);
        let y = net.node("MatMul", &["image", &w], &[]);
        let (model, report) = net.finish(&y).run(&[&QuantDequant { only_wide: false }]);
        assert_eq!(report.count(COUNT), 0);
        assert_eq!(Net::ops(&model), ["DequantizeLinear", "MatMul"]);
    }

    #[test]
    fn a_quantize_read_elsewhere_too_stays_for_that_reader() {
        let mut net = Net::new(&[1, 3, 4, 4]);
        let x = net.quantized("image");
        // The QuantizeLinear's codes also go to an int8 consumer (a Cast here).
        let q = net.node("QuantizeLinear", &["image", "s0", "z0"], &[]);
        let cast = net.node_with_ints("Cast", &[&q], &[("to", 1)]);
        let sum = net.node("Add", &[&x, &cast], &[]);
        let (model, report) = net.finish(&sum).run(&[&QuantDequant { only_wide: false }]);
        assert_eq!(report.count(COUNT), 1, "{report:?}");
        assert_eq!(Net::ops(&model), ["EdgeDepthQuantDequant", "QuantizeLinear", "Cast", "Add"]);
    }
}
