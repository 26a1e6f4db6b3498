//! A `Relu` whose only reader is an int8 convolution (as its data input): the convolution
//! clamps its input codes at the zero point instead, which is exact since quantization is
//! monotone. (A Relu that a fused norm took already stays there: the norm rule runs first.)

use tract_onnx::pb::GraphProto;

use crate::graph::index::GraphIndex;
use crate::graph::proto::is_op;
use crate::graph::rewrite::{Claims, Outcome, Rewrite, Rule};
use crate::ops::{Int8ConvAttrs, INT8_CONV};

pub(crate) struct ReluIntoInt8Conv;

pub(crate) const COUNT: &str = "relu into int8 conv quantization";

impl Rule for ReluIntoInt8Conv {
    fn name(&self) -> &'static str {
        "relu_into_int8_conv"
    }

    fn apply(&self, g: &GraphProto, ix: &GraphIndex, at: usize, _: &Claims) -> Outcome {
        let n = &g.node[at];
        if !is_op(n, "Relu") || n.input.len() != 1 {
            return Outcome::No;
        }
        let Some(j) = ix
            .sole_reader_ours(&n.output[0], INT8_CONV)
            .filter(|&j| !Int8ConvAttrs::has_input_relu(&g.node[j]))
        else {
            return Outcome::No;
        };
        let conv = Int8ConvAttrs::fuse_input_relu(&g.node[j], n.input[0].clone());
        Outcome::Rewrite(Rewrite::one(conv, j, vec![at, j], COUNT))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::rules::int8_conv::ALL as Int8Conv;
    use crate::graph::testing::{Built, Net};

    fn relu_then_int8_conv(tap: bool) -> Built {
        let mut net = Net::new(&[1, 3, 4, 4]);
        let r = net.node("Relu", &["image"], &[]);
        let x = net.quantized(&r);
        let w = net.int8_weight("w", &[4, 3, 1, 1], 0);
        let y = net.node("Conv", &[&x, &w], &[]);
        let out = if tap { net.node("Add", &[&y, &r], &[]) } else { y };
        Built(net.finish(&out).run(&[&Int8Conv]).0)
    }

    #[test]
    fn a_relu_before_an_int8_conv_becomes_a_clamp_of_its_codes() {
        let (model, report) = relu_then_int8_conv(false).run(&[&ReluIntoInt8Conv]);
        assert_eq!(report.count(COUNT), 1);
        assert_eq!(Net::ops(&model), ["EdgeDepthInt8Conv"]);
        let node = &model.graph.as_ref().unwrap().node[0];
        assert!(Int8ConvAttrs::from_node(node).unwrap().input_relu);
        assert_eq!(node.input, ["image"]);
    }

    #[test]
    fn a_relu_read_elsewhere_stays() {
        let (model, report) = relu_then_int8_conv(true).run(&[&ReluIntoInt8Conv]);
        assert_eq!(report.count(COUNT), 0);
        assert_eq!(Net::ops(&model), ["Relu", "EdgeDepthInt8Conv", "Add"]);
    }
}
