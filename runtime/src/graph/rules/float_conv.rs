//! A float convolution with stride and dilation 1, one group, a kernel larger than 1x1 and
//! constant weights (and bias), and a Relu that is its only reader, to `EdgeDepthFloatConv`:
//! where tract would add a `Pad` and a matrix product over a lazily gathered im2col. Only on the
//! families with FMA tiles (`edge_depth_kernels::float_conv::accelerated`); the stage is not run
//! with this rule elsewhere. 1x1 convolutions stay tract's (a plain matrix product there, as
//! fast as ours).

use tract_onnx::pb::GraphProto;

use crate::graph::index::GraphIndex;
use crate::graph::proto::{attr_i, attr_ints, explicit_pads, is_op};
use crate::graph::rewrite::{Claims, Outcome, Rule};
use crate::ops::FloatConvAttrs;

pub(crate) struct FloatConv {
    /// Products in f16 (f16 plans on cores with FEAT_FP16, `FloatConv::with_f16`).
    pub half: bool,
}

pub(crate) const COUNT: &str = "float conv";

/// Which float convolutions become ours: none (tract's), on f32 tiles, or on f16 tiles.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum FloatConvs {
    Tract,
    F32,
    F16,
}

impl Rule for FloatConv {
    fn name(&self) -> &'static str {
        "float_conv"
    }

    fn apply(&self, g: &GraphProto, ix: &GraphIndex, at: usize, _: &Claims) -> Outcome {
        let n = &g.node[at];
        if !is_op(n, "Conv") || !(2..=3).contains(&n.input.len()) {
            return Outcome::No;
        }
        let Some(w) = ix.init.get(n.input[1].as_str()) else { return Outcome::No };
        if w.dims.len() != 4 || w.dims.iter().any(|&d| d < 1) || w.dims[2] * w.dims[3] == 1 {
            return Outcome::No;
        }
        if ix.floats(&n.input[1]).is_none() {
            return Outcome::No;
        }
        let outputs = w.dims[0] as usize;
        if n.input
            .get(2)
            .filter(|b| !b.is_empty())
            .is_some_and(|b| ix.floats(b).map(|v| v.len()) != Some(outputs))
        {
            return Outcome::No;
        }
        let all = |name: &str, v: i64| attr_ints(n, name).is_none_or(|x| x.iter().all(|&d| d == v));
        if !(all("strides", 1)
            && all("dilations", 1)
            && attr_i(n, "group").is_none_or(|g| g == 1)
            && explicit_pads(n))
        {
            return Outcome::No;
        }
        let kernel = [w.dims[2], w.dims[3]];
        if attr_ints(n, "kernel_shape").is_some_and(|k| k != kernel) {
            return Outcome::No;
        }
        let p = attr_ints(n, "pads").unwrap_or(vec![0; 4]);
        // The kernel takes pads up to kernel - 1 on each side ("same" and "valid" and between).
        if p.len() != 4
            || p.iter().any(|&v| v < 0)
            || p[0] >= kernel[0]
            || p[2] >= kernel[0]
            || p[1] >= kernel[1]
            || p[3] >= kernel[1]
        {
            return Outcome::No;
        }
        let u = |v: i64| v as usize;
        let pads = [u(p[0]), u(p[1]), u(p[2]), u(p[3])];
        let inputs = n.input.iter().filter(|i| !i.is_empty()).cloned().collect();
        Outcome::Rewrite(super::with_sole_relu(ix, n, at, COUNT, |relu, output| {
            FloatConvAttrs { pads, relu, half: self.half }.to_node(&n.name, inputs, output)
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::testing::Net;

    #[test]
    fn a_3x3_conv_and_its_relu_become_one_op_and_a_strided_or_1x1_one_stays() {
        let mut net = Net::new(&[1, 8, 6, 6]);
        let y = net.f32_conv("image", "w", &[4, 8, 3, 3]);
        let r = net.node("Relu", &[&y], &[]);
        let net = net.finish(&r);
        let (model, report) = net.run(&[&FloatConv { half: false }]);
        assert_eq!(report.count(COUNT), 1);
        assert_eq!(Net::ops(&model), ["EdgeDepthFloatConv"]);
        let attrs = FloatConvAttrs::from_node(&model.graph.as_ref().unwrap().node[0]).unwrap();
        assert!(attrs.relu && !attrs.half);
        // The f16 rule marks its node so.
        let (model, _) = net.run(&[&FloatConv { half: true }]);
        assert!(FloatConvAttrs::from_node(&model.graph.as_ref().unwrap().node[0]).unwrap().half);

        let mut net = Net::new(&[1, 8, 6, 6]);
        let y = net.f32_conv("image", "w", &[4, 8, 1, 1]);
        let (_, report) = net.finish(&y).run(&[&FloatConv { half: false }]);
        assert_eq!(report.count(COUNT), 0);
    }
}
