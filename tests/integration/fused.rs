//! The fused attention and resize ops inside a whole MonoFormer graph: same output as tract's own
//! ops, and as ONNX Runtime.

use edge_depth_runtime::session::{Session, SessionOptions};

#[test]
fn fused_attention_and_resize_agree_with_tract_and_onnx_runtime() {
    let dir = tempfile::tempdir().unwrap();
    let model = crate::calibration::tiny_model(dir.path());
    let fused = Session::load(&model, &SessionOptions::default()).unwrap();
    let plain =
        Session::load(&model, &SessionOptions { fuse: false, ..Default::default() }).unwrap();
    // Every op of ours on the family this run asked for (scripts/test runs this module once per
    // family through EDGE_DEPTH_KERNELS).
    assert_eq!(fused.isa, edge_depth_runtime::quantized::Isa::select().unwrap());
    let f = &fused.fused;
    assert!(f.attentions >= 8 && f.resizes >= 5 && f.fallback.is_none(), "{f:?}");
    // Each fusion block's up-sample + 1x1 out_conv runs as 1x1 conv + up-sample.
    assert!(f.pointwise_before_resize >= 4, "{f:?}");
    // The ViT blocks' attentions read their heads from the QKV projection in place.
    assert!(f.interleaved_attentions >= 4, "{f:?}");
    // The ResNet stem's max pool runs on our kernel.
    assert!(f.max_pools == 1, "{f:?}");
    // The fusion blocks' gated channel transformations run as one op each.
    assert!(f.gcts >= 1, "{f:?}");
    assert!(fused.kernels().iter().any(|k| k.op == "EdgeDepthGct"), "{:?}", fused.kernels());
    // The depth head's last 1x1 conv (to one channel) + ReLU runs on the pointwise kernel.
    assert!(f.pointwise_heads >= 1, "{f:?}");
    assert!(
        fused.kernels().iter().any(|k| k.kernel.starts_with("pointwise_conv_f32_1x")),
        "{:?}",
        fused.kernels()
    );
    // On x86 the 3x3 convolutions (stride 1) run on our FMA tiles, elsewhere on tract's.
    if edge_depth_runtime::fused::float_convs_on(fused.isa) {
        assert!(f.float_convs >= 10, "{f:?}");
        assert!(
            fused.kernels().iter().any(|k| k.kernel.starts_with("fma_f32_conv_4x24_3x3")),
            "{:?}",
            fused.kernels()
        );
    } else {
        assert_eq!(f.float_convs, 0, "{f:?}");
    }
    assert_eq!(plain.fused.fused(), 0);
    assert!(fused.kernels().iter().any(|k| k.op == "EdgeDepthAttention"));
    let x = edge_depth_tests::sample_input(160, 64);
    let a = plain.run_nchw(x.clone()).unwrap().inverse;
    let b = fused.run_nchw(x.clone()).unwrap().inverse;
    let scale = a.iter().map(|v| v.abs()).fold(0f32, f32::max);
    let worst = a.iter().zip(&b).map(|(p, q)| (p - q).abs()).fold(0f32, f32::max) / scale;
    assert!(worst < 1e-4, "fused and tract ops differ by {worst} of the output range");
    if let Some(py) = edge_depth_tests::parity_python() {
        let report = edge_depth_tests::onnx_runtime_parity(&py, &model, &x, &b);
        eprintln!("fused graph vs ONNX Runtime: {report}");
        assert!(report["max_rel_diff"].as_f64().unwrap() < 1e-4, "{report}");
    }
}

/// Attention whose key and value are broadcast over the heads (B [1,1,8,4] against A [1,3,4,8]):
/// not a plain batched attention, so the fused op refuses it and the session falls back to
/// tract's ops, with the reason recorded, and still computes the right thing.
#[test]
fn a_graph_the_fused_ops_do_not_take_falls_back_to_tract() {
    use crate::int8::{f32s, int, node, value_info};
    use prost::Message;
    use tract_onnx::pb::{GraphProto, ModelProto, OperatorSetIdProto};
    let b: Vec<f32> = (0..32).map(|i| (i % 7) as f32 * 0.1 - 0.3).collect();
    let v: Vec<f32> = (0..32).map(|i| (i % 5) as f32 * 0.2 + 0.1).collect();
    let model = ModelProto {
        ir_version: 8,
        opset_import: vec![OperatorSetIdProto { domain: String::new(), version: 17 }],
        graph: Some(GraphProto {
            name: "broadcast-attention".into(),
            node: vec![
                node("MatMul", "energy", &["image", "keys"], "e", vec![]),
                node("Softmax", "softmax", &["e"], "p", vec![int("axis", -1)]),
                node("MatMul", "context", &["p", "values"], "c", vec![]),
                node(
                    "ReduceMean",
                    "mean",
                    &["c"],
                    "inv_depth",
                    vec![crate::int8::ints("axes", &[1]), int("keepdims", 1)],
                ),
            ],
            initializer: vec![f32s("keys", &[1, 1, 8, 4], &b), f32s("values", &[1, 1, 4, 8], &v)],
            input: vec![value_info("image", &[1, 3, 4, 8])],
            output: vec![value_info("inv_depth", &[1, 1, 4, 8])],
            ..Default::default()
        }),
        ..Default::default()
    };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("broadcast.onnx");
    std::fs::write(&path, model.encode_to_vec()).unwrap();
    let fused = Session::load(&path, &SessionOptions::default()).unwrap();
    let reason = fused
        .fused
        .fallback
        .clone()
        .expect("the fused graph is refused and the session falls back");
    assert!(reason.contains("not a batched attention"), "{reason}");
    let plain =
        Session::load(&path, &SessionOptions { fuse: false, ..Default::default() }).unwrap();
    let x: Vec<f32> = (0..96).map(|i| (i % 11) as f32 * 0.1).collect();
    assert_eq!(fused.run_nchw(x.clone()).unwrap().inverse, plain.run_nchw(x).unwrap().inverse);
}

/// The fp32 plan keeps f32 attention unless bf16 is asked for; bf16 runs the AMX-BF16 kernel
/// (a different result, within bf16 rounding of f32), or is refused with a clear error on CPUs
/// without AMX-BF16.
#[test]
fn attention_runs_in_bf16_only_where_asked_and_stays_close_to_f32() {
    use edge_depth_runtime::fused::{AttentionPath, AttentionPrecision};
    let dir = tempfile::tempdir().unwrap();
    let model = crate::calibration::tiny_model(dir.path());
    let f32_plan = Session::load(&model, &SessionOptions::default()).unwrap();
    assert!(
        !f32_plan.fused.bf16_attention && f32_plan.arithmetic().contains("attention in f32"),
        "{}",
        f32_plan.arithmetic()
    );
    let asked = Session::load(
        &model,
        &SessionOptions { attention: AttentionPath::Bf16, ..Default::default() },
    );
    if !AttentionPrecision::bf16_supported() {
        let e = asked.err().expect("bf16 attention is refused without AMX-BF16").to_string();
        assert!(e.contains("AMX-BF16"), "{e}");
        return;
    }
    let bf16_plan = asked.unwrap();
    assert!(bf16_plan.fused.bf16_attention);
    let names: Vec<String> = bf16_plan
        .kernels()
        .into_iter()
        .filter(|k| k.op == "EdgeDepthAttention")
        .map(|k| k.kernel)
        .collect();
    assert!(!names.is_empty() && names.iter().all(|k| k.starts_with("amx_bf16")), "{names:?}");
    let x = edge_depth_tests::sample_input(160, 64);
    let a = f32_plan.run_nchw(x.clone()).unwrap().inverse;
    let b = bf16_plan.run_nchw(x).unwrap().inverse;
    let scale = a.iter().map(|v| v.abs()).fold(0f32, f32::max);
    let worst = a.iter().zip(&b).map(|(p, q)| (p - q).abs()).fold(0f32, f32::max) / scale;
    eprintln!("bf16 vs f32 attention: worst {worst:.2e} of the output range");
    assert!(a != b, "the bf16 plan computed exactly the f32 result: the bf16 kernel did not run");
    assert!(worst < 0.02, "bf16 attention moves the output by {worst} of its range");
}

/// GroupNorm (+ReLU) as the builder (and torch) exports it, and LayerNormalization, become the
/// fused norm ops: same output as tract's own ops and as ONNX Runtime.
#[test]
fn fused_group_and_layer_norms_agree_with_tract() {
    use edge_depth_models::graph::{Attr, Graph};
    use edge_depth_models::layers::Builder;
    use edge_depth_models::Weights;
    let (h, w) = (8, 12);
    let mut b = Builder { g: Graph::default(), w: Weights::seeded(3) };
    let x = b.g.input("image", &[1, 3, h, w]);
    let k: Vec<f32> = (0..64 * 3).map(|i| ((i * 37 % 23) as f32 - 11.0) * 0.1).collect();
    let kv = b.g.weight("stem.weight", &[64, 3, 1, 1], k);
    let y = b.g.node(
        "Conv",
        "stem",
        &[&x.name, &kv.name],
        vec![("kernel_shape", Attr::Ints(vec![1, 1]))],
        vec![1, 64, h, w],
    );
    let stem = y.clone();
    let y = b.group_norm("gn1", &y, 32, true);
    // A ResNet block's tail: relu(norm(x) + shortcut).
    let y = b.group_norm("gn2", &y, 8, false);
    let y = b.add("shortcut", &y, &stem);
    let y = b.relu("block_out", &y);
    let y = b.layer_norm("ln", &y, 1e-6);
    let y = b.g.node(
        "ReduceMean",
        "mean",
        &[&y.name],
        vec![("axes", Attr::Ints(vec![1])), ("keepdims", Attr::Int(1))],
        vec![1, 1, h, w],
    );
    b.g.output(&y);
    let mut model = b.g.into_model("norms", vec![]);
    // Non-trivial affine parameters, so that a channel mix-up shows.
    for t in &mut model.graph.as_mut().unwrap().initializer {
        if (t.name.starts_with("gn") || t.name.starts_with("ln."))
            && (t.name.ends_with(".weight") || t.name.ends_with(".bias"))
        {
            let n = t.raw_data.len() / 4;
            t.raw_data = (0..n)
                .flat_map(|i| {
                    (0.5 + (i * 13 % 7) as f32 * 0.2 - (t.name.ends_with("bias") as u8 as f32))
                        .to_le_bytes()
                })
                .collect();
        }
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("norms.onnx");
    std::fs::write(&path, edge_depth_models::encode(&model)).unwrap();
    let fused = Session::load(&path, &SessionOptions::default()).unwrap();
    let plain =
        Session::load(&path, &SessionOptions { fuse: false, ..Default::default() }).unwrap();
    let f = &fused.fused;
    assert!(f.group_norms == 2 && f.layer_norms == 1 && f.fallback.is_none(), "{f:?}");
    let kernels: Vec<String> = fused.kernels().into_iter().map(|k| k.kernel).collect();
    assert!(
        kernels.iter().any(|k| k == "group_norm_relu_f32")
            && kernels.iter().any(|k| k == "layer_norm_f32"),
        "{kernels:?}"
    );
    assert!(kernels.iter().any(|k| k == "group_norm_add_relu_f32"), "{kernels:?}");
    let input = edge_depth_tests::sample_input(w, h);
    let a = plain.run_nchw(input.clone()).unwrap().inverse;
    let c = fused.run_nchw(input.clone()).unwrap().inverse;
    let scale = a.iter().map(|v| v.abs()).fold(0f32, f32::max);
    let worst = a.iter().zip(&c).map(|(p, q)| (p - q).abs()).fold(0f32, f32::max) / scale;
    assert!(
        scale > 0.0 && worst < 1e-4,
        "fused norms differ from tract's by {worst} of the output range"
    );
    if let Some(py) = edge_depth_tests::parity_python() {
        let report = edge_depth_tests::onnx_runtime_parity(&py, &path, &input, &c);
        eprintln!("fused norms vs ONNX Runtime: {report}");
        assert!(report["max_rel_diff"].as_f64().unwrap() < 1e-4, "{report}");
    }
}

/// A lone MaxPool (the ResNet stem's 3x3 / 2, TF-style pads) on our kernel agrees with tract's;
/// a file carrying our fused pool node without its strides is refused with an error naming it.
#[test]
fn fused_max_pool_agrees_with_tract_and_a_malformed_one_is_an_error() {
    use crate::int8::{ints, node, value_info};
    use prost::Message;
    use tract_onnx::pb::{GraphProto, ModelProto, OperatorSetIdProto};
    let model = |pool: tract_onnx::pb::NodeProto| ModelProto {
        ir_version: 8,
        opset_import: vec![
            OperatorSetIdProto { domain: String::new(), version: 17 },
            OperatorSetIdProto { domain: "edge_depth".into(), version: 1 },
        ],
        graph: Some(GraphProto {
            name: "pool".into(),
            node: vec![
                pool,
                node(
                    "ReduceMean",
                    "mean",
                    &["p"],
                    "inv_depth",
                    vec![ints("axes", &[1]), crate::int8::int("keepdims", 1)],
                ),
            ],
            input: vec![value_info("image", &[1, 3, 12, 20])],
            output: vec![value_info("inv_depth", &[1, 1, 6, 10])],
            ..Default::default()
        }),
        ..Default::default()
    };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("pool.onnx");
    let pool = node(
        "MaxPool",
        "stem.pool",
        &["image"],
        "p",
        vec![ints("kernel_shape", &[3, 3]), ints("strides", &[2, 2]), ints("pads", &[0, 0, 1, 1])],
    );
    std::fs::write(&path, model(pool).encode_to_vec()).unwrap();
    let fused = Session::load(&path, &SessionOptions::default()).unwrap();
    assert!(fused.fused.max_pools == 1 && fused.fused.fallback.is_none(), "{:?}", fused.fused);
    let plain =
        Session::load(&path, &SessionOptions { fuse: false, ..Default::default() }).unwrap();
    let x: Vec<f32> = (0..3 * 12 * 20).map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.1).collect();
    let (a, b) = (plain.run_nchw(x.clone()).unwrap().inverse, fused.run_nchw(x).unwrap().inverse);
    assert_eq!(a, b, "max pool: tract and our kernel");

    let mut broken = node(
        "EdgeDepthMaxPool",
        "stem.pool",
        &["image"],
        "p",
        vec![ints("kernel_shape", &[3, 3]), ints("pads", &[0, 0, 1, 1])],
    );
    broken.domain = "edge_depth".into();
    let bad = dir.path().join("broken.onnx");
    std::fs::write(&bad, model(broken).encode_to_vec()).unwrap();
    let e = Session::load(&bad, &SessionOptions { fuse: false, ..Default::default() })
        .map(|_| ())
        .unwrap_err()
        .to_string();
    assert!(e.contains("stem.pool") && e.contains("strides"), "{e}");
}

/// Binned keys (the int8 plans' default off AMX) asked for in an fp32 plan: only the
/// one-dimensional-key attention takes them, and its result moves far less than int8 would.
#[test]
fn binned_keys_change_only_the_one_dimensional_attention_and_stay_close() {
    use edge_depth_runtime::fused::AttentionPath;
    let dir = tempfile::tempdir().unwrap();
    let model = crate::calibration::tiny_model(dir.path());
    let exact = Session::load(&model, &SessionOptions::default()).unwrap();
    assert!(!exact.fused.binned_key_attention, "{}", exact.arithmetic());
    let binned = Session::load(
        &model,
        &SessionOptions { attention: AttentionPath::Binned, ..Default::default() },
    )
    .unwrap();
    assert!(binned.arithmetic().contains("keys in 256 bins"), "{}", binned.arithmetic());
    let names = |s: &Session| -> Vec<String> {
        s.kernels().into_iter().filter(|k| k.op == "EdgeDepthAttention").map(|k| k.kernel).collect()
    };
    let (plain, over_bins) = (names(&exact), names(&binned));
    assert_eq!(plain.len(), over_bins.len());
    let changed: Vec<&String> = over_bins.iter().filter(|k| !plain.contains(k)).collect();
    assert_eq!(changed.len(), 1, "{over_bins:?}");
    assert!(changed[0].starts_with("binned_keys 640, over at most 256:"), "{changed:?}");
    let x = edge_depth_tests::sample_input(160, 64);
    let a = exact.run_nchw(x.clone()).unwrap().inverse;
    let b = binned.run_nchw(x).unwrap().inverse;
    let scale = a.iter().map(|v| v.abs()).fold(0f32, f32::max);
    let worst = a.iter().zip(&b).map(|(p, q)| (p - q).abs()).fold(0f32, f32::max) / scale;
    eprintln!("binned vs exact keys: worst {worst:.2e} of the output range");
    assert!(worst < 1e-3, "binned keys move the output by {worst} of its range");
}
