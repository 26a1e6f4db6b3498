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
