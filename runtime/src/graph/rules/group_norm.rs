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
use crate::ops::GroupNormAttrs;

pub(crate) struct GroupNorm;

pub(crate) const COUNT: &str = "group norm";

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
    let to_groups_i = ix.producer_of(&inorm.input[0])?;
    let to_groups = &g.node[to_groups_i];
    if !is_op(to_groups, "Reshape") || ix.sole_reader(&inorm.input[0]) != Some(at) {
        return None;
    }
    let groups = match int64_values(ix.init.get(to_groups.input.get(1)?.as_str())?)?[..] {
        [_, g, _] if g > 0 => g as usize,
        _ => return None,
    };
    let (scale, bias) = (ix.floats(&inorm.input[1])?, ix.floats(&inorm.input[2])?);
    if scale.len() != groups
        || bias.len() != groups
        || scale.iter().any(|&s| s != 1.0)
        || bias.iter().any(|&b| b != 0.0)
    {
        return None;
    }
    let (back_i, back) = ix.sole_reader_of(&inorm.output[0], "Reshape")?;
    let shape = int64_values(ix.init.get(back.input.get(1)?.as_str())?)?;
    if shape.len() != 4 || shape.iter().any(|&d| d < 1) {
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
        let (name, values) = ix.other_constant(n, value)?;
        (values.len() == channels).then(|| (i, n.output[0].clone(), name))
    };
    let mul = affine(&back.output[0], "Mul");
    let scaled = mul.as_ref().map_or(back.output[0].clone(), |m| m.1.clone());
    let add = affine(&scaled, "Add");
    let shifted = add.as_ref().map_or(scaled.clone(), |a| a.1.clone());
    let mut initializers = vec![];
    let mut constant = |what: &str, value: f32| {
        let name = format!("{}.group_norm.{what}", inorm.name);
        let mut t = f32_tensor(vec![channels as i64], &vec![value; channels]);
        t.name = name.clone();
        initializers.push(t);
        name
    };
    let gamma = mul.as_ref().map_or_else(|| constant("unit_scale", 1.0), |m| m.2.clone());
    let beta = add.as_ref().map_or_else(|| constant("zero_shift", 0.0), |a| a.2.clone());
    let mut taken: Vec<usize> =
        add.iter().chain(&mul).map(|a| a.0).chain([back_i, at, to_groups_i]).collect();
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
                Rewrite::one(node, taken[0], taken, COUNT).with_initializers(inits)
            })
            .into()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::proto::float_values;
    use crate::graph::testing::Net;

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
