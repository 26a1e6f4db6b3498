//! `Conv1x1(Resize(x))` to `Resize(Conv1x1(x))` when the 1x1 convolution (float or int8, unit
//! geometry, no fused activation) is the resize's only reader. Both are linear, one mixes
//! channels per pixel, the other pixels per channel, and the interpolation weights sum to 1,
//! which carries the bias through: DPT's fusion blocks up-sample 2x and then apply a 1x1 conv,
//! and the other order runs the conv on a quarter of the pixels. In int8 the input is then
//! quantized before the interpolation instead of after it (the same scale): at most half a
//! step either way.

use tract_onnx::pb::GraphProto;

use super::bilinear_resize::{resize_attrs, COUNT as RESIZES};
use crate::graph::index::GraphIndex;
use crate::graph::proto::{attr_i, attr_ints, explicit_pads, is_op};
use crate::graph::rewrite::{Claims, Outcome, Rewrite, Rule};
use crate::ops::{is_ours, Int8ConvAttrs, INT8_CONV};

pub(crate) struct PointwiseBeforeResize;

pub(crate) const COUNT: &str = "1x1 conv moved before its resize";

/// True when node `i` is a 1x1 convolution that commutes with a resize, reading `value` as its
/// data input.
fn commutes(ix: &GraphIndex, i: usize, value: &str) -> bool {
    let n = ix.node(i);
    if n.input.first().map(String::as_str) != Some(value) {
        return false;
    }
    if is_ours(n, INT8_CONV) {
        return Int8ConvAttrs::is_plain_pointwise(n);
    }
    let one_by_one = n
        .input
        .get(1)
        .and_then(|w| ix.init.get(w.as_str()))
        .is_some_and(|t| t.dims.len() == 4 && t.dims[2] == 1 && t.dims[3] == 1);
    let all = |name: &str, v: i64| attr_ints(n, name).is_none_or(|x| x.iter().all(|&d| d == v));
    is_op(n, "Conv")
        && one_by_one
        && all("strides", 1)
        && all("pads", 0)
        && attr_i(n, "group").is_none_or(|g| g == 1)
        && explicit_pads(n)
}

impl Rule for PointwiseBeforeResize {
    fn name(&self) -> &'static str {
        "pointwise_before_resize"
    }

    fn apply(&self, g: &GraphProto, ix: &GraphIndex, at: usize, _: &Claims) -> Outcome {
        let n = &g.node[at];
        let Some(attrs) = resize_attrs(ix, n) else { return Outcome::No };
        let Some(j) = ix.sole_reader(&n.output[0]).filter(|&j| commutes(ix, j, &n.output[0]))
        else {
            return Outcome::No;
        };
        // The conv takes the resize's place reading its input, the resize the conv's, writing
        // the conv's output.
        let mut conv = g.node[j].clone();
        let low = format!("{}.before_resize", conv.output[0]);
        conv.input[0] = n.input[0].clone();
        let out = std::mem::replace(&mut conv.output[0], low.clone());
        let resize = attrs.to_node(&n.name, low, out);
        Outcome::Rewrite(Rewrite {
            taken: vec![at, j],
            placed: vec![(at, conv), (j, resize)],
            counts: vec![RESIZES, COUNT],
            initializers: vec![],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::testing::Net;

    #[test]
    fn a_1x1_conv_after_a_resize_runs_before_it() {
        let mut net = Net::new(&[1, 4, 3, 3]);
        let up = net.upsample("image", b"align_corners");
        let y = net.f32_conv(&up, "w", &[2, 4, 1, 1]);
        let (model, report) = net.finish(&y).run(&[&PointwiseBeforeResize]);
        assert_eq!((report.count(COUNT), report.count(RESIZES)), (1, 1), "{report:?}");
        assert_eq!(Net::ops(&model), ["Conv", "EdgeDepthResizeBilinear"]);
        let g = model.graph.as_ref().unwrap();
        assert_eq!(
            (g.node[0].input[0].as_str(), g.node[1].output[0].as_str()),
            ("image", y.as_str())
        );
    }

    #[test]
    fn a_resize_read_twice_or_a_3x3_conv_stays_in_order() {
        let mut net = Net::new(&[1, 4, 3, 3]);
        let up = net.upsample("image", b"align_corners");
        let y = net.f32_conv(&up, "w", &[2, 4, 1, 1]);
        let z = net.node("ReduceMean", &[&up], &[("axes", vec![1])]);
        let sum = net.node("Add", &[&y, &z], &[]);
        let (_, report) = net.finish(&sum).run(&[&PointwiseBeforeResize]);
        assert_eq!(report.count(COUNT), 0);

        let mut net = Net::new(&[1, 4, 3, 3]);
        let up = net.upsample("image", b"align_corners");
        let y = net.f32_conv(&up, "w", &[2, 4, 3, 3]);
        let (_, report) = net.finish(&y).run(&[&PointwiseBeforeResize]);
        assert_eq!(report.count(COUNT), 0);
    }
}
