//! `Reshape(DQ(Q(x)))` read by a product becomes `DQ(Q(Reshape(x)))`, so the product reads a
//! dequantized input as the int8 rules need. NNCF quantizes a ViT projection's input before
//! the exporter's flattening `Reshape -> Gemm`. A per-tensor quantization is elementwise and a
//! Reshape only moves elements, so the two orders give the same values.

use tract_onnx::pb::{GraphProto, NodeProto};

use super::qdq::activation;
use crate::graph::index::GraphIndex;
use crate::graph::proto::is_op;
use crate::graph::rewrite::{Claims, Outcome, Rewrite, Rule};

pub(crate) struct QdqBeforeReshape;

pub(crate) const COUNT: &str = "quantize-dequantize moved after a reshape";

impl Rule for QdqBeforeReshape {
    fn name(&self) -> &'static str {
        "qdq_before_reshape"
    }

    fn apply(&self, g: &GraphProto, ix: &GraphIndex, at: usize, _: &Claims) -> Outcome {
        let reshape = &g.node[at];
        if !is_op(reshape, "Reshape") || reshape.input.len() != 2 || reshape.output.len() != 1 {
            return Outcome::No;
        }
        let out = &reshape.output[0];
        let products = ix.readers.get(out.as_str()).is_some_and(|rs| {
            !rs.is_empty()
                && rs.iter().all(|&r| {
                    let n = ix.node(r);
                    (is_op(n, "MatMul") || is_op(n, "Gemm")) && n.input.first() == Some(out)
                })
        });
        if !products || ix.outputs.contains(&out.as_str()) {
            return Outcome::No;
        }
        let Some(dq_i) = ix.producer_of(&reshape.input[0]) else { return Outcome::No };
        let dq = &g.node[dq_i];
        if !is_op(dq, "DequantizeLinear") || ix.sole_reader(&reshape.input[0]) != Some(at) {
            return Outcome::No;
        }
        let Ok((x, _)) = activation(ix, &reshape.input[0]) else { return Outcome::No };
        let Some(q_i) = ix.producer_of(&dq.input[0]) else { return Outcome::No };
        let q = &g.node[q_i];
        // the codes feed only this pair (else the Q stays for its other readers, and moving
        // would quantize twice)
        if ix.sole_reader(&dq.input[0]) != Some(dq_i) {
            return Outcome::No;
        }
        let base = &reshape.name;
        let (flat, codes) = (format!("{base}.unquantized"), format!("{base}.codes"));
        let node = |op: &str, name: String, input: Vec<String>, output: &str, from: &NodeProto| {
            NodeProto {
                name,
                op_type: op.into(),
                input,
                output: vec![output.to_string()],
                attribute: from.attribute.clone(),
                ..Default::default()
            }
        };
        let mut q_inputs = q.input.clone();
        q_inputs[0] = flat.clone();
        let mut dq_inputs = dq.input.clone();
        dq_inputs[0] = codes.clone();
        Outcome::Rewrite(Rewrite {
            taken: vec![q_i, dq_i, at],
            placed: vec![
                (
                    at,
                    node(
                        "Reshape",
                        format!("{base}.first"),
                        vec![x, reshape.input[1].clone()],
                        &flat,
                        reshape,
                    ),
                ),
                (at, node("QuantizeLinear", format!("{}.moved", q.name), q_inputs, &codes, q)),
                (at, node("DequantizeLinear", format!("{}.moved", dq.name), dq_inputs, out, dq)),
            ],
            counts: vec![COUNT],
            initializers: vec![],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::rules::int8_matmul::Int8MatMul;
    use crate::graph::testing::{Built, Net};

    #[test]
    fn a_pair_before_a_flattening_reshape_moves_after_it_and_the_product_lowers() {
        let mut net = Net::new(&[1, 5, 16]);
        let x = net.quantized("image");
        let shape = net.i64_const("flat", &[-1, 16]);
        let flat = net.node("Reshape", &[&x, &shape], &[]);
        let w = net.int8_weight("w", &[16, 8], 1);
        let y = net.node("MatMul", &[&flat, &w], &[]);
        let (model, report) = net.finish(&y).run(&[&QdqBeforeReshape]);
        assert_eq!(report.count(COUNT), 1, "{report:?}");
        let ops = Net::ops(&model);
        assert_eq!(&ops[..3], ["Reshape", "QuantizeLinear", "DequantizeLinear"], "{ops:?}");
        let (model, report) = Built(model).run(&[&Int8MatMul]);
        assert_eq!(report.count(crate::graph::rules::int8_matmul::COUNT), 1, "{report:?}");
        assert_eq!(Net::ops(&model), ["Reshape", "EdgeDepthInt8MatMul"]);
    }
}
