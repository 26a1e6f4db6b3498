//! `Conv(DQ(Q(x)), DQ(W_int8)[, bias]) [-> Relu]` to `EdgeDepthInt8Conv` on x: the activation
//! quantized once by the kernel, the product in integers, the Relu in the epilogue.

use edge_depth_kernels::conv::wide_max_products;
use tract_onnx::pb::GraphProto;

use super::qdq::{activation, reads_dequantized, weight};
use crate::graph::index::GraphIndex;
use crate::graph::proto::{attr_i, attr_ints, explicit_pads, is_op};
use crate::graph::rewrite::{Claims, Outcome, Rewrite, Rule};
use crate::ops::Int8ConvAttrs;

/// Every convolution, those with 16-bit activations included (x86's word kernel, NEON's two
/// byte planes, or the reference) while their i32 sums cannot overflow.
pub(crate) struct Int8Conv;

/// The rule (kept under the name its tests and neighbours use).
pub(crate) const ALL: Int8Conv = Int8Conv;

pub(crate) const COUNT: &str = "int8 conv";
pub(crate) const RELU: &str = "relu into int8 conv epilogue";
pub(crate) const WIDE_WEIGHTS: &str = "int8 conv with 16-bit weights";
/// Convolutions and matrix products whose int8 weights are all within +-32.
pub(crate) const SIX_BIT_WEIGHTS: &str = "int8 product with 6-bit weights";

impl Rule for Int8Conv {
    fn name(&self) -> &'static str {
        "int8_conv"
    }

    fn apply(&self, g: &GraphProto, ix: &GraphIndex, at: usize, _: &Claims) -> Outcome {
        let n = &g.node[at];
        if !is_op(n, "Conv") || !reads_dequantized(ix, n) {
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
    let mut w = weight(ix, n.input.get(1).ok_or("no weight")?, 0)?;
    if w.dims.len() != 4 {
        return Err("not a 2-D convolution".into());
    }
    if attr_i(n, "group").unwrap_or(1) != 1 {
        return Err("grouped convolution".into());
    }
    if !explicit_pads(n) {
        return Err("auto_pad".into());
    }
    if let Some(b) = n.input.get(2).filter(|s| !s.is_empty()) {
        let v = ix.floats(b).ok_or("bias is not a float constant")?;
        if v.len() != w.dims[0] {
            return Err("bias length does not match the output channels".into());
        }
        w.bias = Some(v);
    }
    let products = w.dims[1] * w.dims[2] * w.dims[3];
    if act.bits == 16 && products > wide_max_products(act.zero_point) {
        // Left as a quantize-dequantize pair before a float convolution.
        return Err(format!(
            "16-bit activations with {products} products per output (the i32 sum holds {})",
            wide_max_products(act.zero_point)
        ));
    }
    let get = |name: &str, default: Vec<i64>| attr_ints(n, name).unwrap_or(default);
    let (kh, kw) = (w.dims[2] as i64, w.dims[3] as i64);
    let (kernel, strides, dilations, pads) = (
        get("kernel_shape", vec![kh, kw]),
        get("strides", vec![1, 1]),
        get("dilations", vec![1, 1]),
        get("pads", vec![0; 4]),
    );
    if kernel != [kh, kw] || strides.len() != 2 || dilations.len() != 2 || pads.len() != 4 {
        return Err("unsupported kernel_shape / strides / dilations / pads".into());
    }
    if strides.iter().chain(&dilations).any(|&v| v < 1) || pads.iter().any(|&p| p < 0) {
        return Err("negative or zero stride, dilation or pad".into());
    }
    let u = |v: &[i64]| v.iter().map(|&d| d as usize).collect::<Vec<_>>();
    let (s, d, p) = (u(&strides), u(&dilations), u(&pads));
    // A Relu that is the convolution's only reader becomes a max(0) in the epilogue.
    let relu = ix.sole_reader_of(&n.output[0], "Relu");
    let output = relu.map_or(n.output[0].clone(), |(_, r)| r.output[0].clone());
    let attrs = Int8ConvAttrs {
        act,
        weight: w,
        strides: [s[0], s[1]],
        dilations: [d[0], d[1]],
        pads: [p[0], p[1], p[2], p[3]],
        relu: relu.is_some(),
        input_relu: false,
        input_resize: None,
    };
    let (wide, six_bit) = (attrs.weight.codes.is_wide(), attrs.weight.codes.is_six_bit());
    let node = attrs.to_node(&n.name, x, output);
    let rewrite = match relu {
        // At the Relu's place: after everything the conv reads.
        Some((ri, _)) => Rewrite::one(node, ri, vec![at, ri], COUNT).counting(RELU),
        None => Rewrite::one(node, at, vec![at], COUNT),
    };
    let rewrite = if six_bit { rewrite.counting(SIX_BIT_WEIGHTS) } else { rewrite };
    Ok(if wide { rewrite.counting(WIDE_WEIGHTS) } else { rewrite })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::testing::Net;

    #[test]
    fn a_qdq_conv_with_its_relu_becomes_one_int8_conv() {
        let mut net = Net::new(&[1, 3, 8, 8]);
        let x = net.quantized("image");
        let w = net.int8_weight("w", &[4, 3, 3, 3], 0);
        let y = net.node("Conv", &[&x, &w], &[("pads", vec![1, 1, 1, 1])]);
        let r = net.node("Relu", &[&y], &[]);
        let (model, report) = net.finish(&r).run(&[&ALL]);
        assert_eq!((report.count(COUNT), report.count(RELU)), (1, 1), "{report:?}");
        assert_eq!(Net::ops(&model), ["EdgeDepthInt8Conv"], "the Q/DQ nodes and the Relu are gone");
    }

    #[test]
    fn a_relu_with_a_second_reader_stays_and_a_grouped_conv_is_refused() {
        let mut net = Net::new(&[1, 4, 8, 8]);
        let x = net.quantized("image");
        let w = net.int8_weight("w", &[4, 4, 1, 1], 0);
        let y = net.node("Conv", &[&x, &w], &[]);
        let r = net.node("Relu", &[&y], &[]);
        let z = net.node("Add", &[&r, &y], &[]);
        let (model, report) = net.finish(&z).run(&[&ALL]);
        assert_eq!((report.count(COUNT), report.count(RELU)), (1, 0), "{report:?}");
        assert_eq!(Net::ops(&model), ["EdgeDepthInt8Conv", "Relu", "Add"]);

        let mut net = Net::new(&[1, 4, 8, 8]);
        let x = net.quantized("image");
        let w = net.int8_weight("w", &[4, 2, 1, 1], 0);
        let y = net.node_with_ints("Conv", &[&x, &w], &[("group", 2)]);
        let (_, report) = net.finish(&y).run(&[&ALL]);
        assert_eq!(report.count(COUNT), 0);
        assert!(report.refused.iter().any(|(_, why)| why.contains("grouped")), "{report:?}");
    }

    #[test]
    fn a_16_bit_conv_lowers_while_its_sum_fits_i32_and_stays_a_pair_past_that() {
        use crate::graph::rules::quant_dequant::{self, QuantDequant};
        let mut net = Net::new(&[1, 56, 8, 8]);
        let x = net.quantized16("image");
        let w = net.int8_weight("w", &[4, 56, 3, 3], 0); // 504 products per output
        let y = net.node("Conv", &[&x, &w], &[("pads", vec![1, 1, 1, 1])]);
        let (model, report) = net.finish(&y).run(&[&ALL]);
        assert_eq!(report.count(COUNT), 1, "{report:?}");
        let g = model.graph.unwrap();
        assert_eq!(g.node.len(), 1);
        assert!(g.node[0].attribute.iter().any(|a| a.name == "x_bits" && a.i == 16));

        let mut net = Net::new(&[1, 57, 8, 8]);
        let x = net.quantized16("image");
        let w = net.int8_weight("w", &[4, 57, 3, 3], 0); // 513
        let y = net.node("Conv", &[&x, &w], &[("pads", vec![1, 1, 1, 1])]);
        let rules: [&dyn Rule; 2] = [&ALL, &QuantDequant { only_wide: true }];
        let (model, report) = net.finish(&y).run(&rules);
        assert_eq!((report.count(COUNT), report.count(quant_dequant::COUNT)), (0, 1));
        assert!(report.refused.iter().any(|(_, why)| why.contains("16-bit")), "{report:?}");
        assert_eq!(Net::ops(&model), ["EdgeDepthQuantDequant", "DequantizeLinear", "Conv"]);
    }

    /// ONNX Runtime's `QInt16` weights: a Conv takes them (two int8 planes on the kernels); where
    /// no integer rule does (a grouped Conv, a MatMul) they become float constants after the
    /// int8 stage, so that tract, which reads no 16-bit codes, runs the float op.
    #[test]
    fn sixteen_bit_weights_lower_in_a_conv_and_are_dequantized_where_refused() {
        use crate::graph::pipeline::lower_int8;
        use crate::ops::{Int8ConvAttrs, WeightCodes};
        let mut net = Net::new(&[1, 4, 8, 8]);
        let x = net.quantized("image");
        let w = net.int16_weight("w", &[6, 4, 3, 3], 0);
        let y = net.node("Conv", &[&x, &w], &[("pads", vec![1, 1, 1, 1])]);
        let z = net.quantized(&y);
        let grouped = net.int16_weight("g", &[6, 3, 1, 1], 0);
        let out = net.node_with_ints("Conv", &[&z, &grouped], &[("group", 2)]);
        let built = net.finish(&out);
        let (model, report) = lower_int8(std::borrow::Cow::Borrowed(&built.0)).unwrap();
        assert_eq!((report.convs, report.wide_weight_convs), (1, 1), "{report:?}");
        assert!(report.left_to_tract.iter().any(|(_, why)| why.contains("grouped")), "{report:?}");
        assert_eq!(Net::ops(&model), ["EdgeDepthInt8Conv", "EdgeDepthQuantDequant", "Conv"]);
        let g = model.graph.unwrap();
        let attrs = Int8ConvAttrs::from_node(&g.node[0]).unwrap();
        assert!(
            matches!(&attrs.weight.codes, WeightCodes::Int16(v) if v.iter().any(|&c| c > 32639))
        );
        let grouped_weight = g.initializer.iter().find(|t| t.name == g.node[2].input[1]).unwrap();
        assert_eq!(grouped_weight.data_type, tract_onnx::pb::tensor_proto::DataType::Float as i32);

        let mut net = Net::new(&[1, 5, 8]);
        let x = net.quantized("image");
        let w = net.int16_weight("w", &[8, 3], 1);
        let y = net.node("MatMul", &[&x, &w], &[]);
        let built = net.finish(&y);
        let (model, report) = lower_int8(std::borrow::Cow::Borrowed(&built.0)).unwrap();
        assert_eq!((report.matmuls, report.dequantized_constants), (0, 1), "{report:?}");
        assert_eq!(Net::ops(&model), ["EdgeDepthQuantDequant", "MatMul"]);
    }
}
