//! The builder's graphs against two independent implementations: tract (through the runtime's
//! session) and ONNX Runtime (through onnx_parity.py), plus the public code's published counts.

use edge_depth_models::{self as models, Config, Weights};
use edge_depth_runtime::{inspect, model, session};
use edge_depth_tests::{onnx_runtime_parity, parity_python, sample_input};

fn build_to_file(
    config: &Config,
    dir: &std::path::Path,
) -> (std::path::PathBuf, models::BuiltModel) {
    let built = models::build(config, Weights::seeded(7), "seed:7").expect("build");
    let path = dir.join(format!("{}.onnx", config.name));
    std::fs::write(&path, models::encode(&built.model)).expect("write onnx");
    (path, built)
}

fn tract_output(path: &std::path::Path, config: &Config) -> (Vec<f32>, Vec<f32>) {
    let s =
        session::Session::load(path, &session::SessionOptions { threads: 2, ..Default::default() })
            .expect("session");
    let input = sample_input(config.width, config.height);
    let depth = s.run_nchw(input.clone()).expect("run");
    assert_eq!(
        (depth.width, depth.height),
        (config.width, config.height),
        "output at full input resolution"
    );
    (input, depth.inverse)
}

/// Builds `cfg`, runs it in tract and ONNX Runtime on the same input, checks the relative
/// difference of the outputs.
fn assert_relative_parity(cfg: &Config, tolerance: f64) {
    let dir = tempfile::tempdir().unwrap();
    let (path, _) = build_to_file(cfg, dir.path());
    let (input, out) = tract_output(&path, cfg);
    let Some(py) = parity_python() else { return };
    let report = onnx_runtime_parity(&py, &path, &input, &out);
    eprintln!("{} vs ONNX Runtime: {report}", cfg.name);
    assert_eq!(report["checker"], "ok");
    let rel = report["max_rel_diff"].as_f64().unwrap();
    assert!(rel <= tolerance, "tract vs ONNX Runtime relative diff {rel}: {report}");
}

#[test]
fn tiny_graph_agrees_with_onnx_runtime() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = Config::tiny();
    let (path, built) = build_to_file(&cfg, dir.path());
    assert!(built.counts.parameters < 5_000_000, "tiny has {} parameters", built.counts.parameters);
    let (input, out) = tract_output(&path, &cfg);
    assert!(
        out.iter().all(|v| v.is_finite() && *v >= 0.0),
        "inverse depth is finite and non-negative"
    );
    let Some(py) = parity_python() else { return };
    let report = onnx_runtime_parity(&py, &path, &input, &out);
    eprintln!("{} vs ONNX Runtime: {report}", cfg.name);
    assert_eq!(report["checker"], "ok");
    let max_abs = report["max_abs_diff"].as_f64().unwrap();
    assert!(max_abs <= 1e-4, "tract vs ONNX Runtime max abs diff {max_abs}: {report}");
    // A constant output would make the comparison vacuous.
    assert!(report["ort_std"].as_f64().unwrap() > 1e-4, "output has no structure: {report}");
}

#[test]
fn vit_graph_agrees_with_onnx_runtime_at_small_size() {
    assert_relative_parity(&Config::vit().with_size(256, 96), 1e-3);
}

#[test]
fn tiny_counts_agree_between_builder_and_tract() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = Config::tiny();
    let (path, built) = build_to_file(&cfg, dir.path());
    let loaded = model::load_model(&path).unwrap();
    let info = inspect::inspect(&loaded, None).unwrap();
    assert_eq!(info.parameters, built.counts.parameters);
    let tract_macs = info.macs.unwrap() as f64;
    let ours = built.counts.macs as f64;
    assert!(
        (tract_macs / ours - 1.0).abs() < 0.01,
        "tract counts {tract_macs} MACs, the builder {ours}"
    );
    assert_eq!(info.precision, "fp32");
    assert_eq!(info.inputs[0].shape, format!("1x3x{}x{}", cfg.height, cfg.width));
}

/// The public code costs 259.2 GFLOPs at 640x192 and, constant-folded, keeps 148.1M parameters
/// outside the weight-standardised ResNet; the paper counts 159M in all
/// (../shared/design/monoformer.md). Our graph must count the same.
#[test]
fn hybrid_counts_match_the_public_code() {
    let cfg = Config::hybrid();
    let built = models::build(&cfg, Weights::seeded(1), "seed:1").expect("build hybrid");
    let c = built.counts;
    let total_m = c.parameters as f64 / 1e6;
    let folded_m = (c.parameters - c.resnet_parameters) as f64 / 1e6;
    let gflops = c.gflops();
    eprintln!("hybrid 640x192: {total_m:.2}M parameters ({folded_m:.2}M outside the ResNet), {gflops:.2} GFLOPs");
    assert!((gflops - 259.2).abs() / 259.2 < 0.002, "{gflops} GFLOPs, expected 259.2");
    assert!(
        (folded_m - 148.1).abs() / 148.1 < 0.002,
        "{folded_m}M parameters outside the ResNet, expected 148.1M"
    );
    assert!(
        (total_m - 159.0).abs() / 159.0 < 0.015,
        "{total_m}M parameters in all, the paper says 159M"
    );
}

/// The full hybrid graph at 640x192 against ONNX Runtime (relative difference). Several GB and
/// about a minute: run by `scripts/check-hybrid`, not by default.
#[test]
#[ignore]
fn hybrid_graph_agrees_with_onnx_runtime() {
    assert_relative_parity(&Config::hybrid(), 1e-3);
}
