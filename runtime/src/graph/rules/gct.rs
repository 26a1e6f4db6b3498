//! The gated channel transformation as MonoFormer exports it (15 nodes), found from its
//! `Mul(x, x)`: ReduceSum(hw) -> Add eps -> Sqrt -> Mul alpha = e; Mul(e, e) -> ReduceMean(c) ->
//! Add eps -> Sqrt -> Div(gamma, .) = n; Mul(e, n) -> Add beta -> Tanh -> Add 1 -> Mul(x, .),
//! every intermediate read only inside the chain, to `EdgeDepthGct` (one pass for the
//! per-channel sums of squares, one for the gated output; x squared is never written).

use tract_onnx::pb::{GraphProto, NodeProto};

use crate::graph::index::GraphIndex;
use crate::graph::proto::{attr_i, attr_ints, int64_values, is_op};
use crate::graph::rewrite::{Claims, Outcome, Rewrite, Rule};
use crate::ops::GctAttrs;

pub(crate) struct Gct;

pub(crate) const COUNT: &str = "gated channel transform";

impl Rule for Gct {
    fn name(&self) -> &'static str {
        "gct"
    }

    fn apply(&self, g: &GraphProto, ix: &GraphIndex, at: usize, _: &Claims) -> Outcome {
        matched(g, ix, at).into()
    }
}

fn matched(g: &GraphProto, ix: &GraphIndex, at: usize) -> Option<Rewrite> {
    let square = &g.node[at];
    if !is_op(square, "Mul") || square.input.len() != 2 || square.input[0] != square.input[1] {
        return None;
    }
    let x = square.input[0].as_str();
    let scalar = |n: &NodeProto, value: &str| {
        ix.other_constant(n, value).filter(|(_, v)| v.len() == 1).map(|(_, v)| v[0])
    };
    let axes = |n: &NodeProto| match n.input.get(1).filter(|a| !a.is_empty()) {
        Some(a) => ix.init.get(a.as_str()).and_then(|t| int64_values(t)),
        None => attr_ints(n, "axes"),
    };
    let keeps_dims = |n: &NodeProto| attr_i(n, "keepdims").is_none_or(|k| k == 1);
    let (sum_i, sum) = ix.sole_reader_of(&square.output[0], "ReduceSum")?;
    if axes(sum)? != [2, 3] || !keeps_dims(sum) {
        return None;
    }
    let (eps_i, eps) = ix.sole_reader_of(&sum.output[0], "Add")?;
    let epsilon = scalar(eps, &sum.output[0])?;
    let (l2_i, l2) = ix.sole_reader_of(&eps.output[0], "Sqrt")?;
    let (emb_i, emb) = ix.sole_reader_of(&l2.output[0], "Mul")?;
    let (alpha, _) = ix.other_constant(emb, &l2.output[0])?;
    let e = emb.output[0].as_str();
    // e is read by Mul(e, e) and by Mul(e, n), nothing else.
    let mut readers = ix.readers.get(e)?.clone();
    readers.sort_unstable();
    readers.dedup();
    let [r0, r1] = readers[..] else { return None };
    let squares_e = |i: usize| is_op(&g.node[i], "Mul") && g.node[i].input.iter().all(|v| v == e);
    let (esq_i, scaled_i) = if squares_e(r0) {
        (r0, r1)
    } else if squares_e(r1) {
        (r1, r0)
    } else {
        return None;
    };
    let esq = &g.node[esq_i];
    let (mean_i, mean) = ix.sole_reader_of(&esq.output[0], "ReduceMean")?;
    if attr_ints(mean, "axes").or_else(|| axes(mean))? != [1] || !keeps_dims(mean) {
        return None;
    }
    let (eps2_i, eps2) = ix.sole_reader_of(&mean.output[0], "Add")?;
    let epsilon_mean = scalar(eps2, &mean.output[0])?;
    let (rms_i, rms) = ix.sole_reader_of(&eps2.output[0], "Sqrt")?;
    let (div_i, div) = ix.sole_reader_of(&rms.output[0], "Div")?;
    if div.input.len() != 2
        || div.input[1] != rms.output[0]
        || !ix.init.contains_key(div.input[0].as_str())
    {
        return None;
    }
    let gamma = div.input[0].clone();
    let scaled = &g.node[scaled_i];
    if !is_op(scaled, "Mul")
        || ix.sole_reader(&div.output[0]) != Some(scaled_i)
        || !scaled.input.iter().any(|v| v == e)
    {
        return None;
    }
    let (shift_i, shift) = ix.sole_reader_of(&scaled.output[0], "Add")?;
    let (beta, _) = ix.other_constant(shift, &scaled.output[0])?;
    let (tanh_i, tanh) = ix.sole_reader_of(&shift.output[0], "Tanh")?;
    let (gate_i, gate) = ix.sole_reader_of(&tanh.output[0], "Add")?;
    let (out_i, out) = ix.sole_reader_of(&gate.output[0], "Mul")?;
    if scalar(gate, &tanh.output[0])? != 1.0 || !out.input.iter().any(|v| v == x) {
        return None;
    }
    let node = GctAttrs { epsilon, epsilon_mean }.to_node(
        &out.name,
        vec![x.to_string(), alpha, gamma, beta],
        out.output[0].clone(),
    );
    let taken = vec![
        out_i, at, sum_i, eps_i, l2_i, emb_i, esq_i, mean_i, eps2_i, rms_i, div_i, scaled_i,
        shift_i, tanh_i, gate_i,
    ];
    Some(Rewrite::one(node, out_i, taken, COUNT))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::testing::Net;

    /// The exported GCT on image [1, 3, 4, 4]; `tap` adds a reader of the embedding's square.
    fn exported_gct(tap: bool) -> crate::graph::testing::Built {
        let mut net = Net::new(&[1, 3, 4, 4]);
        let c = |net: &mut Net, name: &str, v: f32| net.f32_const(name, &[], &[v]);
        let (eps, one) = (c(&mut net, "eps", 1e-5), c(&mut net, "one", 1.0));
        let (alpha, gamma, beta) = (
            net.f32_const("alpha", &[1, 3, 1, 1], &[1.0; 3]),
            net.f32_const("gamma", &[1, 3, 1, 1], &[0.5; 3]),
            net.f32_const("beta", &[1, 3, 1, 1], &[0.0; 3]),
        );
        let sq = net.node("Mul", &["image", "image"], &[]);
        let hw = net.i64_const("hw", &[2, 3]);
        let s = net.node_attrs(
            "ReduceSum",
            &[&sq, &hw],
            vec![crate::graph::proto::int_attr("keepdims", 1)],
        );
        let s = net.node("Add", &[&s, &eps], &[]);
        let l2 = net.node("Sqrt", &[&s], &[]);
        let e = net.node("Mul", &[&l2, &alpha], &[]);
        let esq = net.node("Mul", &[&e, &e], &[]);
        let m = net.node_attrs(
            "ReduceMean",
            &[&esq],
            vec![
                crate::graph::proto::ints_attr("axes", vec![1]),
                crate::graph::proto::int_attr("keepdims", 1),
            ],
        );
        let m = net.node("Add", &[&m, &eps], &[]);
        let rms = net.node("Sqrt", &[&m], &[]);
        let n = net.node("Div", &[&gamma, &rms], &[]);
        let en = net.node("Mul", &[&e, &n], &[]);
        let sh = net.node("Add", &[&en, &beta], &[]);
        let t = net.node("Tanh", &[&sh], &[]);
        let gate = net.node("Add", &[&t, &one], &[]);
        let out = net.node("Mul", &["image", &gate], &[]);
        let out = if tap { net.node("Add", &[&out, &esq], &[]) } else { out };
        net.finish(&out)
    }

    #[test]
    fn the_exported_gct_becomes_one_op() {
        let (model, report) = exported_gct(false).run(&[&Gct]);
        assert_eq!(report.count(COUNT), 1);
        assert_eq!(Net::ops(&model), ["EdgeDepthGct"]);
        assert_eq!(
            model.graph.as_ref().unwrap().node[0].input,
            ["image", "alpha", "gamma", "beta"]
        );
    }

    #[test]
    fn an_intermediate_read_elsewhere_keeps_the_chain() {
        let (model, report) = exported_gct(true).run(&[&Gct]);
        assert_eq!(report.count(COUNT), 0);
        assert_eq!(Net::ops(&model).len(), 16);
    }
}
