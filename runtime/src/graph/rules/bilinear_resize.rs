//! ONNX `Resize` in linear mode (no antialias) with constant sizes or scales and a
//! half-pixel or align-corners mapping to `EdgeDepthResizeBilinear`. Two rules before this one
//! take a resize into a neighbour instead: `pointwise_before_resize`, `resize_into_int8_conv`.

use edge_depth_kernels::resize::CoordinateMode;
use tract_onnx::pb::{GraphProto, NodeProto};

use crate::graph::index::GraphIndex;
use crate::graph::proto::{attr_i, attr_s, float_values, int64_values, is_op};
use crate::graph::rewrite::{Claims, Outcome, Rewrite, Rule};
use crate::ops::{ResizeAttrs, ResizeTarget};

pub(crate) struct BilinearResize;

/// Counted by all three resize rules.
pub(crate) const COUNT: &str = "bilinear resize";

/// A `Resize` node our kernel takes: its attributes.
pub(crate) fn resize_attrs(ix: &GraphIndex, n: &NodeProto) -> Option<ResizeAttrs> {
    if !is_op(n, "Resize")
        || attr_s(n, "mode") != Some(b"linear")
        || attr_i(n, "antialias").unwrap_or(0) != 0
    {
        return None;
    }
    let mode = match attr_s(n, "coordinate_transformation_mode").unwrap_or(b"half_pixel") {
        b"half_pixel" | b"pytorch_half_pixel" => CoordinateMode::HalfPixel,
        b"align_corners" => CoordinateMode::AlignCorners,
        _ => return None,
    };
    let konst =
        |i: usize| n.input.get(i).filter(|s| !s.is_empty()).and_then(|s| ix.init.get(s.as_str()));
    let target = if let Some(sizes) = konst(3) {
        match int64_values(sizes)?[..] {
            [b, c, h, w] if [b, c, h, w].iter().all(|&d| d >= 1) => {
                ResizeTarget::Sizes(h as usize, w as usize)
            }
            _ => return None,
        }
    } else {
        match float_values(konst(2)?)?[..] {
            [1.0, 1.0, h, w] if h > 0.0 && w > 0.0 => ResizeTarget::Scales(h, w),
            _ => return None,
        }
    };
    Some(ResizeAttrs { mode, target })
}

impl Rule for BilinearResize {
    fn name(&self) -> &'static str {
        "bilinear_resize"
    }

    fn apply(&self, g: &GraphProto, ix: &GraphIndex, at: usize, _: &Claims) -> Outcome {
        let n = &g.node[at];
        let Some(attrs) = resize_attrs(ix, n) else { return Outcome::No };
        Outcome::Rewrite(Rewrite::one(
            attrs.to_node(&n.name, n.input[0].clone(), n.output[0].clone()),
            at,
            vec![at],
            COUNT,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::proto::string_attr;
    use crate::graph::testing::Net;

    #[test]
    fn a_linear_resize_becomes_our_op_and_a_cubic_one_stays() {
        let mut net = Net::new(&[1, 3, 4, 4]);
        let y = net.upsample("image", b"align_corners");
        let (model, report) = net.finish(&y).run(&[&BilinearResize]);
        assert_eq!(report.count(COUNT), 1);
        let node = &model.graph.as_ref().unwrap().node[0];
        let attrs = ResizeAttrs::from_attributes(node, "").unwrap().unwrap();
        assert_eq!(
            (attrs.mode, attrs.target),
            (CoordinateMode::AlignCorners, ResizeTarget::Scales(2.0, 2.0))
        );

        let mut net = Net::new(&[1, 3, 4, 4]);
        let scales = net.f32_const("scales", &[4], &[1.0, 1.0, 2.0, 2.0]);
        let y =
            net.node_attrs("Resize", &["image", "", &scales], vec![string_attr("mode", b"cubic")]);
        let (model, report) = net.finish(&y).run(&[&BilinearResize]);
        assert_eq!(report.count(COUNT), 0);
        assert_eq!(Net::ops(&model), ["Resize"]);
    }
}
