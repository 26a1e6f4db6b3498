//! `LayerNormalization` over the last axis with a constant scale (and bias), only its first
//! output read, to `EdgeDepthLayerNorm` (one statistics pass and one output pass per row).

use tract_onnx::pb::GraphProto;

use crate::graph::index::GraphIndex;
use crate::graph::proto::{attr_f, attr_i, is_op};
use crate::graph::rewrite::{Claims, Outcome, Rewrite, Rule};
use crate::ops::LayerNormAttrs;

pub(crate) struct LayerNorm;

pub(crate) const COUNT: &str = "layer norm";

impl Rule for LayerNorm {
    fn name(&self) -> &'static str {
        "layer_norm"
    }

    fn apply(&self, g: &GraphProto, ix: &GraphIndex, at: usize, _: &Claims) -> Outcome {
        let n = &g.node[at];
        if !is_op(n, "LayerNormalization")
            || !(2..=3).contains(&n.input.len())
            || attr_i(n, "axis").unwrap_or(-1) != -1
        {
            return Outcome::No;
        }
        if n.output.iter().skip(1).any(|o| !o.is_empty() && ix.readers.contains_key(o.as_str())) {
            return Outcome::No;
        }
        let Some(scale) = ix.floats(&n.input[1]) else { return Outcome::No };
        let bias = n.input.get(2).filter(|b| !b.is_empty());
        if bias.is_some_and(|b| ix.floats(b).map(|v| v.len()) != Some(scale.len())) {
            return Outcome::No;
        }
        let inputs =
            [n.input[0].clone(), n.input[1].clone()].into_iter().chain(bias.cloned()).collect();
        let attrs = LayerNormAttrs { epsilon: attr_f(n, "epsilon").unwrap_or(1e-5) };
        Outcome::Rewrite(Rewrite::one(
            attrs.to_node(&n.name, inputs, n.output[0].clone()),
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
    fn a_last_axis_layer_norm_becomes_ours_and_one_with_a_read_mean_stays() {
        let mut net = Net::new(&[1, 5, 8]);
        let (s, b) = (net.f32_const("s", &[8], &[1.5; 8]), net.f32_const("b", &[8], &[0.1; 8]));
        let y = net.node_attrs(
            "LayerNormalization",
            &["image", &s, &b],
            vec![crate::graph::proto::float_attr("epsilon", 1e-6)],
        );
        let (model, report) = net.finish(&y).run(&[&LayerNorm]);
        assert_eq!(report.count(COUNT), 1);
        assert_eq!(LayerNormAttrs::from_node(&model.graph.as_ref().unwrap().node[0]).epsilon, 1e-6);

        let mut net = Net::new(&[1, 5, 8]);
        let s = net.f32_const("s", &[8], &[1.5; 8]);
        let mut ln = tract_onnx::pb::NodeProto {
            op_type: "LayerNormalization".into(),
            name: "ln".into(),
            input: vec!["image".into(), s],
            output: vec!["y".into(), "mean".into()],
            ..Default::default()
        };
        ln.attribute.push(crate::graph::proto::int_attr("axis", -1));
        let built = net.finish("sum");
        let mut model = built.0;
        let g = model.graph.as_mut().unwrap();
        g.node.push(ln);
        g.node.push(tract_onnx::pb::NodeProto {
            op_type: "Add".into(),
            name: "sum".into(),
            input: vec!["y".into(), "mean".into()],
            output: vec!["sum".into()],
            ..Default::default()
        });
        let (model, report) = crate::graph::testing::Built(model).run(&[&LayerNorm]);
        assert_eq!(report.count(COUNT), 0);
        assert_eq!(Net::ops(&model), ["LayerNormalization", "Add"]);
    }
}
