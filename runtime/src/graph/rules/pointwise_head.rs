//! A float 1x1 convolution (unit geometry, one group) to at most
//! `edge_depth_kernels::pointwise::MAX_OUTPUTS` channels with constant weights (and bias), and
//! a Relu that is its only reader, to `EdgeDepthPointwiseConv`: a depth head's last layer,
//! which tract runs as a matrix product with N = 1 after packing the whole input.

use tract_onnx::pb::GraphProto;

use crate::graph::index::GraphIndex;
use crate::graph::proto::{attr_i, attr_ints, explicit_pads, is_op};
use crate::graph::rewrite::{Claims, Outcome, Rule};
use crate::ops::PointwiseAttrs;

pub(crate) struct PointwiseHead;

pub(crate) const COUNT: &str = "pointwise head";

impl Rule for PointwiseHead {
    fn name(&self) -> &'static str {
        "pointwise_head"
    }

    fn apply(&self, g: &GraphProto, ix: &GraphIndex, at: usize, _: &Claims) -> Outcome {
        let n = &g.node[at];
        if !is_op(n, "Conv") || !(2..=3).contains(&n.input.len()) {
            return Outcome::No;
        }
        let Some(w) = ix.init.get(n.input[1].as_str()) else { return Outcome::No };
        let outputs = w.dims.first().copied().unwrap_or(0) as usize;
        if w.dims.len() != 4
            || w.dims[2] != 1
            || w.dims[3] != 1
            || outputs == 0
            || outputs > edge_depth_kernels::pointwise::MAX_OUTPUTS
            || ix.floats(&n.input[1]).is_none()
        {
            return Outcome::No;
        }
        if n.input
            .get(2)
            .filter(|b| !b.is_empty())
            .is_some_and(|b| ix.floats(b).map(|v| v.len()) != Some(outputs))
        {
            return Outcome::No;
        }
        let all = |name: &str, v: i64| attr_ints(n, name).is_none_or(|x| x.iter().all(|&d| d == v));
        if !(all("strides", 1)
            && all("pads", 0)
            && all("dilations", 1)
            && attr_i(n, "group").is_none_or(|g| g == 1)
            && explicit_pads(n))
        {
            return Outcome::No;
        }
        let inputs = n.input.iter().filter(|i| !i.is_empty()).cloned().collect();
        Outcome::Rewrite(super::with_sole_relu(ix, n, at, COUNT, |relu, output| {
            PointwiseAttrs { relu }.to_node(&n.name, inputs, output)
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::testing::Net;

    #[test]
    fn a_1x1_conv_to_one_channel_and_its_relu_become_one_op() {
        let mut net = Net::new(&[1, 8, 4, 4]);
        let y = net.f32_conv("image", "w", &[1, 8, 1, 1]);
        let r = net.node("Relu", &[&y], &[]);
        let (model, report) = net.finish(&r).run(&[&PointwiseHead]);
        assert_eq!(report.count(COUNT), 1);
        assert!(PointwiseAttrs::from_node(&model.graph.as_ref().unwrap().node[0]).relu);
    }

    #[test]
    fn a_relu_read_twice_stays_and_a_wide_conv_is_not_a_head() {
        let mut net = Net::new(&[1, 8, 4, 4]);
        let y = net.f32_conv("image", "w", &[1, 8, 1, 1]);
        let r = net.node("Relu", &[&y], &[]);
        let s = net.node("Add", &[&r, &y], &[]);
        let (model, report) = net.finish(&s).run(&[&PointwiseHead]);
        assert_eq!(report.count(COUNT), 1);
        assert_eq!(Net::ops(&model), ["EdgeDepthPointwiseConv", "Relu", "Add"]);
        assert!(!PointwiseAttrs::from_node(&model.graph.as_ref().unwrap().node[0]).relu);

        let mut net = Net::new(&[1, 8, 4, 4]);
        let y = net.f32_conv("image", "w", &[16, 8, 1, 1]);
        let (_, report) = net.finish(&y).run(&[&PointwiseHead]);
        assert_eq!(report.count(COUNT), 0);
    }
}
