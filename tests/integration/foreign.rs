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
                && !p.to_string_lossy().contains(".nncf.")
        })
        .collect();
    files.sort();
    assert!(files.len() >= 3, "expected the committed exports, found {files:?}");
    files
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
            assert_eq!(prep.folded_batch_norms, 13, "{}: {prep:?}", name(&path));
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
/// float by default) and every product with a constant weight on the integer kernels, the
/// ResNet's group norms, the ViT's attention and layer norms fused.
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
        let s = session::Session::load(&out, &session::SessionOptions::default())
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
        assert_eq!(fused.attentions, depth_of_vit, "{}: {fused:?}", name(&path));
        assert_eq!(fused.layer_norms, 2 * depth_of_vit, "{}: {fused:?}", name(&path));
        assert!(
            fused.group_norms >= ops("InstanceNormalization") - 2,
            "{}: {fused:?}",
            name(&path)
        );
        let (w, h) = input_size(&path);
        let depth = s.run_nchw(sample_input(w, h)).unwrap();
        assert!(depth.inverse.iter().all(|v| v.is_finite()));
    }
}

/// ONNX Runtime's `quantize_static` (QDQ, per-channel, QUInt8 activations; committed, made by
/// `models/foreign/quantize.py ort` from the onnxsim'd TorchScript export on samples/street):
/// int32 biases and int8 norm parameters are dequantized at load, Gemm weights transposed as
/// codes, and the output follows ONNX Runtime's with every Q/DQ node run as written. Not yet to
/// the last code: on AMD Zen 3 (avx2 kernels) the largest difference is 3.0% of the output
/// range and the mean 0.65% of the mean, the same with the fusions off (tract's own float QDQ
/// path cannot load this file, so it gives no second opinion); our own QDQ files match to 1e-6.
#[test]
fn onnx_runtime_quantized_export_runs_on_the_integer_kernels() {
    let path = repo_root().join("tests/fixtures/foreign/micro.torchscript.sim.ort.onnx");
    let s = session::Session::load(&path, &session::SessionOptions::default()).unwrap();
    let info = &s;
    // the ResNet's 13 weight-standardised convolutions are Q(constant) in this file: uint8
    // per-tensor weights, which the symmetric int8 kernels do not take
    assert!(info.int8.convs >= 57, "{:?}", info.int8);
    assert!(info.int8.matmuls >= 10, "{:?}", info.int8);
    assert!(info.int8.dequantized_constants > 0, "{:?}", info.int8);
    let input = sample_input(128, 64);
    let depth = s.run_nchw(input.clone()).unwrap();
    let Some(py) = parity_python() else { return };
    let report = edge_depth_tests::onnx_runtime_parity_as(
        &py,
        &path,
        &input,
        &depth.inverse,
        edge_depth_tests::Ort::AsWritten,
    );
    eprintln!("ORT-quantized export vs ONNX Runtime as written: {report}");
    let rel = report["max_rel_diff"].as_f64().unwrap();
    let mean = report["mean_abs_diff"].as_f64().unwrap() / report["ort_mean"].as_f64().unwrap();
    assert!(rel <= 0.05 && mean <= 0.01, "relative diff {rel}, mean {mean}: {report}");
}
