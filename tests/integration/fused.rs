//! The fused attention and resize ops inside a whole MonoFormer graph: same output as tract's own
//! ops, and as ONNX Runtime.

use edge_depth_runtime::session::{Session, SessionOptions};

#[test]
fn fused_attention_and_resize_agree_with_tract_and_onnx_runtime() {
    let dir = tempfile::tempdir().unwrap();
    let model = crate::calibration::tiny_model(dir.path());
    let fused = Session::load(&model, &SessionOptions::default()).unwrap();
    let plain = Session::load(&model, &SessionOptions { fuse: false, ..Default::default() }).unwrap();
    let f = &fused.fused;
    assert!(f.attentions >= 8 && f.resizes >= 5 && f.fallback.is_none(), "{f:?}");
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
                node("ReduceMean", "mean", &["c"], "inv_depth", vec![crate::int8::ints("axes", &[1]), int("keepdims", 1)]),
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
    let reason = fused.fused.fallback.clone().expect("the fused graph is refused and the session falls back");
    assert!(reason.contains("not a batched attention"), "{reason}");
    let plain = Session::load(&path, &SessionOptions { fuse: false, ..Default::default() }).unwrap();
    let x: Vec<f32> = (0..96).map(|i| (i % 11) as f32 * 0.1).collect();
    assert_eq!(fused.run_nchw(x.clone()).unwrap().inverse, plain.run_nchw(x).unwrap().inverse);
}
