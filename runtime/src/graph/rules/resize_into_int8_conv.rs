//! A bilinear `Resize` whose only reader is an int8 convolution (as its data input): the
//! convolution makes its resized input itself, row by row as it blocks and quantizes it, so the
//! up-sampled f32 tensor (63 MB before MonoFormer's last 3x3 conv) is never written.

use tract_onnx::pb::GraphProto;

use super::bilinear_resize::{resize_attrs, COUNT as RESIZES};
use crate::graph::index::GraphIndex;
use crate::graph::rewrite::{Claims, Outcome, Rewrite, Rule};
use crate::ops::{Int8ConvAttrs, INT8_CONV};

pub(crate) struct ResizeIntoInt8Conv;

pub(crate) const COUNT: &str = "resize into int8 conv";

impl Rule for ResizeIntoInt8Conv {
    fn name(&self) -> &'static str {
        "resize_into_int8_conv"
    }

    fn apply(&self, g: &GraphProto, ix: &GraphIndex, at: usize, _: &Claims) -> Outcome {
        let n = &g.node[at];
        let Some(attrs) = resize_attrs(ix, n) else { return Outcome::No };
        let Some(j) = ix.sole_reader_ours(&n.output[0], INT8_CONV) else { return Outcome::No };
        let conv = Int8ConvAttrs::fuse_input_resize(&g.node[j], n.input[0].clone(), &attrs);
        Outcome::Rewrite(Rewrite::one(conv, j, vec![at, j], RESIZES).counting(COUNT))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::rules::int8_conv::ALL as Int8Conv;
    use crate::graph::testing::Net;

    fn up_then_int8_conv(second_reader: bool) -> crate::graph::testing::Built {
        let mut net = Net::new(&[1, 3, 4, 4]);
        let up = net.upsample("image", b"half_pixel");
        let x = net.quantized(&up);
        let w = net.int8_weight("w", &[4, 3, 3, 3], 0);
        let y = net.node("Conv", &[&x, &w], &[("pads", vec![1, 1, 1, 1])]);
        let out = if second_reader { net.node("Add", &[&y, &up], &[]) } else { y };
        // The int8 stage first, as the pipeline runs it.
        let (model, _) = net.finish(&out).run(&[&Int8Conv]);
        crate::graph::testing::Built(model)
    }

    #[test]
    fn a_resize_feeding_an_int8_conv_is_made_by_the_conv() {
        let (model, report) = up_then_int8_conv(false).run(&[&ResizeIntoInt8Conv]);
        assert_eq!((report.count(COUNT), report.count(RESIZES)), (1, 1), "{report:?}");
        assert_eq!(Net::ops(&model), ["EdgeDepthInt8Conv"]);
        let conv = Int8ConvAttrs::from_node(&model.graph.as_ref().unwrap().node[0]).unwrap();
        assert!(conv.input_resize.is_some());
    }

    #[test]
    fn a_resize_read_elsewhere_too_stays() {
        let (model, report) = up_then_int8_conv(true).run(&[&ResizeIntoInt8Conv]);
        assert_eq!(report.count(COUNT), 0);
        assert_eq!(Net::ops(&model), ["Resize", "EdgeDepthInt8Conv", "Add"]);
    }
}
