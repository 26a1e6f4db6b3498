//! `MatMul(a, b) -> [Mul/Div by a constant scalar] -> Softmax(last axis) -> MatMul(., v)` to
//! `EdgeDepthAttention`, each intermediate read only inside the chain. DANet's position
//! attention as the public code writes it, `v' @ softmax(..)^T` (`torch.bmm(value,
//! attention.permute(0, 2, 1))`), is the same product transposed: `(attn @ v'^T)^T`. When a, b and v are the
//! Slice -> Reshape -> Transpose head splits of [n, t, W] projections and the context is
//! transposed back, the op reads and writes the heads in place and those nodes go too.

use edge_depth_kernels::attention::AttentionPrecision;
use tract_onnx::pb::{GraphProto, NodeProto};

use crate::graph::index::GraphIndex;
use crate::graph::proto::{attr_i, attr_ints, int64_values, ints_attr, is_op};
use crate::graph::rewrite::{Claims, Outcome, Rewrite, Rule};
use crate::ops::{AttentionAttrs, Heads};

/// The rule, computing its products in `precision`.
pub(crate) struct Attention {
    pub precision: AttentionPrecision,
}

pub(crate) const COUNT: &str = "attention";
pub(crate) const INTERLEAVED: &str = "attention reading heads in place";

/// How the second product reads the probabilities.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Form {
    /// `MatMul(p, v)`.
    Plain,
    /// `MatMul(v', Transpose(p, [0, 2, 1]))`, v' = v^T (rank 3).
    ValueFirst,
}

/// softmax(scale * MatMul(a, b)) . v ending at `second` (a MatMul): (a, b, v, scale, the nodes
/// taken, the first MatMul last, the form).
fn chain(
    g: &GraphProto,
    ix: &GraphIndex,
    second: usize,
) -> Option<(String, String, String, f32, Vec<usize>, Form)> {
    let mm2 = &g.node[second];
    if !is_op(mm2, "MatMul") || mm2.input.len() != 2 {
        return None;
    }
    // A peer tool's Q/DQ pairs between the products, the scale and the softmax are passed
    // over and taken (counted as absorbed): the fused op computes them in f32.
    let softmax_before = |v: &str| {
        let (p, _) = ix.before_quant_dequants(v);
        ix.produced_by(&p, "Softmax").is_some()
    };
    let (transposed, before_second) = ix.before_quant_dequants(&mm2.input[1]);
    let value_first = ix.produced_by(&transposed, "Transpose").filter(|t| {
        attr_ints(t, "perm").as_deref() == Some(&[0, 2, 1][..])
            && ix.sole_reader(&transposed) == Some(before_second.last().copied().unwrap_or(second))
            && softmax_before(&t.input[0])
    });
    let (form, read, reader, mut taken, mut absorbed) = match value_first {
        Some(t) => {
            let t_i = ix.producer_of(&transposed)?;
            (Form::ValueFirst, t.input[0].clone(), t_i, vec![t_i, second], before_second)
        }
        None => (Form::Plain, mm2.input[0].clone(), second, vec![second], vec![]),
    };
    let (probabilities, passed) = ix.before_quant_dequants(&read);
    absorbed.extend(passed.iter().copied());
    let reader = passed.last().copied().unwrap_or(reader);
    let sm_i = ix.producer_of(&probabilities)?;
    let sm = &g.node[sm_i];
    if !is_op(sm, "Softmax")
        || attr_i(sm, "axis").unwrap_or(-1) != -1
        || ix.sole_reader(&sm.output[0]) != Some(reader)
    {
        return None;
    }
    taken.insert(0, sm_i);
    let mut scale = 1.0f32;
    let (scores, passed) = ix.before_quant_dequants(&sm.input[0]);
    let scores_reader = passed.last().copied().unwrap_or(sm_i);
    absorbed.extend(passed);
    let mut cur = ix.producer_of(&scores)?;
    let scaler = &g.node[cur];
    if (is_op(scaler, "Mul") || is_op(scaler, "Div")) && scaler.input.len() == 2 {
        if ix.sole_reader(&scaler.output[0]) != Some(scores_reader) {
            return None;
        }
        let (value, konst) = match (ix.scalar(&scaler.input[1]), ix.scalar(&scaler.input[0])) {
            (Some(k), _) => (&scaler.input[0], k),
            (None, Some(k)) if scaler.op_type == "Mul" => (&scaler.input[1], k),
            _ => return None,
        };
        scale = if scaler.op_type == "Div" { 1.0 / konst } else { konst };
        if !scale.is_finite() {
            return None;
        }
        taken.push(cur);
        let (energy, passed) = ix.before_quant_dequants(value);
        if ix.sole_reader(&energy) != Some(passed.last().copied().unwrap_or(cur)) {
            return None;
        }
        absorbed.extend(passed);
        cur = ix.producer_of(&energy)?;
    } else if ix.sole_reader(&scores) != Some(scores_reader) {
        return None;
    }
    // absorbed pairs first: the first product stays last (it names the fused op)
    taken.splice(0..0, absorbed);
    let mm1 = &g.node[cur];
    if !is_op(mm1, "MatMul") || mm1.input.len() != 2 {
        return None;
    }
    taken.push(cur);
    let v = if form == Form::Plain { &mm2.input[1] } else { &mm2.input[0] };
    Some((mm1.input[0].clone(), mm1.input[1].clone(), v.clone(), scale, taken, form))
}

/// One head-split operand: `Transpose(perm)` of `Reshape([n, t, H, D])` of an optional
/// last-axis `Slice` of X [n, t, W], each the only reader of the one before. Returns (X, the
/// slice's first column, H, D, the nodes to remove).
fn head_split(
    g: &GraphProto,
    ix: &GraphIndex,
    value: &str,
    perm: &[i64],
) -> Option<(String, i64, i64, i64, Vec<usize>)> {
    let t_i = ix.producer_of(value)?;
    let t = &g.node[t_i];
    if !is_op(t, "Transpose")
        || attr_ints(t, "perm").as_deref() != Some(perm)
        || ix.sole_reader(value).is_none()
    {
        return None;
    }
    let r_i = ix.producer_of(&t.input[0])?;
    let r = &g.node[r_i];
    if !is_op(r, "Reshape") || ix.sole_reader(&t.input[0]) != Some(t_i) {
        return None;
    }
    let (heads, dim) = match int64_values(ix.init.get(r.input.get(1)?.as_str())?)?[..] {
        [n, t, h, d] if n > 0 && t > 0 && h > 0 && d > 0 => (h, d),
        _ => return None,
    };
    let mut removed = vec![t_i, r_i];
    let (x, offset) = match ix.produced_by(&r.input[0], "Slice") {
        Some(s) if ix.sole_reader(&r.input[0]) == Some(r_i) => {
            let konst = |i: usize| {
                s.input
                    .get(i)
                    .filter(|n| !n.is_empty())
                    .and_then(|n| ix.init.get(n.as_str()))
                    .and_then(|t| int64_values(t))
            };
            let (starts, ends, axes) = (konst(1)?, konst(2)?, konst(3)?);
            let steps = konst(4).unwrap_or(vec![1]);
            if starts.len() != 1
                || ends.len() != 1
                || !(axes == [-1] || axes == [2])
                || steps != [1]
                || starts[0] < 0
                || ends[0] - starts[0] != heads * dim
            {
                return None;
            }
            removed.push(ix.producer_of(&r.input[0])?);
            (s.input[0].clone(), starts[0])
        }
        Some(_) => return None,
        None => (r.input[0].clone(), 0),
    };
    Some((x, offset, heads, dim, removed))
}

/// The interleaved-heads form around an attention whose context is `context`: the inputs, the
/// heads, the output and the extra nodes taken (the output transpose last).
fn interleaved_heads(
    g: &GraphProto,
    ix: &GraphIndex,
    a: &str,
    b: &str,
    v: &str,
    context: &str,
) -> Option<([String; 3], Heads, String, Vec<usize>)> {
    let (xq, oq, hq, dq, mut removed) = head_split(g, ix, a, &[0, 2, 1, 3])?;
    let (xk, ok, hk, dk, rk) = head_split(g, ix, b, &[0, 2, 3, 1])?;
    let (xv, ov, hv, dv, rv) = head_split(g, ix, v, &[0, 2, 1, 3])?;
    let (back_i, back) = ix.sole_reader_of(context, "Transpose")?;
    if hq != hk
        || hq != hv
        || dq != dk
        || attr_ints(back, "perm").as_deref() != Some(&[0, 2, 1, 3][..])
    {
        return None;
    }
    removed.extend(rk);
    removed.extend(rv);
    removed.push(back_i);
    let heads = Heads {
        heads: hq as usize,
        head_dim: dq as usize,
        value_dim: dv as usize,
        offsets: [oq as usize, ok as usize, ov as usize],
    };
    Some(([xq, xk, xv], heads, back.output[0].clone(), removed))
}

impl Rule for Attention {
    fn name(&self) -> &'static str {
        "attention"
    }

    fn apply(&self, g: &GraphProto, ix: &GraphIndex, at: usize, claims: &Claims) -> Outcome {
        let Some((a, b, v, scale, taken, form)) = chain(g, ix, at) else { return Outcome::No };
        let absorbed = taken
            .iter()
            .filter(|&&i| crate::ops::is_ours(&g.node[i], crate::ops::QUANT_DEQUANT))
            .count();
        let counted = |mut rw: Rewrite| {
            rw.counts.extend(std::iter::repeat_n(super::ABSORBED, absorbed));
            Outcome::Rewrite(rw)
        };
        let name = format!("{}.fused_attention", g.node[*taken.last().unwrap_or(&at)].name);
        let context = &g.node[at].output[0];
        let attrs = |heads| AttentionAttrs { scale, precision: self.precision, heads };
        if form == Form::ValueFirst {
            // v'^T in, the context transposed back: all three where the second product was
            let transpose = |input: &str, output: &str, what: &str| NodeProto {
                name: format!("{name}.{what}"),
                op_type: "Transpose".into(),
                input: vec![input.to_string()],
                output: vec![output.to_string()],
                attribute: vec![ints_attr("perm", vec![0, 2, 1])],
                ..Default::default()
            };
            let (value_t, context_t) = (format!("{name}.value_t"), format!("{name}.context_t"));
            let op = attrs(None).to_node(&name, vec![a, b, value_t.clone()], context_t.clone());
            return counted(Rewrite {
                taken,
                placed: vec![
                    (at, transpose(&v, &value_t, "value_permute")),
                    (at, op),
                    (at, transpose(&context_t, context, "context_permute")),
                ],
                counts: vec![COUNT],
                initializers: vec![],
            });
        }
        if let Some((inputs, heads, output, extra)) = interleaved_heads(g, ix, &a, &b, &v, context)
            .filter(|(_, _, _, extra)| claims.free(extra))
        {
            // The op sits where the output transpose was: after all its inputs.
            let place = *extra.last().unwrap_or(&at);
            let node = attrs(Some(heads)).to_node(&name, inputs.to_vec(), output);
            return counted(
                Rewrite::one(node, place, taken.into_iter().chain(extra).collect(), COUNT)
                    .counting(INTERLEAVED),
            );
        }
        counted(Rewrite::one(
            attrs(None).to_node(&name, vec![a, b, v], context.clone()),
            at,
            taken,
            COUNT,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::testing::Net;

    fn rule() -> Attention {
        Attention { precision: AttentionPrecision::F32 }
    }

    /// [1, 6, 4] tokens: q = x, k^T = Transpose(x), v = x.
    fn scaled_attention(extra_reader: bool) -> crate::graph::testing::Built {
        let mut net = Net::new(&[1, 6, 4]);
        let kt = net.node("Transpose", &["image"], &[("perm", vec![0, 2, 1])]);
        let e = net.node("MatMul", &["image", &kt], &[]);
        let s = net.f32_const("scale", &[], &[0.5]);
        let scaled = net.node("Mul", &[&e, &s], &[]);
        let p = net.node_with_ints("Softmax", &[&scaled], &[("axis", -1)]);
        let c = net.node("MatMul", &[&p, "image"], &[]);
        let out = if extra_reader { net.node("Add", &[&c, &e], &[]) } else { c };
        net.finish(&out)
    }

    #[test]
    fn a_scaled_softmax_attention_becomes_one_op() {
        let (model, report) = scaled_attention(false).run(&[&rule()]);
        assert_eq!((report.count(COUNT), report.count(INTERLEAVED)), (1, 0), "{report:?}");
        assert_eq!(Net::ops(&model), ["Transpose", "EdgeDepthAttention"]);
        let node = &model.graph.as_ref().unwrap().node[1];
        assert_eq!(AttentionAttrs::from_node(node).unwrap().scale, 0.5);
    }

    #[test]
    fn the_value_first_position_attention_becomes_one_op_between_transposes() {
        // DANet: energy = q @ k, attn = softmax(energy), out = v' @ attn^T with v' [1, 4, 6]
        let mut net = Net::new(&[1, 6, 4]);
        let kt = net.node("Transpose", &["image"], &[("perm", vec![0, 2, 1])]);
        let e = net.node("MatMul", &["image", &kt], &[]);
        let p = net.node_with_ints("Softmax", &[&e], &[("axis", -1)]);
        let pt = net.node("Transpose", &[&p], &[("perm", vec![0, 2, 1])]);
        let c = net.node("MatMul", &[&kt, &pt], &[]);
        let (model, report) = net.finish(&c).run(&[&rule()]);
        assert_eq!(report.count(COUNT), 1, "{report:?}");
        assert_eq!(Net::ops(&model), ["Transpose", "Transpose", "EdgeDepthAttention", "Transpose"]);
        let g = model.graph.as_ref().unwrap();
        assert_eq!(g.node[1].input[0], kt, "v' transposed");
        assert_eq!(g.node[2].input, ["image".to_string(), kt.clone(), g.node[1].output[0].clone()]);
        assert_eq!(g.node[3].output[0], c, "the context transposed back, under its name");
    }

    #[test]
    fn pairs_between_the_products_and_the_softmax_are_computed_in_f32() {
        // ONNX Runtime: the energy, the scaled energy and the probabilities each quantized
        let mut net = Net::new(&[1, 6, 4]);
        let kt = net.node("Transpose", &["image"], &[("perm", vec![0, 2, 1])]);
        let e = net.node("MatMul", &["image", &kt], &[]);
        let eq = net.quantized(&e);
        let s = net.f32_const("scale", &[], &[0.5]);
        let scaled = net.node("Mul", &[&eq, &s], &[]);
        let sq = net.quantized(&scaled);
        let p = net.node_with_ints("Softmax", &[&sq], &[("axis", -1)]);
        let pq = net.quantized(&p);
        let c = net.node("MatMul", &[&pq, "image"], &[]);
        let (model, _) = net
            .finish(&c)
            .run(&[&crate::graph::rules::quant_dequant::QuantDequant { only_wide: false }]);
        let (model, report) = crate::graph::testing::Built(model).run(&[&rule()]);
        assert_eq!((report.count(COUNT), report.count(super::super::ABSORBED)), (1, 3));
        assert_eq!(Net::ops(&model), ["Transpose", "EdgeDepthAttention"]);
    }

    #[test]
    fn an_energy_read_elsewhere_keeps_the_graph() {
        let (model, report) = scaled_attention(true).run(&[&rule()]);
        assert_eq!(report.count(COUNT), 0, "{report:?}");
        assert_eq!(Net::ops(&model), ["Transpose", "MatMul", "Mul", "Softmax", "MatMul", "Add"]);
    }

    #[test]
    fn head_splits_of_one_projection_are_read_in_place() {
        // x [1, 5, 12] holds q, k and v of 2 heads of 2 columns each.
        let mut net = Net::new(&[1, 5, 12]);
        let shape = net.i64_const("heads", &[1, 5, 2, 2]);
        let split = |net: &mut Net, start: i64, perm: Vec<i64>| {
            let (s, e, a) = (
                net.i64_const(&format!("s{start}"), &[start]),
                net.i64_const(&format!("e{start}"), &[start + 4]),
                net.i64_const(&format!("a{start}"), &[-1]),
            );
            let sl = net.node("Slice", &["image", &s, &e, &a], &[]);
            let r = net.node("Reshape", &[&sl, &shape], &[]);
            net.node("Transpose", &[&r], &[("perm", perm)])
        };
        let q = split(&mut net, 0, vec![0, 2, 1, 3]);
        let k = split(&mut net, 4, vec![0, 2, 3, 1]);
        let v = split(&mut net, 8, vec![0, 2, 1, 3]);
        let e = net.node("MatMul", &[&q, &k], &[]);
        let p = net.node_with_ints("Softmax", &[&e], &[("axis", -1)]);
        let c = net.node("MatMul", &[&p, &v], &[]);
        let back = net.node("Transpose", &[&c], &[("perm", vec![0, 2, 1, 3])]);
        let (model, report) = net.finish(&back).run(&[&rule()]);
        assert_eq!((report.count(COUNT), report.count(INTERLEAVED)), (1, 1), "{report:?}");
        assert_eq!(Net::ops(&model), ["EdgeDepthAttention"]);
        let heads = AttentionAttrs::from_node(&model.graph.as_ref().unwrap().node[0])
            .unwrap()
            .heads
            .unwrap();
        assert_eq!(heads, Heads { heads: 2, head_dim: 2, value_dim: 2, offsets: [0, 4, 8] });
    }
}
