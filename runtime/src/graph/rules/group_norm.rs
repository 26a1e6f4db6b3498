//! GroupNorm as exported, Reshape [n, G, -1] -> InstanceNormalization (identity affine) ->
//! Reshape [n, C, H, W] -> Mul gamma -> Add beta [-> Add residual] [-> Relu], found from its
//! InstanceNormalization, to `EdgeDepthGroupNorm`: one statistics pass and one output pass
//! instead of six passes over a tensor that does not fit in L2. Two norms meeting in one
//! residual Add (a ResNet downsample block): the first takes the Add, the second is fused
//! without it.

use tract_onnx::pb::{GraphProto, NodeProto, TensorProto};

use crate::graph::index::GraphIndex;
use crate::graph::proto::{attr_f, f32_tensor, int64_values, is_op};
use crate::graph::rewrite::{Claims, Outcome, Rewrite, Rule};
use crate::ops::{is_ours, GroupNormAttrs};

pub(crate) struct GroupNorm;

pub(crate) const COUNT: &str = "group norm";
pub(crate) use super::ABSORBED;

/// The fused node and the nodes it takes, the last one first (the fused node's place).
fn matched(
    g: &GraphProto,
    ix: &GraphIndex,
    at: usize,
    with_residual: bool,
) -> Option<(NodeProto, Vec<usize>, Vec<TensorProto>)> {
    let inorm = &g.node[at];
    if !is_op(inorm, "InstanceNormalization") || inorm.input.len() != 3 {
        return None;
    }
    // A peer tool's Q/DQ pairs inside the chain (ONNX Runtime quantizes every op's output)
    // are passed over and taken: the fused op computes the norm in f32 without them.
    let (grouped, mut absorbed) = ix.before_quant_dequants(&inorm.input[0]);
    let to_groups_i = ix.producer_of(&grouped)?;
    let to_groups = &g.node[to_groups_i];
    if !is_op(to_groups, "Reshape")
        || ix.sole_reader(&grouped) != Some(absorbed.last().copied().unwrap_or(at))
    {
        return None;
    }
    let groups = match int64_values(ix.init.get(to_groups.input.get(1)?.as_str())?)?[..] {
        [_, g, _] if g > 0 => g as usize,
        _ => return None,
    };
    let (scale, bias) = (ix.floats(&inorm.input[1])?, ix.floats(&inorm.input[2])?);
    if scale.len() != groups || bias.len() != groups {
        return None;
    }
    let (normalized, passed) = ix.past_quant_dequants(&inorm.output[0]);
    absorbed.extend(passed);
    let (back_i, back) = ix.sole_reader_of(&normalized, "Reshape")?;
    let shape = int64_values(ix.init.get(back.input.get(1)?.as_str())?)?;
    // the batch may be given as -1 or 0 (onnxsim writes [-1, C, H, W]): the op reads the
    // shape from its input, only the channels matter here
    if shape.len() != 4 || shape[0] < -1 || shape[1..].iter().any(|&d| d < 1) {
        return None;
    }
    let channels = shape[1] as usize;
    if !channels.is_multiple_of(groups) {
        return None;
    }
    // The affine Mul and Add; an export of an untrained norm may have dropped either (a scale
    // of ones, a shift of zeros), and then the fused op gets that constant.
    let affine = |value: &str, op: &str| {
        let (i, n) = ix.sole_reader_of(value, op)?;
        let (_, values) = ix.other_constant(n, value)?;
        (values.len() == channels).then(|| (i, n.output[0].clone(), values))
    };
    let (reshaped, passed) = ix.past_quant_dequants(&back.output[0]);
    let mul = affine(&reshaped, "Mul");
    let (scaled, passed_mul) = match &mul {
        Some(m) => {
            absorbed.extend(passed);
            ix.past_quant_dequants(&m.1)
        }
        None => (back.output[0].clone(), vec![]),
    };
    let add = affine(&scaled, "Add");
    if add.is_some() {
        absorbed.extend(passed_mul);
    }
    let shifted = match (&add, &mul) {
        (Some(a), _) => a.1.clone(),
        (None, Some(m)) => m.1.clone(),
        (None, None) => back.output[0].clone(),
    };
    // y = gamma_c (s_g xhat + b_g) + beta_c: the InstanceNorm's own affine (ones and zeros as
    // exported; not quite when a peer tool rounded it) goes into the per-channel constants
    let per_group = channels / groups;
    let gamma: Vec<f32> = (0..channels)
        .map(|c| mul.as_ref().map_or(1.0, |m| m.2[c]) * scale[c / per_group])
        .collect();
    let beta: Vec<f32> = (0..channels)
        .map(|c| {
            mul.as_ref().map_or(1.0, |m| m.2[c]) * bias[c / per_group]
                + add.as_ref().map_or(0.0, |a| a.2[c])
        })
        .collect();
    let mut initializers = vec![];
    let mut constant = |what: &str, values: Vec<f32>| {
        let name = format!("{}.group_norm.{what}", inorm.name);
        let mut t = f32_tensor(vec![channels as i64], &values);
        t.name = name.clone();
        initializers.push(t);
        name
    };
    let (gamma, beta) = (constant("scale", gamma), constant("shift", beta));
    let mut taken: Vec<usize> = add
        .iter()
        .map(|a| a.0)
        .chain(mul.iter().map(|m| m.0))
        .chain([back_i, at, to_groups_i])
        .chain(absorbed.iter().copied())
        .collect();
    // A residual added next (a ResNet block's norm3(conv3) + shortcut): the other operand of an
    // Add that is not a constant; it is defined before that Add, so before the fused node.
    let mut tail = shifted;
    let mut residual = None;
    if let Some((res_i, res)) = ix.sole_reader_of(&tail, "Add").filter(|_| with_residual) {
        let other =
            if res.input.first() == Some(&tail) { res.input.get(1) } else { res.input.first() };
        if let Some(other) = other.filter(|o| {
            res.input.len() == 2
                && !o.is_empty()
                && !ix.init.contains_key(o.as_str())
                && o.as_str() != tail
        }) {
            residual = Some(other.clone());
            taken.insert(0, res_i);
            tail = res.output[0].clone();
        }
    }
    let relu = ix.sole_reader_of(&tail, "Relu");
    let output = match relu {
        Some((relu_i, r)) => {
            taken.insert(0, relu_i);
            r.output[0].clone()
        }
        None => tail,
    };
    let attrs = GroupNormAttrs {
        groups,
        epsilon: attr_f(inorm, "epsilon").unwrap_or(1e-5),
        relu: relu.is_some(),
    };
    let inputs = [to_groups.input[0].clone(), gamma, beta].into_iter().chain(residual).collect();
    Some((
        attrs.to_node(&format!("{}.group_norm", inorm.name), inputs, output),
        taken,
        initializers,
    ))
}

impl Rule for GroupNorm {
    fn name(&self) -> &'static str {
        "group_norm"
    }

    fn apply(&self, g: &GraphProto, ix: &GraphIndex, at: usize, claims: &Claims) -> Outcome {
        let found = match matched(g, ix, at, true) {
            Some((node, taken, inits)) if claims.free(&taken) => Some((node, taken, inits)),
            Some(_) => matched(g, ix, at, false).filter(|(_, taken, _)| claims.free(taken)),
            None => None,
        };
        found
            .map(|(node, taken, inits)| {
                let absorbed = taken
                    .iter()
                    .filter(|&&i| is_ours(&g.node[i], crate::ops::QUANT_DEQUANT))
                    .count();
                // the fused node goes where the last node it takes was
                let place = taken.iter().copied().max().unwrap_or(at);
                let mut rw = Rewrite::one(node, place, taken, COUNT).with_initializers(inits);
                rw.counts.extend(std::iter::repeat_n(ABSORBED, absorbed));
                rw
            })
            .into()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::proto::float_values;
    use crate::graph::rules::quant_dequant::QuantDequant;
    use crate::graph::testing::{Built, Net};

    /// GroupNorm (2 groups of 2 channels) as exported on `x`: the Mul gamma's and the Add
    /// beta's outputs.
    fn exported_group_norm(net: &mut Net, x: &str, k: usize) -> (String, String) {
        let to_groups = net.i64_const(&format!("g{k}"), &[1, 2, -1]);
        let back = net.i64_const(&format!("b{k}"), &[1, 4, 3, 3]);
        let (ones, zeros) = (
            net.f32_const(&format!("one{k}"), &[2], &[1.0; 2]),
            net.f32_const(&format!("zero{k}"), &[2], &[0.0; 2]),
        );
        let (gamma, beta) = (
            net.f32_const(&format!("gamma{k}"), &[1, 4, 1, 1], &[0.5; 4]),
            net.f32_const(&format!("beta{k}"), &[1, 4, 1, 1], &[0.1; 4]),
        );
        let r = net.node("Reshape", &[x, &to_groups], &[]);
        let n = net.node("InstanceNormalization", &[&r, &ones, &zeros], &[]);
        let b = net.node("Reshape", &[&n, &back], &[]);
        let m = net.node("Mul", &[&b, &gamma], &[]);
        let a = net.node("Add", &[&m, &beta], &[]);
        (m, a)
    }

    #[test]
    fn the_exported_group_norm_with_residual_and_relu_becomes_one_op() {
        let mut net = Net::new(&[1, 4, 3, 3]);
        let (_, y) = exported_group_norm(&mut net, "image", 0);
        let s = net.node("Add", &[&y, "image"], &[]);
        let r = net.node("Relu", &[&s], &[]);
        let (model, report) = net.finish(&r).run(&[&GroupNorm]);
        assert_eq!(report.count(COUNT), 1);
        assert_eq!(Net::ops(&model), ["EdgeDepthGroupNorm"]);
        let node = &model.graph.as_ref().unwrap().node[0];
        assert_eq!(node.input.len(), 4, "x, gamma, beta, residual");
        assert_eq!(
            GroupNormAttrs::from_node(node).unwrap(),
            GroupNormAttrs { groups: 2, epsilon: 1e-5, relu: true }
        );
    }

    #[test]
    fn a_norm_exported_without_its_affine_ops_gets_unit_scale_and_zero_shift() {
        // onnxsim drops a Mul by ones and an Add of zeros: Reshape -> InstanceNorm -> Reshape
        let mut net = Net::new(&[1, 4, 3, 3]);
        let to_groups = net.i64_const("g", &[1, 2, -1]);
        let back = net.i64_const("b", &[1, 4, 3, 3]);
        let ones = net.f32_const("one", &[2], &[1.0; 2]);
        let zeros = net.f32_const("zero", &[2], &[0.0; 2]);
        let r = net.node("Reshape", &["image", &to_groups], &[]);
        let n = net.node("InstanceNormalization", &[&r, &ones, &zeros], &[]);
        let b = net.node("Reshape", &[&n, &back], &[]);
        let relu = net.node("Relu", &[&b], &[]);
        let (model, report) = net.finish(&relu).run(&[&GroupNorm]);
        assert_eq!(report.count(COUNT), 1, "{report:?}");
        assert_eq!(Net::ops(&model), ["EdgeDepthGroupNorm"]);
        let g = model.graph.as_ref().unwrap();
        let values = |name: &str| {
            float_values(g.initializer.iter().find(|i| i.name == name).expect("initializer"))
        };
        assert_eq!(values(&g.node[0].input[1]), Some(vec![1.0; 4]));
        assert_eq!(values(&g.node[0].input[2]), Some(vec![0.0; 4]));
    }

    #[test]
    fn pairs_inside_the_chain_are_computed_in_f32_by_the_fused_op() {
        // ONNX Runtime's quantize_static: a pair after every op of the exported chain
        let mut net = Net::new(&[1, 4, 3, 3]);
        let to_groups = net.i64_const("g", &[1, 2, -1]);
        let back = net.i64_const("b", &[1, 4, 3, 3]);
        let scale = net.f32_const("s", &[2], &[0.99, 1.01]);
        let bias = net.f32_const("z", &[2], &[0.0, 0.02]);
        let gamma = net.f32_const("gamma", &[1, 4, 1, 1], &[0.5, 1.0, 2.0, -1.0]);
        let beta = net.f32_const("beta", &[1, 4, 1, 1], &[0.1; 4]);
        let r = net.node("Reshape", &["image", &to_groups], &[]);
        let rq = net.quantized(&r);
        let n = net.node("InstanceNormalization", &[&rq, &scale, &bias], &[]);
        let nq = net.quantized(&n);
        let b = net.node("Reshape", &[&nq, &back], &[]);
        let bq = net.quantized(&b);
        let m = net.node("Mul", &[&bq, &gamma], &[]);
        let mq = net.quantized(&m);
        let a = net.node("Add", &[&mq, &beta], &[]);
        // the norm's output quantization (what the next layer reads) stays
        let aq = net.quantized(&a);
        let (model, _) = net.finish(&aq).run(&[&QuantDequant { only_wide: false }]);
        let (model, report) = Built(model).run(&[&GroupNorm]);
        assert_eq!((report.count(COUNT), report.count(ABSORBED)), (1, 4), "{report:?}");
        assert_eq!(Net::ops(&model), ["EdgeDepthGroupNorm", "EdgeDepthQuantDequant"]);
        // the InstanceNorm's own affine went into the per-channel constants
        let g = model.graph.as_ref().unwrap();
        let values = |name: &str| {
            float_values(g.initializer.iter().find(|i| i.name == name).expect("initializer"))
                .unwrap()
        };
        let close =
            |got: Vec<f32>, want: [f32; 4]| got.iter().zip(want).all(|(g, w)| (g - w).abs() < 1e-6);
        assert!(close(values(&g.node[0].input[1]), [0.495, 0.99, 2.02, -1.01]));
        assert!(close(values(&g.node[0].input[2]), [0.1, 0.1, 0.14, 0.08]));
    }

    #[test]
    fn two_norms_meeting_in_one_add_and_a_mul_read_twice() {
        let mut net = Net::new(&[1, 4, 3, 3]);
        let (_, a) = exported_group_norm(&mut net, "image", 0);
        let (_, b) = exported_group_norm(&mut net, "image", 1);
        let s = net.node("Add", &[&a, &b], &[]);
        let (model, report) = net.finish(&s).run(&[&GroupNorm]);
        assert_eq!(report.count(COUNT), 2, "the first takes the Add, the second goes without");
        assert_eq!(Net::ops(&model), ["EdgeDepthGroupNorm", "EdgeDepthGroupNorm"]);

        let mut net = Net::new(&[1, 4, 3, 3]);
        let (m, a) = exported_group_norm(&mut net, "image", 0);
        let s = net.node("Add", &[&a, &m], &[]);
        let (model, report) = net.finish(&s).run(&[&GroupNorm]);
        // the Mul's output has a second reader: the norm is fused up to the Mul, whose value
        // both Adds still read
        assert_eq!(report.count(COUNT), 1, "{report:?}");
        assert_eq!(Net::ops(&model), ["EdgeDepthGroupNorm", "Add", "Add"]);
        assert_eq!(model.graph.as_ref().unwrap().node[0].output[0], m);
    }
}
