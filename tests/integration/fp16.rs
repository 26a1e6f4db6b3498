//! fp16 storage: half the file, the same network within f16 weight rounding, loadable by ONNX
//! Runtime, and run on the f32 kernels (never tract's slow f16 path on x86); f16 compute (the
//! default on aarch64 cores with FEAT_FP16) close to the f32 run.

use edge_depth_calibration::fp16::to_fp16_storage;
use edge_depth_models::{self as models, Config, Weights};
use edge_depth_runtime::half::{f16_conv_tiles, F16Path};
use edge_depth_runtime::session::{Session, SessionOptions};

#[test]
fn fp16_storage_halves_the_file_and_keeps_the_network() {
    let dir = tempfile::tempdir().unwrap();
    let built =
        models::build(&Config::tiny().with_size(160, 64), Weights::seeded(5), "seed:5").unwrap();
    let fp32_path = dir.path().join("tiny.onnx");
    std::fs::write(&fp32_path, models::encode(&built.model)).unwrap();
    let mut half = built.model.clone();
    let report = to_fp16_storage(&mut half).unwrap();
    assert!(report.converted_tensors > 100 && report.saturated_values == 0, "{report:?}");
    assert!(report.max_relative_error < 1e-3, "{report:?}");
    let fp16_path = dir.path().join("tiny.fp16.onnx");
    std::fs::write(&fp16_path, models::encode(&half)).unwrap();
    let (a, b) = (
        std::fs::metadata(&fp32_path).unwrap().len(),
        std::fs::metadata(&fp16_path).unwrap().len(),
    );
    assert!(b * 10 < a * 6, "fp16 file {b} bytes vs fp32 {a}");

    let model = edge_depth_runtime::model::load_model(&fp16_path).unwrap();
    assert_eq!(edge_depth_runtime::inspect::precision_of(&model.proto), "fp16");
    let s16 = Session::new(&model, &SessionOptions { f16: F16Path::Single, ..Default::default() })
        .unwrap();
    // Casts fold at load: the plan holds f32 matrix kernels only.
    let kernels = s16.kernels();
    assert!(kernels.iter().all(|k| !k.kernel.contains("f16")), "{kernels:?}");
    let s32 = Session::load(&fp32_path, &SessionOptions::default()).unwrap();
    // The weights' casts fold before the fusions, so the fp16 file gets the fp32 file's plan.
    assert!(s16.fused.constant_casts > 100, "{:?}", s16.fused);
    assert_eq!(fusions(&s16), fusions(&s32));
    assert_eq!(s16.fused.float_convs, s32.fused.float_convs);
    let x = edge_depth_tests::sample_input(160, 64);
    let y32 = s32.run_nchw(x.clone()).unwrap().inverse;
    let y16 = s16.run_nchw(x.clone()).unwrap().inverse;
    let scale = y32.iter().map(|v| v.abs()).fold(0f32, f32::max);
    let worst = y32.iter().zip(&y16).map(|(p, q)| (p - q).abs()).fold(0f32, f32::max) / scale;
    eprintln!("fp16 weights vs fp32: max diff {worst:.2e} of the output range");
    assert!(worst > 0.0 && worst < 0.01, "fp16 drift {worst}");
    if let Some(py) = edge_depth_tests::parity_python() {
        let r = edge_depth_tests::onnx_runtime_parity(&py, &fp16_path, &x, &y16);
        assert_eq!(r["checker"], "ok");
        assert!(r["max_rel_diff"].as_f64().unwrap() < 1e-4, "{r}");
    }
}

#[test]
fn fp16_files_compute_in_f16_close_to_f32() {
    let dir = tempfile::tempdir().unwrap();
    let built =
        models::build(&Config::tiny().with_size(64, 32), Weights::seeded(5), "seed:5").unwrap();
    let mut half = built.model.clone();
    to_fp16_storage(&mut half).unwrap();
    let path = dir.path().join("tiny.fp16.onnx");
    std::fs::write(&path, models::encode(&half)).unwrap();
    let model = edge_depth_runtime::model::load_model(&path).unwrap();
    let single =
        Session::new(&model, &SessionOptions { f16: F16Path::Single, ..Default::default() })
            .unwrap();
    // Forced here: on x86 this runs tract's portable f16 kernels (~1000x slower: a small graph).
    let half =
        Session::new(&model, &SessionOptions { f16: F16Path::Half, ..Default::default() }).unwrap();
    assert!(half.f16 && half.f16_fallback.is_none(), "{:?}", half.f16_fallback);
    assert!(!single.f16);
    let kernels = half.kernels();
    assert!(kernels.iter().any(|k| k.op == "OptMatMul" && k.kernel.contains("f16")), "{kernels:?}");
    // Where the CPU has FEAT_FP16, the 3x3 convolutions on our f16 tiles (no im2col).
    if f16_conv_tiles() {
        assert!(kernels.iter().any(|k| k.kernel.starts_with("neon_f16_conv")), "{kernels:?}");
        assert!(half.fused.float_convs > 0);
    }
    // The fused ops stay f32 inside the f16 graph, the same as in the f32 plan.
    assert!(kernels.iter().any(|k| k.op.starts_with("EdgeDepth")), "{kernels:?}");
    assert_eq!(fusions(&half), fusions(&single));
    if !f16_conv_tiles() {
        assert_eq!(half.fused.float_convs, 0);
    }
    // Only the products and what tract fuses into them compute in f16: no op of the f16 plan
    // is missing from the f32 plan but its casts (before, tract's element-wise ops and norms
    // ran in f16, one scalar half operation per value on aarch64).
    let x = edge_depth_tests::sample_input(64, 32);
    let ops = |s: &Session| -> std::collections::BTreeSet<String> {
        s.profile(x.clone()).unwrap().into_iter().map(|t| t.op).collect()
    };
    let (ops16, ops32) = (ops(&half), ops(&single));
    // (On aarch64 the f32 plan's 3x3 convolutions are tract's, the f16 plan's our f16 tiles.)
    let extra: Vec<&String> = ops16
        .difference(&ops32)
        .filter(|op| *op != "Cast" && !(*op == "EdgeDepthFloatConv" && f16_conv_tiles()))
        .collect();
    assert!(extra.is_empty(), "ops of the f16 plan only: {extra:?}");
    let y32 = single.run_nchw(x.clone()).unwrap().inverse;
    let y16 = half.run_nchw(x).unwrap().inverse;
    assert!(y16.iter().all(|v| v.is_finite()));
    let scale = y32.iter().map(|v| v.abs()).fold(0f32, f32::max);
    let worst = y32.iter().zip(&y16).map(|(p, q)| (p - q).abs()).fold(0f32, f32::max) / scale;
    let mean =
        y32.iter().zip(&y16).map(|(p, q)| ((p - q) / p).abs()).sum::<f32>() / y32.len() as f32;
    eprintln!("f16 compute vs f32 compute: max diff {worst:.2e} of the output range, mean relative {mean:.2e}");
    assert!(worst > 0.0 && worst < 0.02, "f16 compute drift {worst}");
}

/// What the fusion passes did to a session's graph (but the float convolutions, which f16 plans
/// leave to tract).
fn fusions(s: &Session) -> [usize; 7] {
    let f = &s.fused;
    [f.attentions, f.resizes, f.group_norms, f.layer_norms, f.gcts, f.max_pools, f.pointwise_heads]
}
