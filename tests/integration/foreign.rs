//! Files made by other tools, not by our builder: MonoFormer exported from PyTorch with timm
//! 0.6.7's own hybrid ViT (`models/foreign/export.py`), by the TorchScript exporter (raw and
//! after onnxsim) and the dynamo exporter (after onnxsim; its raw file, with the exporter's
//! per-node metadata, is over 1 MB and is checked by `scripts/check-foreign`). Each must load,
//! agree with ONNX Runtime in fp32 and fuse as our own graph does.

use std::path::PathBuf;

use edge_depth_runtime::{model, session};
use edge_depth_tests::{onnx_runtime_parity, parity_python, repo_root, sample_input};

/// The committed exports; `EDGE_DEPTH_FOREIGN_DIR` adds those `scripts/check-foreign` made.
fn exports() -> Vec<PathBuf> {
    let mut dirs = vec![repo_root().join("tests/fixtures/foreign")];
    dirs.extend(std::env::var_os("EDGE_DEPTH_FOREIGN_DIR").map(PathBuf::from));
    let mut files: Vec<PathBuf> = dirs
        .iter()
        .flat_map(|d| std::fs::read_dir(d).unwrap_or_else(|e| panic!("{}: {e}", d.display())))
        .map(|e| e.expect("dir entry").path())
        .filter(|p| {
            p.extension().is_some_and(|x| x == "onnx")
                && !p.to_string_lossy().contains(".int8.")
                && !p.to_string_lossy().contains(".ort.")
                && !p.to_string_lossy().contains(".ort16.")
                && !p.to_string_lossy().contains(".nncf.")
        })
        .collect();
    files.sort();
    assert!(files.len() >= 3, "expected the committed exports, found {files:?}");
    files
}

/// The integer path on whichever kernel family runs (`EDGE_DEPTH_KERNELS`, every family in
/// `scripts/test`): `Auto` takes tract's float path for the portable kernels.
fn integer() -> session::SessionOptions {
    session::SessionOptions {
        int8: edge_depth_runtime::quantized::Int8Path::Integer,
        ..Default::default()
    }
}

fn name(p: &std::path::Path) -> String {
    p.file_name().unwrap().to_string_lossy().into_owned()
}

/// The export's record (`<config>.json` beside it, written by export.py): its sizes.
fn sizes(p: &std::path::Path) -> serde_json::Value {
    let config = name(p).split('.').next().unwrap().to_string();
    let record = p.with_file_name(format!("{config}.json"));
    let text =
        std::fs::read_to_string(&record).unwrap_or_else(|e| panic!("{}: {e}", record.display()));
    serde_json::from_str::<serde_json::Value>(&text).unwrap()["sizes"].clone()
}

/// Input (width, height) of an export.
fn input_size(p: &std::path::Path) -> (usize, usize) {
    let s = sizes(p);
    (s["width"].as_u64().unwrap() as usize, s["height"].as_u64().unwrap() as usize)
}

#[test]
fn torch_exports_load_and_agree_with_onnx_runtime_in_fp32() {
    for path in exports() {
        let loaded = model::load_model(&path).unwrap_or_else(|e| panic!("{}: {e}", name(&path)));
        let prep = &loaded.prepare_report;
        if name(&path).contains("torchscript.onnx") {
            // timm's StdConv2dSame: one training-mode BatchNorm per convolution of the ResNet
            // (the stem, three per bottleneck, one projection per stage: 13 at micro and tiny
            // sizes, 52 in vit_base_r50_s16_384)
            let depths = sizes(&path)["depths"].as_array().unwrap().clone();
            let convs: u64 = 1 + depths.iter().map(|d| 3 * d.as_u64().unwrap() + 1).sum::<u64>();
            assert_eq!(prep.folded_batch_norms as u64, convs, "{}: {prep:?}", name(&path));
            assert!(prep.folded_shapes > 0, "{}: {prep:?}", name(&path));
        }
        assert_eq!(prep.rewritten_concat_matmuls, 2, "{}: the two readouts, {prep:?}", name(&path));
        let s = session::Session::new(
            &loaded,
            &session::SessionOptions { threads: 2, ..Default::default() },
        )
        .unwrap_or_else(|e| panic!("{}: {e}", name(&path)));
        let (w, h) = input_size(&path);
        let input = sample_input(w, h);
        // the comparison below then covers the fused ops: the ViT's attentions and the four
        // position attentions (DANet's value-first form)
        let vit_depth = sizes(&path)["vit_depth"].as_u64().unwrap() as usize;
        assert_eq!(s.fused.attentions, vit_depth + 4, "{}: {:?}", name(&path), s.fused);
        let depth = s.run_nchw(input.clone()).unwrap();
        assert_eq!((depth.width, depth.height), (w, h));
        let Some(py) = parity_python() else { continue };
        let report = onnx_runtime_parity(&py, &path, &input, &depth.inverse);
        eprintln!("{} vs ONNX Runtime: {report}", name(&path));
        let rel = report["max_rel_diff"].as_f64().unwrap();
        assert!(
            rel <= 1e-4,
            "{}: tract vs ONNX Runtime relative diff {rel}: {report}",
            name(&path)
        );
        assert!(report["ort_std"].as_f64().unwrap() > 1e-6, "output has no structure: {report}");
    }
}

/// `edge-depth calibrate`'s lowering of each export: every convolution but the head's (kept
/// float by default) and every product with a constant weight on the integer kernels; every
/// group norm of the ResNet, every attention and layer norm fused.
#[test]
fn calibrated_torch_exports_lower_as_our_own_graph() {
    use edge_depth_calibration::{self as cal, CalibrationOptions};
    let street = edge_depth_tests::samples_dir().join("street");
    for path in exports() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join(format!("{}.int8.onnx", name(&path)));
        let opts = CalibrationOptions::default();
        let c = cal::calibrate(&path, street.to_str().unwrap(), &out, &opts, &mut |_, _, _| {})
            .unwrap_or_else(|e| panic!("{}: {e}", name(&path)));
        std::fs::write(&out, &c.model_bytes).unwrap();
        let s = session::Session::load(&out, &integer())
            .unwrap_or_else(|e| panic!("{}: {e}", name(&path)));
        let (int8, fused) = (&s.int8, &s.fused);
        let float = model::load_model(&path).unwrap();
        let ops = |op: &str| {
            float.proto.graph.as_ref().unwrap().node.iter().filter(|n| n.op_type == op).count()
        };
        let depth_of_vit = sizes(&path)["vit_depth"].as_u64().unwrap() as usize;
        assert_eq!(int8.convs, ops("Conv") - 1, "{}: {int8:?}", name(&path));
        // per block qkv, proj, fc1, fc2; two readouts as two products each
        assert_eq!(int8.matmuls, 4 * depth_of_vit + 4, "{}: {int8:?}", name(&path));
        assert!(
            int8.left_to_tract.iter().all(|(_, why)| why.contains("weight is not a constant")),
            "{}: only the activation x activation products stay float: {:?}",
            name(&path),
            int8.left_to_tract
        );
        // the ViT's blocks and the four position attentions (DANet's value-first form)
        assert_eq!(fused.attentions, depth_of_vit + 4, "{}: {fused:?}", name(&path));
        assert_eq!(fused.layer_norms, 2 * depth_of_vit, "{}: {fused:?}", name(&path));
        // GELU (Erf form or the opset-20 op) in fc1's epilogue
        assert_eq!(fused.gelus_in_matmul, depth_of_vit, "{}: {fused:?}", name(&path));
        assert_eq!(fused.group_norms, ops("InstanceNormalization"), "{}: {fused:?}", name(&path));
        let (w, h) = input_size(&path);
        let depth = s.run_nchw(sample_input(w, h)).unwrap();
        assert!(depth.inverse.iter().all(|v| v.is_finite()));
    }
}

/// Peer-quantized files, committed, made by `models/foreign/quantize.py` from the onnxsim'd
/// TorchScript export on samples/street: ONNX Runtime's `quantize_static` (QDQ, per-channel,
/// QUInt8 activations; and again with QInt16 activations) and NNCF's `nncf.quantize`. Int32 biases and int8 norm parameters are
/// dequantized at load, Gemm weights transposed as codes, the readout split as codes, and the
/// group norms and attentions fused with the Q/DQ pairs these tools put inside them computed
/// in f32. So the
/// result is not ONNX Runtime's as written, but it is at least as close to the float model:
/// both are compared with the fp32 export on the same frame.
#[test]
fn peer_quantized_exports_run_on_the_integer_kernels_at_least_as_close_to_fp32() {
    let dir = repo_root().join("tests/fixtures/foreign");
    let float = dir.join("micro.torchscript.sim.onnx");
    let input = sample_input(128, 64);
    let fp32 = session::Session::load(&float, &session::SessionOptions::default())
        .unwrap()
        .run_nchw(input.clone())
        .unwrap()
        .inverse;
    // (file, Conv on the int8 kernels, MatMul on the int8 kernels): the ResNet's 13
    // weight-standardised convolutions are quantized as activations (uint8 per tensor) by
    // both tools, which the symmetric int8 kernels do not take; NNCF quantizes the ViT's
    // products before their flattening Reshape (moved after it), not the readouts' halves.
    // ONNX Runtime's QInt16 file (contrib-domain pairs, int16 zero points not 0): the
    // convolutions that sum at most 255 products per output run on the 16-bit word kernel (or
    // the reference), the others and the products as tract's float ops on the exact pairs.
    let files = [
        ("micro.torchscript.sim.ort.onnx", 57, 10),
        ("micro.torchscript.sim.nncf.onnx", 55, 6),
        ("micro.torchscript.sim.ort16.onnx", 40, 0),
    ];
    for (file, convs, matmuls) in files {
        let path = dir.join(file);
        let s = session::Session::load(&path, &integer()).unwrap_or_else(|e| panic!("{file}: {e}"));
        assert!(s.int8.convs >= convs, "{file}: {:?}", s.int8);
        assert!(s.int8.matmuls >= matmuls, "{file}: {:?}", s.int8);
        assert_eq!((s.fused.group_norms, s.fused.attentions), (13, 6), "{file}: {:?}", s.fused);
        assert!(s.fused.absorbed_quant_dequants > 0, "{file}: {:?}", s.fused);
        let ours = s.run_nchw(input.clone()).unwrap().inverse;
        if file.contains(".ort16.") {
            // tract's float path reads no 16-bit codes: its pairs and constants are ours there.
            let float_path = session::SessionOptions {
                int8: edge_depth_runtime::quantized::Int8Path::Float,
                ..Default::default()
            };
            let f = session::Session::load(&path, &float_path).unwrap_or_else(|e| panic!("{e}"));
            assert!(f.int8.quant_dequants > 0, "{:?}", f.int8);
            let out = f.run_nchw(input.clone()).unwrap().inverse;
            let diff = out.iter().zip(&ours).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            assert!(diff < 1e-3, "{file}: float path vs integer kernels differ by {diff}");
        }
        let Some(py) = parity_python() else { continue };
        // With 16-bit pairs both runs are the float model within rounding (ours 0.000461 and
        // ONNX Runtime's 0.000461 on Zen 3): the same within 2% there.
        let slack = if file.contains(".ort16.") { 1.02 } else { 1.0 };
        assert_at_least_as_close_as_onnx_runtime(&py, &float, &path, &input, &ours, &fp32, slack);
    }
}

/// Ours (the integer run of `path`, `ours`) against fp32 (ONNX Runtime on the float export),
/// and ONNX Runtime's run of `path` as written against fp32 (our fp32 run, `fp32`: 6e-7 from
/// its own): ours is at least as close, within `slack`.
fn assert_at_least_as_close_as_onnx_runtime(
    py: &std::path::Path,
    float: &std::path::Path,
    path: &std::path::Path,
    input: &[f32],
    ours: &[f32],
    fp32: &[f32],
    slack: f64,
) {
    let drift = onnx_runtime_parity(py, float, input, ours);
    let theirs = edge_depth_tests::onnx_runtime_parity_as(
        py,
        path,
        input,
        fp32,
        edge_depth_tests::Ort::AsWritten,
    );
    let mean = |r: &serde_json::Value| r["mean_abs_diff"].as_f64().unwrap();
    let file = path.display();
    eprintln!(
        "{file}: drift from fp32, ours {} (max {}), ONNX Runtime as written {} (max {})",
        mean(&drift),
        drift["max_abs_diff"],
        mean(&theirs),
        theirs["max_abs_diff"]
    );
    assert!(mean(&drift) <= slack * mean(&theirs), "{file}: ours {drift}, theirs {theirs}");
}

/// ONNX Runtime's `QInt16` weights (uint8 activations), quantized here by `quantize_static`
/// (`models/foreign/quantize.py --weights int16`) from the committed float export: every
/// convolution the int8 file runs on the integer kernels runs there too, its weight as two int8
/// planes (codes up to 32767, so with the channel of ones), and the result is at least as close
/// to fp32 as ONNX Runtime's run of the same file as written. Its int16 Gemm and MatMul weights
/// become float constants (the int8 products take 8-bit weights).
#[test]
fn onnx_runtime_int16_weights_run_as_two_int8_planes() {
    let Some(py) = parity_python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let float = repo_root().join("tests/fixtures/foreign/micro.torchscript.sim.onnx");
    let path = dir.path().join("micro.ort-w16.onnx");
    let status = std::process::Command::new(&py)
        .arg(repo_root().join("models/foreign/quantize.py"))
        .args(["ort"])
        .arg(&float)
        .arg(repo_root().join("samples/street"))
        .arg(&path)
        .args(["--weights", "int16"])
        .status()
        .expect("runs the quantizer");
    assert!(status.success(), "quantize.py --weights int16 failed");
    let s = session::Session::load(&path, &integer()).unwrap_or_else(|e| panic!("{e}"));
    assert!(s.int8.convs >= 57, "{:?}", s.int8);
    assert_eq!(s.int8.wide_weight_convs, s.int8.convs, "{:?}", s.int8);
    assert_eq!(s.int8.matmuls, 0, "{:?}", s.int8);
    let input = sample_input(128, 64);
    let ours = s.run_nchw(input.clone()).unwrap().inverse;
    let fp32 = session::Session::load(&float, &session::SessionOptions::default())
        .unwrap()
        .run_nchw(input.clone())
        .unwrap()
        .inverse;
    assert_at_least_as_close_as_onnx_runtime(&py, &float, &path, &input, &ours, &fp32, 1.0);
}

/// A QDQ file none of whose products the int8 rules take (a float weight, as ONNX Runtime
/// leaves the folded StdConv weights) still goes through our Q/DQ stages: its int32 bias is
/// dequantized at load and its pair computed exactly, so it matches the float64 QDQ semantics
/// (tract's own float QDQ path cannot load some such files).
#[test]
fn a_qdq_file_with_no_integer_product_still_runs_its_pairs_exactly() {
    use super::int8::{f32s, node, value_info};
    use prost::Message;
    use tract_onnx::pb::TensorProto;
    use tract_onnx::pb::{tensor_proto::DataType, GraphProto, ModelProto, OperatorSetIdProto};
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("float-products.onnx");
    let weights: Vec<f32> = (0..4 * 3 * 9).map(|i| ((i * 37 % 19) as f32 - 9.0) * 0.013).collect();
    let init = vec![
        f32s("s_in", &[], &[0.0173]),
        TensorProto {
            name: "z_in".into(),
            data_type: DataType::Uint8 as i32,
            raw_data: vec![121],
            ..Default::default()
        },
        f32s("w", &[4, 3, 3, 3], &weights),
        TensorProto {
            name: "b_codes".into(),
            dims: vec![4],
            data_type: DataType::Int32 as i32,
            raw_data: [-700i32, 15, 0, 1203].iter().flat_map(|v| v.to_le_bytes()).collect(),
            ..Default::default()
        },
        f32s("b_s", &[], &[0.00021]),
    ];
    let nodes = vec![
        node("QuantizeLinear", "q", &["image", "s_in", "z_in"], "image_q", vec![]),
        node("DequantizeLinear", "dq", &["image_q", "s_in", "z_in"], "image_dq", vec![]),
        node("DequantizeLinear", "dq_b", &["b_codes", "b_s"], "b", vec![]),
        node(
            "Conv",
            "conv",
            &["image_dq", "w", "b"],
            "inv_depth",
            vec![super::int8::ints("pads", &[1, 1, 1, 1])],
        ),
    ];
    let model = ModelProto {
        ir_version: 8,
        opset_import: vec![OperatorSetIdProto { domain: String::new(), version: 17 }],
        graph: Some(GraphProto {
            name: "float-products".into(),
            node: nodes,
            initializer: init,
            input: vec![value_info("image", &[1, 3, 8, 10])],
            output: vec![value_info("inv_depth", &[1, 4, 8, 10])],
            ..Default::default()
        }),
        ..Default::default()
    };
    std::fs::write(&path, model.encode_to_vec()).unwrap();
    let handed = dir.path().join("handed.onnx");
    let opts = session::SessionOptions { write_graph: Some(handed.clone()), ..integer() };
    let s = session::Session::load(&path, &opts).unwrap();
    assert_eq!(s.int8.lowered(), 0, "{:?}", s.int8);
    let graph = ModelProto::decode(&std::fs::read(&handed).unwrap()[..]).unwrap().graph.unwrap();
    let ops: Vec<&str> = graph.node.iter().map(|n| n.op_type.as_str()).collect();
    // The float 3x3 conv is ours where the family has FMA tiles (x86), tract's elsewhere.
    let conv = if edge_depth_runtime::fused::float_convs_on(s.isa) {
        "EdgeDepthFloatConv"
    } else {
        "Conv"
    };
    assert_eq!(ops, ["EdgeDepthQuantDequant", conv], "the graph tract runs");
    assert_eq!((s.int8.quant_dequants, s.int8.dequantized_constants), (1, 1), "{:?}", s.int8);
    let input = sample_input(10, 8);
    let got = s.run_all_outputs(input.clone()).unwrap().remove(0);
    let Some(py) = parity_python() else { return };
    let want = edge_depth_tests::qdq_reference(&py, &path, &input);
    let err = edge_depth_tests::max_rel_to_range(&want, &got);
    assert!(err <= 1e-5, "max relative to range {err}");
}

/// `edge-depth info` on ONNX Runtime's file: tract cannot declutter it as written (its own
/// GroupNorm fusion fails on the Q/DQ pair inside the exported norm), so the multiply-adds are
/// counted on the typed graph instead of failing the command.
#[test]
fn info_counts_a_file_tract_cannot_declutter_as_written() {
    let path = repo_root().join("tests/fixtures/foreign/micro.torchscript.sim.ort.onnx");
    let info = edge_depth_runtime::inspect::inspect(&model::load_model(&path).unwrap(), None)
        .expect("inspect");
    let float = repo_root().join("tests/fixtures/foreign/micro.torchscript.sim.onnx");
    let want = edge_depth_runtime::inspect::inspect(&model::load_model(&float).unwrap(), None)
        .unwrap()
        .macs
        .unwrap();
    // the same products as the float export, within the typed graph's way of counting them
    // (31.31M against 31.25M: the undecluttered readout Concat -> MatMul counts whole)
    let got = info.macs.expect("counted") as f64;
    assert!((got / want as f64 - 1.0).abs() < 0.01, "{got} against {want}");
}
