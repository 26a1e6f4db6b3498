//! A 2-D `MaxPool` without dilation, ceil rounding, auto padding, storage order or indices
//! output to `EdgeDepthMaxPool` (rows reduced first, then the window's columns).

use tract_onnx::pb::GraphProto;

use crate::graph::index::GraphIndex;
use crate::graph::proto::{attr_i, attr_ints, explicit_pads, is_op};
use crate::graph::rewrite::{Claims, Outcome, Rewrite, Rule};
use crate::ops::MaxPoolAttrs;

pub(crate) struct MaxPool;

pub(crate) const COUNT: &str = "max pool";

impl Rule for MaxPool {
    fn name(&self) -> &'static str {
        "max_pool"
    }

    fn apply(&self, g: &GraphProto, _: &GraphIndex, at: usize, _: &Claims) -> Outcome {
        let n = &g.node[at];
        if !is_op(n, "MaxPool") || n.output.iter().skip(1).any(|o| !o.is_empty()) {
            return Outcome::No;
        }
        let Some(kernel) =
            attr_ints(n, "kernel_shape").filter(|k| k.len() == 2 && k.iter().all(|&v| v > 0))
        else {
            return Outcome::No;
        };
        let strides = attr_ints(n, "strides").unwrap_or(vec![1, 1]);
        let pads = attr_ints(n, "pads").unwrap_or(vec![0; 4]);
        let plain = attr_i(n, "ceil_mode").is_none_or(|c| c == 0)
            && attr_i(n, "storage_order").is_none_or(|s| s == 0)
            && explicit_pads(n)
            && attr_ints(n, "dilations").is_none_or(|d| d.iter().all(|&v| v == 1));
        if !plain
            || strides.len() != 2
            || strides.iter().any(|&v| v < 1)
            || pads.len() != 4
            || pads.iter().any(|&v| v < 0)
        {
            return Outcome::No;
        }
        let u = |v: i64| v as usize;
        let attrs = MaxPoolAttrs {
            kernel: [u(kernel[0]), u(kernel[1])],
            strides: [u(strides[0]), u(strides[1])],
            pads: [u(pads[0]), u(pads[1]), u(pads[2]), u(pads[3])],
        };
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
    use crate::graph::testing::Net;

    #[test]
    fn a_plain_max_pool_becomes_ours_and_a_ceil_mode_one_stays() {
        let mut net = Net::new(&[1, 2, 9, 9]);
        let y = net.node(
            "MaxPool",
            &["image"],
            &[("kernel_shape", vec![3, 3]), ("strides", vec![2, 2]), ("pads", vec![0, 0, 1, 1])],
        );
        let (model, report) = net.finish(&y).run(&[&MaxPool]);
        assert_eq!(report.count(COUNT), 1);
        let attrs = MaxPoolAttrs::from_node(&model.graph.as_ref().unwrap().node[0]).unwrap();
        assert_eq!(attrs, MaxPoolAttrs { kernel: [3, 3], strides: [2, 2], pads: [0, 0, 1, 1] });

        let mut net = Net::new(&[1, 2, 9, 9]);
        let mut attrs = vec![crate::graph::proto::ints_attr("kernel_shape", vec![3, 3])];
        attrs.push(crate::graph::proto::int_attr("ceil_mode", 1));
        let y = net.node_attrs("MaxPool", &["image"], attrs);
        let (model, report) = net.finish(&y).run(&[&MaxPool]);
        assert_eq!(report.count(COUNT), 0);
        assert_eq!(Net::ops(&model), ["MaxPool"]);
    }
}
