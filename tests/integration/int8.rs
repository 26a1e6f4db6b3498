//! Integer execution of QDQ models: every quantized layer of a calibrated MonoFormer runs on the
//! int8 kernels and agrees with tract's float execution of the same file; a hand-written QDQ
//! graph covers the pattern variants (uint8 / int8 activations with zero points, stride 2,
//! asymmetric pads, conv bias, MatMul + bias Add) and the cases that must stay float.

use std::path::Path;

use edge_depth_calibration::Method;
use edge_depth_runtime::quantized::Int8Path;
use edge_depth_runtime::session::{Session, SessionOptions};
use prost::Message;
use tract_onnx::pb::{
    attribute_proto::AttributeType, tensor_proto::DataType, tensor_shape_proto, type_proto,
    AttributeProto, GraphProto, ModelProto, NodeProto, OperatorSetIdProto, TensorProto,
    TensorShapeProto, TypeProto, ValueInfoProto,
};

use crate::calibration::{abs_rel, calibrate_to, calibration_folder, run_with, tiny_model};

fn max_rel(reference: &[f32], other: &[f32]) -> f64 {
    let scale = reference.iter().map(|v| v.abs()).fold(0f32, f32::max).max(1e-6) as f64;
    reference.iter().zip(other).map(|(&r, &o)| (r - o).abs() as f64 / scale).fold(0.0, f64::max)
}

#[test]
fn every_quantized_layer_of_a_calibrated_model_runs_on_the_integer_kernels() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let images = calibration_folder(dir.path());
    let out = dir.path().join("tiny.int8.onnx");
    let c = calibrate_to(&model, &images, &out, Method::Percentile);
    let session =
        Session::load(&out, &SessionOptions { int8: Int8Path::Integer, ..Default::default() })
            .unwrap();
    let r = &session.int8;
    assert_eq!(
        session.int8_isa,
        Some(edge_depth_runtime::quantized::Isa::select().unwrap()),
        "the family this run asked for"
    );
    // The 16-bit convolutions at the two ends lower too (x86's word kernel, NEON's byte planes).
    let wide: usize = c.manifest.wide_activations.iter().map(|w| w.nodes.len()).sum();
    assert_eq!(wide, 4, "{:?}", c.manifest.wide_activations);
    assert_eq!(
        r.lowered(),
        c.manifest.quantized_nodes.len(),
        "every calibrated node lowered: {r:?}"
    );
    assert!(r.convs > 0 && r.matmuls > 0 && r.fused_bias_adds > 0, "{r:?}");
    assert!(r.left_to_tract.is_empty(), "{:?}", r.left_to_tract);
    let kernels = session.kernels();
    let a16: usize = kernels.iter().filter(|k| k.kernel.contains("_a16")).map(|k| k.nodes).sum();
    assert_eq!(a16, wide, "{kernels:?}");
    assert!(kernels.iter().any(|k| k.op == "EdgeDepthInt8Conv"), "{kernels:?}");
    assert!(kernels.iter().any(|k| k.op == "EdgeDepthInt8MatMul"), "{kernels:?}");
    // On AMX the int8 plan's attentions take bf16 products (where the CPU has AMX-BF16).
    let amx = session.int8_isa == Some(edge_depth_runtime::quantized::Isa::Amx)
        && edge_depth_runtime::fused::AttentionPrecision::bf16_supported();
    assert_eq!(session.fused.bf16_attention, amx, "{}", session.arithmetic());
    // Elsewhere its position attention (dk 1, 640 keys at 160x64) runs over 256 key bins.
    assert_eq!(session.fused.binned_key_attention, !amx, "{}", session.arithmetic());
    let binned = kernels.iter().filter(|k| k.kernel.starts_with("binned_keys 640,")).count();
    assert_eq!(binned, usize::from(!amx), "{kernels:?}");
    // The ViT MLPs' GELU runs in fc1's epilogue.
    assert!(session.fused.gelus_in_matmul >= 4, "{:?}", session.fused);
    assert!(
        kernels.iter().any(|k| k.op == "EdgeDepthInt8MatMul" && k.kernel.contains("_gelu")),
        "{kernels:?}"
    );
    // tract took the fused graph (no fallback to the unfused one).
    assert!(session.fused.fallback.is_none(), "{:?}", session.fused.fallback);
    // The fusion blocks' input Relus are clamps in the next int8 conv's quantization: a floor
    // at the zero point for int8 codes (`_on_relu`), none at all for the uint8 codes with zero
    // point 0 that a ReLU'd tensor gets by default (the lowest code is the clamp).
    assert!(session.fused.relus_into_conv >= 1, "{:?}", session.fused);
    let floors =
        kernels.iter().any(|k| k.op == "EdgeDepthInt8Conv" && k.kernel.ends_with("_on_relu"));
    let zero_floor = c.manifest.tensors.iter().any(|t| t.dtype == "uint8" && t.zero_point == 0);
    assert!(floors || zero_floor, "{kernels:?}");
    // The ViT blocks' layer norms are done by the product they feed, row by row.
    assert!(session.fused.layer_norms_into_matmul >= 4, "{:?}", session.fused);
    assert!(
        kernels
            .iter()
            .any(|k| k.op == "EdgeDepthInt8MatMul" && k.kernel.contains("_on_layer_norm")),
        "{kernels:?}"
    );
    // The ViT blocks' residual Adds happen in the epilogue of the product before them.
    assert!(session.fused.residuals_in_matmul >= 4, "{:?}", session.fused);
    assert!(
        kernels.iter().any(|k| k.op == "EdgeDepthInt8MatMul" && k.kernel.ends_with("_residual")),
        "{kernels:?}"
    );
    // The head's up-sample is made inside the int8 3x3 conv after it (checked against tract's
    // float QDQ below, like every other layer); that conv reads 16-bit activations.
    assert!(session.fused.resizes_into_conv >= 1, "{:?}", session.fused);
    assert!(
        kernels.iter().any(|k| k.op == "EdgeDepthInt8Conv" && k.kernel.ends_with("_on_bilinear")),
        "{kernels:?}"
    );

    // Float path of tract vs the integer path on a real frame: the same quantized network.
    let x = edge_depth_tests::sample_input(160, 64);
    let float = run_with(&out, &x, Int8Path::Float);
    let integer = run_with(&out, &x, Int8Path::Integer);
    let fp32 = run_with(&model, &x, Int8Path::Float);
    let (rel, drift_int, drift_float) =
        (max_rel(&float, &integer), abs_rel(&fp32, &integer), abs_rel(&fp32, &float));
    eprintln!("integer vs float QDQ: max rel {rel:.2e}; drift vs fp32: integer {drift_int:.4}, float {drift_float:.4}");
    // Rounding ties may flip a code here and there; anything structural would be far larger.
    assert!(rel < 0.02, "integer kernels differ from tract's QDQ by {rel}");
    assert!(
        (drift_int - drift_float).abs() < 0.1 * drift_float.max(1e-3),
        "{drift_int} vs {drift_float}"
    );

    // Forcing the float path keeps tract's handling (nothing lowered).
    let s = Session::load(&out, &SessionOptions { int8: Int8Path::Float, ..Default::default() })
        .unwrap();
    assert_eq!(s.int8.lowered(), 0);
    assert!(s.int8_isa.is_none());
}

// ---- a hand-written QDQ graph ---------------------------------------------------------------

pub(crate) fn value_info(name: &str, dims: &[i64]) -> ValueInfoProto {
    let dim = dims
        .iter()
        .map(|&d| tensor_shape_proto::Dimension {
            value: Some(tensor_shape_proto::dimension::Value::DimValue(d)),
            ..Default::default()
        })
        .collect();
    ValueInfoProto {
        name: name.into(),
        r#type: Some(TypeProto {
            value: Some(type_proto::Value::TensorType(type_proto::Tensor {
                elem_type: DataType::Float as i32,
                shape: Some(TensorShapeProto { dim }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

pub(crate) fn f32s(name: &str, dims: &[i64], v: &[f32]) -> TensorProto {
    TensorProto {
        name: name.into(),
        dims: dims.to_vec(),
        data_type: DataType::Float as i32,
        raw_data: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        ..Default::default()
    }
}

fn i8s(name: &str, dims: &[i64], v: &[i8]) -> TensorProto {
    TensorProto {
        name: name.into(),
        dims: dims.to_vec(),
        data_type: DataType::Int8 as i32,
        raw_data: v.iter().map(|&x| x as u8).collect(),
        ..Default::default()
    }
}

fn u8s(name: &str, v: u8) -> TensorProto {
    TensorProto {
        name: name.into(),
        dims: vec![],
        data_type: DataType::Uint8 as i32,
        raw_data: vec![v],
        ..Default::default()
    }
}

fn i64s(name: &str, v: &[i64]) -> TensorProto {
    TensorProto {
        name: name.into(),
        dims: vec![v.len() as i64],
        data_type: DataType::Int64 as i32,
        raw_data: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        ..Default::default()
    }
}

pub(crate) fn node(
    op: &str,
    name: &str,
    inputs: &[&str],
    output: &str,
    attrs: Vec<AttributeProto>,
) -> NodeProto {
    NodeProto {
        op_type: op.into(),
        name: name.into(),
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: vec![output.into()],
        attribute: attrs,
        ..Default::default()
    }
}

pub(crate) fn ints(name: &str, v: &[i64]) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Ints as i32,
        ints: v.to_vec(),
        ..Default::default()
    }
}

pub(crate) fn int(name: &str, v: i64) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Int as i32,
        i: v,
        ..Default::default()
    }
}

fn pattern_i8(n: usize, seed: usize) -> Vec<i8> {
    (0..n).map(|i| ((i * 37 + seed * 11) % 255) as i8).collect()
}

/// image [1,3,16,20] -> Q(u8, zp 120) -> DQ -> Conv 3x3 s2 (asymmetric pads, bias, per-channel)
/// -> Relu -> Q(i8, zp -3) -> DQ -> Conv 1x1 whose weight has a non-zero zero point (stays
/// float) -> Reshape [1, 8, 80] -> Q/DQ -> MatMul [80, 16] + bias -> Reshape [1,1,8,16].
fn hand_written_qdq(path: &Path) {
    let mut init = vec![
        f32s("s_in", &[], &[0.01]),
        u8s("z_in", 120),
        i8s("w1", &[8, 3, 3, 3], &pattern_i8(216, 1)),
        // Scales with no short decimal ratio to the next quantizer's: real-arithmetic ties at
        // s_mid and s_tok (which any two float implementations may round apart) do not occur.
        f32s("w1_s", &[8], &[0.0107, 0.0213, 0.0053, 0.0097, 0.0291, 0.0113, 0.0187, 0.0101]),
        i8s("w1_z", &[8], &[0; 8]),
        f32s("b1", &[8], &[0.1, -0.2, 0.0, 0.3, 0.05, -0.1, 0.2, 0.0]),
        f32s("s_mid", &[], &[0.0193]),
        TensorProto {
            name: "z_mid".into(),
            dims: vec![],
            data_type: DataType::Int8 as i32,
            raw_data: vec![(-3i8) as u8],
            ..Default::default()
        },
        i8s("w2", &[8, 8, 1, 1], &pattern_i8(64, 2)),
        f32s("w2_s", &[], &[0.01]),
        i8s("w2_z", &[], &[1]),
        i64s("shape_tokens", &[1, 8, 80]),
        f32s("s_tok", &[], &[0.0517]),
        i8s("z_tok", &[], &[0]),
        i8s("w3", &[80, 16], &pattern_i8(1280, 3)),
        f32s("w3_s", &[16], &(0..16).map(|i| 0.001 * (1 + i % 4) as f32).collect::<Vec<_>>()),
        i8s("w3_z", &[16], &[0; 16]),
        f32s("b3", &[16], &(0..16).map(|i| i as f32 * 0.01).collect::<Vec<_>>()),
        i64s("shape_out", &[1, 1, 8, 16]),
    ];
    let nodes = vec![
        node("QuantizeLinear", "q_in", &["image", "s_in", "z_in"], "image_q", vec![]),
        node("DequantizeLinear", "dq_in", &["image_q", "s_in", "z_in"], "image_dq", vec![]),
        node("DequantizeLinear", "dq_w1", &["w1", "w1_s", "w1_z"], "w1_dq", vec![int("axis", 0)]),
        node(
            "Conv",
            "conv_s2",
            &["image_dq", "w1_dq", "b1"],
            "c1",
            vec![
                ints("strides", &[2, 2]),
                ints("pads", &[0, 1, 1, 0]),
                ints("kernel_shape", &[3, 3]),
            ],
        ),
        node("Relu", "relu", &["c1"], "r1", vec![]),
        node("QuantizeLinear", "q_mid", &["r1", "s_mid", "z_mid"], "r1_q", vec![]),
        node("DequantizeLinear", "dq_mid", &["r1_q", "s_mid", "z_mid"], "r1_dq", vec![]),
        node("DequantizeLinear", "dq_w2", &["w2", "w2_s", "w2_z"], "w2_dq", vec![]),
        node("Conv", "conv_zp_weight", &["r1_dq", "w2_dq"], "c2", vec![]),
        node("Reshape", "tokens", &["c2", "shape_tokens"], "t", vec![]),
        node("QuantizeLinear", "q_tok", &["t", "s_tok", "z_tok"], "t_q", vec![]),
        node("DequantizeLinear", "dq_tok", &["t_q", "s_tok", "z_tok"], "t_dq", vec![]),
        node("DequantizeLinear", "dq_w3", &["w3", "w3_s", "w3_z"], "w3_dq", vec![int("axis", 1)]),
        node("MatMul", "proj", &["t_dq", "w3_dq"], "p", vec![]),
        node("Add", "proj_bias", &["p", "b3"], "pb", vec![]),
        node("Reshape", "to_map", &["pb", "shape_out"], "inv_depth", vec![]),
    ];
    init.shrink_to_fit();
    let model = ModelProto {
        ir_version: 8,
        opset_import: vec![OperatorSetIdProto { domain: String::new(), version: 17 }],
        producer_name: "edge-depth tests".into(),
        graph: Some(GraphProto {
            name: "qdq".into(),
            node: nodes,
            initializer: init,
            input: vec![value_info("image", &[1, 3, 16, 20])],
            output: vec![value_info("inv_depth", &[1, 1, 8, 16])],
            ..Default::default()
        }),
        ..Default::default()
    };
    std::fs::write(path, model.encode_to_vec()).unwrap();
}

#[test]
fn the_lowering_covers_pattern_variants_and_leaves_the_rest_to_tract() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("qdq.onnx");
    hand_written_qdq(&path);
    let integer =
        Session::load(&path, &SessionOptions { int8: Int8Path::Integer, ..Default::default() })
            .unwrap();
    let r = &integer.int8;
    assert_eq!((r.convs, r.matmuls, r.fused_bias_adds, r.fused_relus), (1, 1, 1, 1), "{r:?}");
    assert_eq!(r.left_to_tract.len(), 1, "{:?}", r.left_to_tract);
    assert_eq!(r.left_to_tract[0].0, "conv_zp_weight");
    assert!(r.left_to_tract[0].1.contains("zero point is not 0"), "{:?}", r.left_to_tract);
    let float =
        Session::load(&path, &SessionOptions { int8: Int8Path::Float, ..Default::default() })
            .unwrap();
    let x: Vec<f32> = (0..3 * 16 * 20).map(|i| ((i * 7 % 97) as f32 - 30.0) * 0.013).collect();
    let a = float.run_nchw(x.clone()).unwrap().inverse;
    let b = integer.run_nchw(x.clone()).unwrap().inverse;
    assert_eq!(a.len(), 128);
    let rel = max_rel(&a, &b);
    assert!(rel < 0.03, "integer and float execution of the same QDQ graph differ by {rel}");
    // Every family this CPU runs gives the same integers, so the same output bits.
    for isa in edge_depth_runtime::quantized::Isa::supported() {
        let s = Session::load(
            &path,
            &SessionOptions { int8: Int8Path::Integer, kernels: Some(isa), ..Default::default() },
        )
        .unwrap();
        assert_eq!(s.int8_isa, Some(isa));
        assert_eq!(
            s.run_nchw(x.clone()).unwrap().inverse,
            b,
            "{isa} against {:?}",
            integer.int8_isa
        );
    }
    if let Some(py) = edge_depth_tests::parity_python() {
        // The oracle is the file's QDQ semantics in float64 (tests/python/qdq_reference.py),
        // which no CPU feature can change. ONNX Runtime's default session is not one: on x86
        // without VNNI its fused u8 x s8 kernels saturate 16-bit pair sums (vpmaddubsw).
        let reference = edge_depth_tests::qdq_reference(&py, &path, &x);
        let rel = edge_depth_tests::max_rel_to_range(&reference, &b);
        eprintln!("integer kernels vs the float64 QDQ reference: max rel {rel:.2e}");
        // The integer products are exact and the Q/DQ pair before the float conv is ours too
        // (exact division): what is left is f32 rounding of each layer's output, a few ulps.
        assert!(rel < 1e-5, "integer kernels and the float64 QDQ reference differ by {rel}");
        // ONNX Runtime running each Q/DQ node as written (no fused int8 kernel): exact on
        // every CPU up to float rounding, the same bound.
        let ort = edge_depth_tests::onnx_runtime_parity_as(
            &py,
            &path,
            &x,
            &b,
            edge_depth_tests::Ort::AsWritten,
        );
        eprintln!("integer kernels vs ONNX Runtime, Q/DQ as written: {ort}");
        let rel = ort["max_rel_diff"].as_f64().unwrap();
        assert!(rel < 1e-5, "integer kernels and ONNX Runtime (as written) differ by {rel}: {ort}");
    }
}

/// image [1,3,8,12] -> Q(u8, zp 0) -> DQ -> Conv 5x5 pad 2 (4 channels: all +127, all -127,
/// alternating, a pattern) -> Q(i8) -> DQ -> Reshape [1,1,32,12]. The input codes are 230..255,
/// so every pair of u8 x s8 products sums to up to 2 x 255 x 127 = 64770, past i16.
fn saturating_qdq(path: &Path) {
    let (h, w) = (8i64, 12i64);
    let weights: Vec<i8> = (0..4 * 3 * 25)
        .map(|i| match i / 75 {
            0 => 127,
            1 => -127,
            2 => {
                if i % 2 == 0 {
                    127
                } else {
                    -127
                }
            }
            _ => ((i * 37 % 255) - 127) as i8,
        })
        .collect();
    let init = vec![
        f32s("s_in", &[], &[0.01]),
        u8s("z_in", 0),
        i8s("w", &[4, 3, 5, 5], &weights),
        f32s("w_s", &[4], &[1e-4, 1e-4, 2e-4, 1.5e-4]),
        i8s("w_z", &[4], &[0; 4]),
        f32s("b", &[4], &[0.1, -0.1, 0.05, 0.0]),
        // No short decimal ratio to the conv's scales: no real-arithmetic ties at the output.
        f32s("s_out", &[], &[0.0213]),
        i8s("z_out", &[], &[0]),
        i64s("shape_out", &[1, 1, 4 * h, w]),
    ];
    let nodes = vec![
        node("QuantizeLinear", "q_in", &["image", "s_in", "z_in"], "xq", vec![]),
        node("DequantizeLinear", "dq_in", &["xq", "s_in", "z_in"], "xdq", vec![]),
        node("DequantizeLinear", "dq_w", &["w", "w_s", "w_z"], "wdq", vec![int("axis", 0)]),
        node(
            "Conv",
            "conv",
            &["xdq", "wdq", "b"],
            "y",
            vec![ints("pads", &[2, 2, 2, 2]), ints("kernel_shape", &[5, 5])],
        ),
        node("QuantizeLinear", "q_out", &["y", "s_out", "z_out"], "yq", vec![]),
        node("DequantizeLinear", "dq_out", &["yq", "s_out", "z_out"], "ydq", vec![]),
        node("Reshape", "to_map", &["ydq", "shape_out"], "inv_depth", vec![]),
    ];
    let model = ModelProto {
        ir_version: 8,
        opset_import: vec![OperatorSetIdProto { domain: String::new(), version: 17 }],
        producer_name: "edge-depth tests".into(),
        graph: Some(GraphProto {
            name: "saturating-qdq".into(),
            node: nodes,
            initializer: init,
            input: vec![value_info("image", &[1, 3, h, w])],
            output: vec![value_info("inv_depth", &[1, 1, 4 * h, w])],
            ..Default::default()
        }),
        ..Default::default()
    };
    std::fs::write(path, model.encode_to_vec()).unwrap();
}

/// Where 16-bit pair sums would saturate, every kernel family still computes the exact QDQ
/// result (i32 accumulation: `vpmaddwd` on zero/sign-extended halves on AVX2, `vpdpbusd`,
/// `tdpbusd`, `sdot`): the float64 reference is met on every CPU. What ONNX Runtime's own int8
/// kernels give is printed, not asserted: exact with VNNI, saturated on AVX2 without it.
#[test]
fn int8_layers_stay_exact_where_16_bit_pair_sums_would_saturate() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("saturating.onnx");
    saturating_qdq(&path);
    let x: Vec<f32> = (0..3 * 8 * 12).map(|i| 2.30 + (i * 7 % 26) as f32 * 0.01).collect();
    let mut outputs = Vec::new();
    for isa in edge_depth_runtime::quantized::Isa::supported() {
        let s = Session::load(
            &path,
            &SessionOptions { int8: Int8Path::Integer, kernels: Some(isa), ..Default::default() },
        )
        .unwrap();
        assert_eq!((s.int8.convs, s.int8_isa), (1, Some(isa)), "{:?}", s.int8);
        assert_eq!(s.int8.quant_dequants, 1, "the output's Q/DQ pair");
        outputs.push((isa, s.run_nchw(x.clone()).unwrap().inverse));
    }
    let Some(py) = edge_depth_tests::parity_python() else { return };
    let reference = edge_depth_tests::qdq_reference(&py, &path, &x);
    // The pair sums really do pass i16 here: the largest conv output is 25 x 3 x 255 x 127
    // x 1e-4 x 0.01 = 2.43 in the all-127 channel, below the output's clip (127 x 0.0213).
    let top = reference.iter().copied().fold(f64::MIN, f64::max);
    assert!(top > 2.0, "the test input does not reach the saturating range: max {top}");
    for (isa, y) in &outputs {
        let rel = edge_depth_tests::max_rel_to_range(&reference, y);
        // Exact integer products and an exact output quantizer: f32 rounding only.
        assert!(rel < 1e-5, "{isa}: the float64 QDQ reference differs by {rel}");
        eprintln!("{isa}: max rel {rel:.2e} from the float64 QDQ reference");
    }
    let ort = edge_depth_tests::onnx_runtime_parity(&py, &path, &x, &outputs[0].1);
    eprintln!(
        "ONNX Runtime's default (fused int8) session on {}: max rel {} from ours (exact on VNNI CPUs, saturated on AVX2 without VNNI)",
        edge_depth_runtime::cpu_model(),
        ort["max_rel_diff"]
    );
}
