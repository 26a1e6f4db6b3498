//! `MatMul(DQ(Q(x)), DQ(W_int8)) [-> Add(bias)]` to `EdgeDepthInt8MatMul` on x, the bias in
//! the epilogue when the Add of a constant vector is the product's only reader.

use tract_onnx::pb::GraphProto;

use super::qdq::{activation, reads_dequantized, weight};
use crate::graph::index::GraphIndex;
use crate::graph::proto::is_op;
use crate::graph::rewrite::{Claims, Outcome, Rewrite, Rule};
use crate::ops::Int8MatMulAttrs;

pub(crate) struct Int8MatMul;

pub(crate) const COUNT: &str = "int8 matmul";
pub(crate) const BIAS: &str = "bias into int8 matmul epilogue";

impl Rule for Int8MatMul {
    fn name(&self) -> &'static str {
        "int8_matmul"
    }

    fn apply(&self, g: &GraphProto, ix: &GraphIndex, at: usize, _: &Claims) -> Outcome {
        let n = &g.node[at];
        if !is_op(n, "MatMul") || !reads_dequantized(ix, n) {
            return Outcome::No;
        }
        match lower(g, ix, at) {
            Ok(rw) => Outcome::Rewrite(rw),
            Err(why) => Outcome::Refused(why),
        }
    }
}

fn lower(g: &GraphProto, ix: &GraphIndex, at: usize) -> Result<Rewrite, String> {
    let n = &g.node[at];
    let (x, act) = activation(ix, &n.input[0])?;
    if act.bits != 8 {
        return Err(format!("{}-bit activations (the int8 products take 8)", act.bits));
    }
    let mut w = weight(ix, n.input.get(1).ok_or("no weight")?, 1)?;
    if w.codes.is_wide() {
        return Err("16-bit weights (the int8 products take 8; convolutions take 16)".into());
    }
    if w.dims.len() != 2 {
        return Err("weight is not a matrix".into());
    }
    let cols = w.dims[1];
    // `+ bias` when the product's only reader is an Add of a constant [.., 1, cols] vector.
    let bias = ix.sole_reader_of(&n.output[0], "Add").and_then(|(ai, add)| {
        let (name, b) = ix.other_constant(add, &n.output[0])?;
        let t = ix.init.get(name.as_str())?;
        (b.len() == cols && t.dims.iter().rev().skip(1).all(|&d| d == 1))
            .then(|| (ai, add.output[0].clone(), b))
    });
    let output = bias.as_ref().map_or(n.output[0].clone(), |(_, o, _)| o.clone());
    let add_at = bias.as_ref().map(|(ai, _, _)| *ai);
    w.bias = bias.map(|(_, _, b)| b);
    let six_bit = w.codes.is_six_bit();
    let attrs = Int8MatMulAttrs { act, weight: w, gelu: false, residual: false, input_norm: None };
    let node = attrs.to_node(&n.name, vec![x], output);
    let rewrite = match add_at {
        Some(ai) => Rewrite::one(node, ai, vec![at, ai], COUNT).counting(BIAS),
        None => Rewrite::one(node, at, vec![at], COUNT),
    };
    Ok(if six_bit { rewrite.counting(super::int8_conv::SIX_BIT_WEIGHTS) } else { rewrite })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::testing::Net;

    #[test]
    fn a_qdq_matmul_and_its_bias_become_one_int8_product() {
        let mut net = Net::new(&[1, 5, 16]);
        let x = net.quantized("image");
        let w = net.int8_weight("w", &[16, 8], 1);
        let b = net.f32_const("b", &[8], &[0.5; 8]);
        let y = net.node("MatMul", &[&x, &w], &[]);
        let z = net.node("Add", &[&y, &b], &[]);
        let (model, report) = net.finish(&z).run(&[&Int8MatMul]);
        assert_eq!((report.count(COUNT), report.count(BIAS)), (1, 1), "{report:?}");
        assert_eq!(Net::ops(&model), ["EdgeDepthInt8MatMul"]);
    }

    #[test]
    fn a_bias_add_with_a_second_reader_stays_and_a_per_row_weight_scale_is_refused() {
        let mut net = Net::new(&[1, 5, 16]);
        let x = net.quantized("image");
        let w = net.int8_weight("w", &[16, 8], 1);
        let b = net.f32_const("b", &[8], &[0.5; 8]);
        let y = net.node("MatMul", &[&x, &w], &[]);
        let z = net.node("Add", &[&y, &b], &[]);
        let both = net.node("Mul", &[&z, &y], &[]);
        let (model, report) = net.finish(&both).run(&[&Int8MatMul]);
        assert_eq!((report.count(COUNT), report.count(BIAS)), (1, 0), "{report:?}");
        assert_eq!(Net::ops(&model), ["EdgeDepthInt8MatMul", "Add", "Mul"]);

        let mut net = Net::new(&[1, 5, 16]);
        let x = net.quantized("image");
        let w = net.int8_weight("w", &[16, 8], 0);
        let y = net.node("MatMul", &[&x, &w], &[]);
        let (_, report) = net.finish(&y).run(&[&Int8MatMul]);
        assert_eq!(report.count(COUNT), 0);
        assert!(report.refused.iter().any(|(_, why)| why.contains("axis 0")), "{report:?}");
    }
}
