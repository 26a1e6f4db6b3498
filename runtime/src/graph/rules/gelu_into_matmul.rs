//! The exact GELU as exported, `Mul(Mul(x, Add(Erf(Div(x, sqrt 2)), 1)), 0.5)` (TorchScript) or
//! the opset-20 `Gelu` op without approximation (the dynamo exporter), on the output x of an
//! int8 matrix product that nothing else reads: GELU in that product's epilogue (a
//! transformer MLP's fc1 output goes straight to fc2's quantization).

use tract_onnx::pb::GraphProto;

use crate::graph::index::GraphIndex;
use crate::graph::proto::{attr_s, is_op};
use crate::graph::rewrite::{Claims, Outcome, Rewrite, Rule};
use crate::ops::{is_ours, Int8MatMulAttrs, INT8_MATMUL};

pub(crate) struct GeluIntoMatMul;

pub(crate) const COUNT: &str = "gelu into int8 matmul epilogue";

impl Rule for GeluIntoMatMul {
    fn name(&self) -> &'static str {
        "gelu_into_matmul"
    }

    fn apply(&self, g: &GraphProto, ix: &GraphIndex, at: usize, _: &Claims) -> Outcome {
        matched(g, ix, at).into()
    }
}

fn matched(g: &GraphProto, ix: &GraphIndex, at: usize) -> Option<Rewrite> {
    if is_op(&g.node[at], "Gelu") {
        return gelu_op(g, ix, at);
    }
    let erf = &g.node[at];
    if !is_op(erf, "Erf") {
        return None;
    }
    let div_i = ix.producer_of(&erf.input[0])?;
    let div = &g.node[div_i];
    let close = |v: Option<f32>, want: f32| v.is_some_and(|v| (v - want).abs() <= 1e-6 * want);
    if !is_op(div, "Div")
        || div.input.len() != 2
        || !close(ix.scalar(&div.input[1]), std::f32::consts::SQRT_2)
        || ix.sole_reader(&erf.input[0]) != Some(at)
    {
        return None;
    }
    let x = div.input[0].as_str();
    let mm_i = ix.producer_of(x)?;
    let mm = &g.node[mm_i];
    if !is_ours(mm, INT8_MATMUL) || Int8MatMulAttrs::has_gelu(mm) || ix.outputs.contains(&x) {
        return None;
    }
    let (add_i, add) = ix.sole_reader_of(&erf.output[0], "Add")?;
    let (_, one) = ix.other_constant(add, &erf.output[0])?;
    let (mul_i, mul) = ix.sole_reader_of(&add.output[0], "Mul")?;
    let (half_i, half) = ix.sole_reader_of(&mul.output[0], "Mul")?;
    let (_, halves) = ix.other_constant(half, &mul.output[0])?;
    let mul_reads_x = mul.input.len() == 2 && mul.input.iter().any(|i| i == x);
    // x feeds exactly the Div and the first Mul.
    let mut readers = ix.readers.get(x).cloned().unwrap_or_default();
    readers.sort_unstable();
    let mut expected = vec![div_i, mul_i];
    expected.sort_unstable();
    if one != [1.0] || halves != [0.5] || !mul_reads_x || readers != expected {
        return None;
    }
    // The product keeps its place (before its readers) and now writes the GELU's output.
    let node = Int8MatMulAttrs::fuse_gelu(mm, half.output[0].clone());
    Some(Rewrite::one(node, mm_i, vec![mm_i, div_i, at, add_i, mul_i, half_i], COUNT))
}

/// `Gelu(x)` (opset 20), exact unless `approximate = "tanh"`.
fn gelu_op(g: &GraphProto, ix: &GraphIndex, at: usize) -> Option<Rewrite> {
    let gelu = &g.node[at];
    if attr_s(gelu, "approximate").is_some_and(|a| a != b"none") || gelu.input.len() != 1 {
        return None;
    }
    let x = gelu.input[0].as_str();
    let mm_i = ix.producer_of(x)?;
    let mm = &g.node[mm_i];
    if !is_ours(mm, INT8_MATMUL)
        || Int8MatMulAttrs::has_gelu(mm)
        || ix.outputs.contains(&x)
        || ix.sole_reader(x) != Some(at)
    {
        return None;
    }
    let node = Int8MatMulAttrs::fuse_gelu(mm, gelu.output[0].clone());
    Some(Rewrite::one(node, mm_i, vec![mm_i, at], COUNT))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::proto::string_attr;
    use crate::graph::rules::int8_matmul::Int8MatMul;
    use crate::graph::testing::{Built, Net};

    /// An int8 product and its GELU; `tap` adds a second reader of the Erf's output.
    pub(crate) fn product_then_gelu(tap: bool) -> Built {
        let mut net = Net::new(&[1, 5, 16]);
        let x = net.quantized("image");
        let w = net.int8_weight("w", &[16, 8], 1);
        let y = net.node("MatMul", &[&x, &w], &[]);
        let (sqrt2, one, half) = (
            net.f32_const("sqrt2", &[], &[std::f32::consts::SQRT_2]),
            net.f32_const("one", &[], &[1.0]),
            net.f32_const("half", &[], &[0.5]),
        );
        let d = net.node("Div", &[&y, &sqrt2], &[]);
        let e = net.node("Erf", &[&d], &[]);
        let a = net.node("Add", &[&e, &one], &[]);
        let m = net.node("Mul", &[&y, &a], &[]);
        let out = net.node("Mul", &[&m, &half], &[]);
        let out = if tap { net.node("Add", &[&out, &e], &[]) } else { out };
        Built(net.finish(&out).run(&[&Int8MatMul]).0)
    }

    #[test]
    fn the_exported_gelu_goes_into_the_products_epilogue() {
        let (model, report) = product_then_gelu(false).run(&[&GeluIntoMatMul]);
        assert_eq!(report.count(COUNT), 1);
        assert_eq!(Net::ops(&model), ["EdgeDepthInt8MatMul"]);
        assert!(Int8MatMulAttrs::from_node(&model.graph.as_ref().unwrap().node[0]).unwrap().gelu);
    }

    #[test]
    fn the_opset_20_gelu_op_goes_into_the_epilogue_and_its_tanh_form_does_not() {
        for (approximate, fused) in [(None, true), (Some("none"), true), (Some("tanh"), false)] {
            let mut net = Net::new(&[1, 5, 16]);
            let x = net.quantized("image");
            let w = net.int8_weight("w", &[16, 8], 1);
            let y = net.node("MatMul", &[&x, &w], &[]);
            let out = match approximate {
                Some(a) => {
                    net.node_attrs("Gelu", &[&y], vec![string_attr("approximate", a.as_bytes())])
                }
                None => net.node("Gelu", &[&y], &[]),
            };
            let lowered = Built(net.finish(&out).run(&[&Int8MatMul]).0);
            let (model, report) = lowered.run(&[&GeluIntoMatMul]);
            assert_eq!(report.count(COUNT), fused as usize, "{approximate:?}");
            let want: &[&str] =
                if fused { &["EdgeDepthInt8MatMul"] } else { &["EdgeDepthInt8MatMul", "Gelu"] };
            assert_eq!(Net::ops(&model), want);
        }
    }

    #[test]
    fn an_erf_read_elsewhere_keeps_the_gelu() {
        let (model, report) = product_then_gelu(true).run(&[&GeluIntoMatMul]);
        assert_eq!(report.count(COUNT), 0);
        assert_eq!(Net::ops(&model).len(), 7);
    }
}
