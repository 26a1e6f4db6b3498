//! Calibration end to end on real photos: the QDQ model loads in tract and in ONNX Runtime,
//! they agree, the manifest records what was measured, and bad input fails clearly.

use std::path::{Path, PathBuf};

use edge_depth_calibration::{self as cal, manifest::Manifest, CalibrationOptions, Method};
use edge_depth_models::{self as models, Config, Weights};
use edge_depth_runtime::quantized::Int8Path;
use edge_depth_runtime::session::{Session, SessionOptions};
use edge_depth_tests::{onnx_runtime_parity_as, parity_python, samples_dir, Ort};

/// 16 real calibration images: the four samples, flipped and cropped, written as PNG files.
pub(crate) fn calibration_folder(dir: &Path) -> PathBuf {
    let out = dir.join("calib");
    std::fs::create_dir_all(&out).unwrap();
    for entry in std::fs::read_dir(samples_dir()).unwrap() {
        let p = entry.unwrap().path();
        if p.extension().and_then(|e| e.to_str()) != Some("jpg") {
            continue;
        }
        let img = image::open(&p).unwrap().to_rgb8();
        let stem = p.file_stem().unwrap().to_string_lossy().into_owned();
        let (w, h) = img.dimensions();
        let variants = [
            img.clone(),
            image::imageops::flip_horizontal(&img),
            image::imageops::crop_imm(&img, 0, 0, w * 3 / 4, h * 3 / 4).to_image(),
            image::imageops::crop_imm(&img, w / 4, h / 4, w * 3 / 4, h * 3 / 4).to_image(),
        ];
        for (i, v) in variants.iter().enumerate() {
            v.save(out.join(format!("{stem}_{i}.png"))).unwrap();
        }
    }
    out
}

pub(crate) fn tiny_model(dir: &Path) -> PathBuf {
    let cfg = Config::tiny().with_size(160, 64);
    let built = models::build(&cfg, Weights::seeded(11), "seed:11").unwrap();
    let path = dir.join("tiny.onnx");
    std::fs::write(&path, models::encode(&built.model)).unwrap();
    path
}

pub(crate) fn calibrate_to(
    model: &Path,
    images: &Path,
    out: &Path,
    method: Method,
) -> cal::Calibrated {
    let opts = CalibrationOptions { method, ..Default::default() };
    let c = cal::calibrate(model, images.to_str().unwrap(), out, &opts, &mut |_, _, _| {})
        .expect("calibrate");
    std::fs::write(out, &c.model_bytes).unwrap();
    c
}

/// The seeded tiny model's input: 160x64, no normalisation.
fn tiny_input() -> edge_depth_runtime::preprocess::Preprocess {
    edge_depth_runtime::preprocess::Preprocess {
        width: 160,
        height: 64,
        mean: [0.0; 3],
        std: [1.0; 3],
    }
}

fn run(model: &Path, input: &[f32]) -> Vec<f32> {
    run_with(model, input, Int8Path::Float)
}

pub(crate) fn run_with(model: &Path, input: &[f32], int8: Int8Path) -> Vec<f32> {
    let s = Session::load(model, &SessionOptions { int8, ..Default::default() })
        .expect("session on the QDQ model");
    s.run_nchw(input.to_vec()).expect("run").inverse
}

/// Share of pixels whose depth ratio to the reference is below 1.25 (delta < 1.25 agreement).
fn a1(reference: &[f32], other: &[f32]) -> f64 {
    let depth = |v: f32| 1.0 / v.max(1e-6) as f64;
    reference
        .iter()
        .zip(other)
        .filter(|(&r, &o)| (depth(r) / depth(o)).max(depth(o) / depth(r)) < 1.25)
        .count() as f64
        / reference.len() as f64
}

pub(crate) fn abs_rel(reference: &[f32], other: &[f32]) -> f64 {
    let depth = |v: f32| 1.0 / v.max(1e-6) as f64;
    reference.iter().zip(other).map(|(&r, &o)| (depth(r) - depth(o)).abs() / depth(r)).sum::<f64>()
        / reference.len() as f64
}

#[test]
fn qdq_model_runs_in_tract_and_agrees_with_onnx_runtime() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let images = calibration_folder(dir.path());
    let out = dir.path().join("tiny.int8.onnx");
    let c = calibrate_to(&model, &images, &out, Method::Entropy);
    let m = &c.manifest;
    assert_eq!(m.calibration_frames.len(), 16);
    assert!(m.calibration_frames.iter().all(|f| f.sha256.len() == 64), "every frame hashed");
    assert!(m.quantized_nodes.len() > 40, "{} nodes quantized", m.quantized_nodes.len());
    assert!(m.excluded_nodes.iter().any(|e| e.reason.contains("final head")));
    assert!(m.excluded_nodes.iter().any(|e| e.reason.contains("activation x activation")));
    assert!(m.float_ops.contains_key("Softmax") && m.float_ops.contains_key("LayerNormalization"));
    assert!(m.tensors.iter().all(|t| t.scale > 0.0 && t.threshold <= t.abs_max + 1e-6));
    assert_eq!(m.source_model.sha256, cal::manifest::sha256_file(&model).unwrap());
    assert!(
        std::fs::metadata(&out).unwrap().len() * 3 < std::fs::metadata(&model).unwrap().len(),
        "int8 weights shrink the file"
    );

    // Held-out frame: a sample at a different crop than any calibration image.
    let img = image::open(samples_dir().join("rocket.jpg")).unwrap().to_rgb8();
    let held_out = image::imageops::crop_imm(&img, 40, 20, 300, 200).to_image();
    let pre = tiny_input();
    let x = pre.to_nchw(&held_out);
    let fp32 = run(&model, &x);
    let int8 = run(&out, &x);
    let drift = abs_rel(&fp32, &int8);
    eprintln!("entropy int8 vs fp32 on a held-out frame: AbsRel {drift:.4}");
    // Seeded (untrained) weights: a loose sanity bound; trained-model drift goes to BENCHMARKS.md.
    assert!(drift < 0.15, "int8 drifts {drift} from fp32");

    let Some(py) = parity_python() else { return };
    // ONNX Runtime runs each Q/DQ node as written: the file's QDQ semantics on every CPU. (Its
    // default session fuses them into int8 kernels whose u8 x s8 pair sums saturate in 16 bits
    // on x86 without VNNI, so it is no oracle there; `int8::int8_layers_stay_exact_...` shows it.)
    let report = onnx_runtime_parity_as(&py, &out, &x, &int8, Ort::AsWritten);
    eprintln!("QDQ tract vs ONNX Runtime (as written): {report}");
    assert_eq!(report["checker"], "ok");
    // Both runtimes quantize the same tensors with the same scales; rounding of values exactly
    // between two levels may differ, so allow a few steps at the output, not more.
    let rel = report["max_rel_diff"].as_f64().unwrap();
    assert!(rel < 0.02, "tract and ONNX Runtime disagree on the QDQ model by {rel}: {report}");
    // The same file on edge-depth's integer kernels (the portable reference where the CPU has no
    // vector family) against the same oracle.
    let integer = run_with(&out, &x, Int8Path::Integer);
    let report = onnx_runtime_parity_as(&py, &out, &x, &integer, Ort::AsWritten);
    eprintln!("QDQ on the integer kernels vs ONNX Runtime (as written): {report}");
    let rel = report["max_rel_diff"].as_f64().unwrap();
    assert!(rel < 0.02, "integer kernels and ONNX Runtime disagree by {rel}: {report}");
}

#[test]
fn every_method_calibrates_and_clips_no_wider_than_minmax() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let images = calibration_folder(dir.path());
    let minmax =
        calibrate_to(&model, &images, &dir.path().join("minmax.onnx"), Method::MinMax).manifest;
    // Drift on a held-out frame, per method (recorded in BENCHMARKS.md; seeded weights).
    let img = image::open(samples_dir().join("astronaut.jpg")).unwrap().to_rgb8();
    let held_out = image::imageops::crop_imm(&img, 60, 100, 320, 160).to_image();
    let x = edge_depth_runtime::preprocess::Preprocess {
        width: 160,
        height: 64,
        mean: [0.0; 3],
        std: [1.0; 3],
    }
    .to_nchw(&held_out);
    let fp32 = run(&model, &x);
    let report = |name: &str, path: &Path| {
        let int8 = run(path, &x);
        eprintln!(
            "drift {name}: AbsRel {:.5}, delta<1.25 agreement {:.4}",
            abs_rel(&fp32, &int8),
            a1(&fp32, &int8)
        );
    };
    report("minmax", &dir.path().join("minmax.onnx"));
    for method in [Method::Percentile, Method::Entropy, Method::Mse] {
        let path = dir.path().join(format!("{}.onnx", method.name()));
        let m = calibrate_to(&model, &images, &path, method).manifest;
        report(method.name(), &path);
        assert_eq!(m.method, method.name());
        assert_eq!(m.tensors.len(), minmax.tensors.len());
        let mut clipped = 0;
        for (a, b) in minmax.tensors.iter().zip(&m.tensors) {
            assert_eq!(a.name, b.name);
            assert!(
                b.threshold <= a.threshold * 1.0001,
                "{} {}: {} > minmax {}",
                method.name(),
                a.name,
                b.threshold,
                a.threshold
            );
            clipped += (b.threshold < a.threshold * 0.99) as usize;
        }
        eprintln!(
            "{}: {clipped} of {} tensors clipped below their max",
            method.name(),
            m.tensors.len()
        );
        assert!(clipped > 0, "{} never clips", method.name());
    }
}

#[test]
fn bad_calibration_inputs_fail_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let out = dir.path().join("q.onnx");
    let opts = CalibrationOptions::default();
    let empty = dir.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let err = cal::calibrate(&model, empty.to_str().unwrap(), &out, &opts, &mut |_, _, _| {})
        .err()
        .unwrap();
    assert!(err.to_string().contains("empty"), "{err}");

    let few = CalibrationOptions { min_frames: 10, ..Default::default() };
    let err =
        cal::calibrate(&model, samples_dir().to_str().unwrap(), &out, &few, &mut |_, _, _| {})
            .err()
            .unwrap();
    assert!(err.to_string().contains("too few calibration frames: 4 usable, at least 10"), "{err}");

    let images = calibration_folder(dir.path());
    let q = calibrate_to(&model, &images, &out, Method::MinMax);
    let err = cal::calibrate(
        &out,
        images.to_str().unwrap(),
        &dir.path().join("qq.onnx"),
        &opts,
        &mut |_, _, _| {},
    )
    .err()
    .unwrap();
    assert!(
        err.to_string().contains("already quantized") && err.to_string().contains("q.onnx"),
        "{err}"
    );

    // A manifest that does not match the model's bytes.
    let manifest_path = Manifest::path_for(&out);
    std::fs::write(&manifest_path, serde_json::to_vec(&q.manifest).unwrap()).unwrap();
    q.manifest.verify(&manifest_path, &std::fs::read(&out).unwrap()).expect("matches");
    let err = q.manifest.verify(&manifest_path, b"other bytes").err().unwrap();
    assert!(
        err.to_string().contains("manifest.json") && err.to_string().contains("sha256"),
        "{err}"
    );
}

#[test]
fn non_finite_activation_names_the_tensor() {
    use edge_depth_models::graph::Graph;
    let dir = tempfile::tempdir().unwrap();
    let mut g = Graph::default();
    let x = g.input("image", &[1, 3, 32, 32]);
    let two = g.scalar("two", 2.0);
    let shifted = g.node("Sub", "shifted", &[&x.name, &two.name], vec![], x.shape.clone());
    let root = g.node("Sqrt", "negative_root", &[&shifted.name], vec![], x.shape.clone());
    let w = g.weight("conv.weight", &[4, 3, 1, 1], vec![0.1; 12]);
    let y = g.node("Conv", "conv", &[&root.name, &w.name], vec![], vec![1, 4, 32, 32]);
    // A second, head convolution (kept float) so that `conv` is the one to calibrate.
    let w2 = g.weight("head.weight", &[1, 4, 1, 1], vec![0.1; 4]);
    let y = g.node("Conv", "head", &[&y.name, &w2.name], vec![], vec![1, 1, 32, 32]);
    g.output(&y);
    let path = dir.path().join("nan.onnx");
    std::fs::write(&path, models::encode(&g.into_model("nan", vec![]))).unwrap();
    let err = cal::calibrate(
        &path,
        samples_dir().to_str().unwrap(),
        &dir.path().join("q.onnx"),
        &CalibrationOptions::default(),
        &mut |_, _, _| {},
    )
    .err()
    .unwrap();
    assert!(err.to_string().contains("negative_root") && err.to_string().contains("NaN"), "{err}");
}

/// `--max-drift`: layers step up, the most sensitive first (a convolution to 16-bit weights or
/// float, any other layer to float; of the next few candidates the step that saves the most
/// drift per millisecond here), until the bound holds, and the written model measures what the
/// scan said.
#[test]
fn max_drift_keeps_the_most_sensitive_layers_float_until_the_target_is_met() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let images = calibration_folder(dir.path());
    let out = dir.path().join("tiny.mixed.onnx");
    // First the all-int8 drift on the held-out frames, then ask for a third of it.
    let probe = CalibrationOptions {
        method: Method::Percentile,
        max_drift: Some(f64::INFINITY),
        ..Default::default()
    };
    let c = cal::calibrate(&model, images.to_str().unwrap(), &out, &probe, &mut |_, _, _| {})
        .expect("calibrate");
    let r = c.manifest.sensitivity.clone().expect("scan recorded");
    assert_eq!(r.held_out_frames.len(), 4, "a quarter of the 16 frames held out");
    assert!(r.kept_float.is_empty() && r.met && r.all_int8_drift > 0.0, "{r:?}");
    assert_eq!(r.per_layer.len(), c.manifest.quantized_nodes.len());
    assert!(r.per_layer.windows(2).all(|w| w[0].drift >= w[1].drift), "most sensitive first");
    // Every layer was timed in both plans on this CPU; the convolutions take measurable time.
    assert!(r.per_layer.iter().all(|l| l.int8_ms >= 0.0 && l.float_ms >= 0.0));
    assert!(r.per_layer.iter().filter(|l| l.int8_ms > 0.0 && l.float_ms > 0.0).count() > 40);
    // Every convolution was timed with 16-bit weights too; a matrix product has no such time.
    assert!(r.per_layer.iter().filter(|l| l.wide_ms > 0.0).count() > 40, "{r:?}");
    assert!(r.per_layer.iter().filter(|l| l.node.ends_with("matmul")).all(|l| l.wide_ms == 0.0));

    let target = r.all_int8_drift / 3.0;
    let opts = CalibrationOptions {
        method: Method::Percentile,
        max_drift: Some(target),
        ..Default::default()
    };
    let c = cal::calibrate(&model, images.to_str().unwrap(), &out, &opts, &mut |_, _, _| {})
        .expect("calibrate");
    let s = c.manifest.sensitivity.clone().unwrap();
    eprintln!(
        "all int8 {:.5} -> {:.5} with {} layers float, {} with 16-bit weights (target {target:.5})",
        s.all_int8_drift,
        s.final_drift,
        s.kept_float.len(),
        s.widened_weights.len()
    );
    let stepped = s.kept_float.len() + s.widened_weights.len();
    assert!(s.met && s.final_drift <= target && stepped > 0, "{s:?}");
    // The first pass steps layers up, each among the few most sensitive not yet stepped; those
    // still float or widened, with those the last pass put back to int8, are its steps.
    let rank = |node: &str| s.per_layer.iter().position(|l| l.node == node).unwrap();
    for (k, step) in s.steps.iter().enumerate() {
        assert!(rank(&step.node) < k + 4, "step {k} {step:?} is not among the candidates");
        assert!(step.to == "float" || step.to == "int16 weights", "{step:?}");
    }
    assert!(s.steps.last().unwrap().drift <= target, "{:?}", s.steps);
    let mut sent: Vec<&str> = s
        .kept_float
        .iter()
        .chain(&s.widened_weights)
        .chain(&s.restored_int8)
        .map(|n| n.as_str())
        .collect();
    sent.sort();
    let mut want: Vec<&str> = s.steps.iter().map(|st| st.node.as_str()).collect();
    want.sort();
    want.dedup();
    assert_eq!(sent, want);
    for node in &s.restored_int8 {
        assert!(c.manifest.quantized_nodes.contains(node), "{node}");
        assert!(!c.manifest.wide_weight_nodes.contains(node), "{node}");
    }
    // A widened layer is quantized, with its weight as int16 codes in the written file.
    let mut widened = s.widened_weights.clone();
    widened.sort();
    let mut recorded = c.manifest.wide_weight_nodes.clone();
    recorded.sort();
    assert_eq!(widened, recorded);
    let written: tract_onnx::pb::ModelProto = prost::Message::decode(&c.model_bytes[..]).unwrap();
    let g = written.graph.as_ref().unwrap();
    for node in &s.widened_weights {
        assert!(c.manifest.quantized_nodes.contains(node), "{node}");
        let conv = g.node.iter().find(|n| &n.name == node).unwrap();
        let dq = g.node.iter().find(|n| n.output.first() == conv.input.get(1)).unwrap();
        let codes = g.initializer.iter().find(|t| t.name == dq.input[0]).unwrap();
        assert_eq!(codes.data_type, tract_onnx::pb::tensor_proto::DataType::Int16 as i32);
        assert_eq!(dq.domain, "com.microsoft");
    }
    for node in &s.kept_float {
        assert!(!c.manifest.quantized_nodes.contains(node));
        assert!(
            c.manifest.excluded_nodes.iter().any(|e| &e.node == node
                && e.reason.contains("sensitivity scan")
                && e.reason.contains(" ms ")),
            "{node}"
        );
    }
    // The written model measures what the scan said on the held-out frames, by the same metric.
    std::fs::write(&out, &c.model_bytes).unwrap();
    let fp32 = Session::load(&model, &SessionOptions::default()).unwrap();
    let mixed = Session::load(&out, &SessionOptions::default()).unwrap();
    let mut total = 0.0;
    for name in &s.held_out_frames {
        let frame = image::open(images.join(format!("{name}.png"))).unwrap().to_rgb8();
        let (a, b) = (fp32.infer(&frame).unwrap(), mixed.infer(&frame).unwrap());
        total +=
            edge_depth_metrics::drift(&a, &b, &cal::sensitivity::scan_options()).unwrap().abs_rel;
    }
    let measured = total / s.held_out_frames.len() as f64;
    assert!(
        (measured - s.final_drift).abs() <= 1e-9 + 1e-6 * s.final_drift,
        "held-out drift {measured} vs the scan's {}",
        s.final_drift
    );
}

/// Cross-layer range equalisation rewrites two convolutions' weights and leaves the float
/// network's function alone: the pairs found on the tiny graph are its ReLU-free conv -> conv
/// and conv -> Resize -> conv chains, the rewritten graph (arbitrary scales, from 1/5 to 5)
/// computes what the original does in tract, and calibration records what it equalised.
#[test]
fn equalised_convolution_pairs_keep_the_float_function() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let bytes = std::fs::read(&model).unwrap();
    let loaded = edge_depth_runtime::model::load_model_bytes(&model, &bytes).unwrap();
    let plan = cal::plan::plan(&loaded.proto, &Default::default()).unwrap();
    let pairs = cal::equalize::find_pairs(&loaded.proto, &plan.targets);
    let found: Vec<(&str, &str, Vec<String>)> = pairs
        .iter()
        .map(|p| (p.producer.as_str(), p.consumer.as_str(), p.through.clone()))
        .collect();
    let resize = vec!["Resize".to_string()];
    assert!(
        found.contains(&("scratch.output_conv.0", "scratch.output_conv.2", resize)),
        "{found:?}"
    );
    assert!(found.contains(&("refinenet.layer1.out_conv", "scratch.output_conv.0", vec![])));
    // Through a ReLU (the residual units' conv1 -> conv2) the rewrite would be exact but gained
    // nothing; the final head convolution stays float, so its input is not equalised.
    assert!(pairs
        .iter()
        .all(|p| !p.consumer.ends_with("conv2") && p.consumer != "scratch.output_conv.4"));

    let mut rewritten = loaded.proto.clone();
    for p in &pairs {
        let scales: Vec<f32> = (0..p.channels).map(|c| [0.2, 1.0, 5.0, 0.5, 2.0][c % 5]).collect();
        cal::equalize::apply(&mut rewritten, p, &scales).unwrap();
    }
    assert_ne!(rewritten, loaded.proto);
    let path = dir.path().join("equalised.onnx");
    std::fs::write(&path, prost::Message::encode_to_vec(&rewritten)).unwrap();
    let img = image::open(samples_dir().join("rocket.jpg")).unwrap().to_rgb8();
    let pre = tiny_input();
    let x = pre.to_nchw(&img);
    let (a, b) = (run(&model, &x), run(&path, &x));
    let range =
        a.iter().cloned().fold(f32::MIN, f32::max) - a.iter().cloned().fold(f32::MAX, f32::min);
    let diff = a.iter().zip(&b).map(|(p, q)| (p - q).abs()).fold(0.0, f32::max);
    eprintln!("equalised float model vs original: max diff {diff:e} of a range {range}");
    assert!(range > 0.0 && diff <= 1e-4 * range, "max diff {diff} of {range}");

    let images = calibration_folder(dir.path());
    let out = dir.path().join("tiny.int8.onnx");
    let m = calibrate_to(&model, &images, &out, Method::Mse).manifest;
    let recorded: Vec<_> =
        m.equalized.iter().map(|e| (e.producer.as_str(), e.consumer.as_str())).collect();
    assert_eq!(
        recorded,
        pairs.iter().map(|p| (p.producer.as_str(), p.consumer.as_str())).collect::<Vec<_>>()
    );
    let bound = cal::equalize::MAX_SCALE;
    assert!(
        m.equalized.iter().all(|e| e.range_spread >= 1.0
            && 1.0 / bound <= e.min_scale
            && e.min_scale <= 1.0
            && 1.0 <= e.max_scale
            && e.max_scale <= bound),
        "{:?}",
        m.equalized
    );
    let opts = CalibrationOptions { equalize: false, ..Default::default() };
    let plain =
        cal::calibrate(&model, images.to_str().unwrap(), &out, &opts, &mut |_, _, _| {}).unwrap();
    assert!(plain.manifest.equalized.is_empty());
    assert_ne!(plain.model_bytes, std::fs::read(&out).unwrap(), "the weights were rewritten");
}

#[test]
fn the_networks_ends_take_16_bit_activations_on_the_word_kernel() {
    use tract_onnx::pb::tensor_proto::DataType;
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let images = calibration_folder(dir.path());
    let out = dir.path().join("tiny.int8.onnx");
    let m = calibrate_to(&model, &images, &out, Method::Mse).manifest;
    // The convolution on the image and the output tail (the last one stays float).
    let mut wide: Vec<&str> =
        m.wide_activations.iter().flat_map(|w| w.nodes.iter().map(|n| n.as_str())).collect();
    wide.sort();
    assert_eq!(
        wide,
        [
            "pretrained.model.patch_embed.backbone.stem.conv",
            "refinenet.layer1.out_conv",
            "scratch.output_conv.0",
            "scratch.output_conv.2"
        ]
    );
    let int16 = m.tensors.iter().filter(|t| t.dtype == "int16").count();
    assert_eq!(int16, m.wide_activations.len(), "{:?}", m.tensors);
    assert!(m.activation_scheme.contains("int16"), "{}", m.activation_scheme);

    // In the file: ONNX Runtime's contrib-domain pair with an int16 zero point, declared.
    let bytes = std::fs::read(&out).unwrap();
    let file: tract_onnx::pb::ModelProto = prost::Message::decode(&bytes[..]).unwrap();
    let g = file.graph.as_ref().unwrap();
    let contrib: Vec<_> = g.node.iter().filter(|n| n.domain == "com.microsoft").collect();
    assert_eq!(contrib.len(), 2 * m.wide_activations.len());
    assert!(contrib.iter().all(|n| {
        let z = g.initializer.iter().find(|t| t.name == n.input[2]).unwrap();
        z.data_type == DataType::Int16 as i32
    }));
    assert!(file.opset_import.iter().any(|o| o.domain == "com.microsoft"));

    // On the integer kernels: every convolution lowered, the 16-bit ones on the word kernel
    // (x86 with AVX2) or NEON's two byte planes.
    let s = Session::load(&out, &SessionOptions { int8: Int8Path::Integer, ..Default::default() })
        .unwrap();
    let a16: usize =
        s.kernels().iter().filter(|k| k.kernel.contains("_a16")).map(|k| k.nodes).sum();
    assert_eq!(a16, wide.len(), "{:?}", s.kernels());

    // Without them: all 8-bit, and a different file.
    let opts = CalibrationOptions { wide_ends: false, ..Default::default() };
    let plain =
        cal::calibrate(&model, images.to_str().unwrap(), &out, &opts, &mut |_, _, _| {}).unwrap();
    assert!(plain.manifest.wide_activations.is_empty());
    assert!(plain.manifest.tensors.iter().all(|t| t.dtype != "int16"));
    assert_ne!(plain.model_bytes, bytes);
}

/// `--wide-weights`: the named convolution's weight goes into the file as int16 codes (ONNX
/// Runtime's contrib `QInt16` form), runs on the integer kernels as two int8 planes, and with
/// only that layer quantized its drift from fp32 is below the 8-bit weight's on every frame
/// set. A name that matches no convolution is an error.
#[test]
fn sixteen_bit_weights_run_on_the_integer_kernels_and_cut_a_layers_drift() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let images = calibration_folder(dir.path());
    // Every quantizable layer but the head's 3x3 after its up-sample stays float.
    let others = ["pretrained", "DA.", "refinenet", "conv_layer", "scratch.layer", "output_conv.0"];
    let plan = |wide: &[&str]| cal::plan::PlanOptions {
        exclude: others.iter().map(|s| s.to_string()).collect(),
        wide_weights: wide.iter().map(|s| s.to_string()).collect(),
        ..Default::default()
    };
    let fp32 = Session::load(&model, &SessionOptions::default()).unwrap();
    let frames: Vec<image::RgbImage> = std::fs::read_dir(&images)
        .unwrap()
        .map(|e| image::open(e.unwrap().path()).unwrap().to_rgb8())
        .collect();
    let mut drifts = vec![];
    for wide in [&[][..], &["scratch.output_conv.2"][..]] {
        let out = dir.path().join(format!("tiny.w{}.onnx", 8 + 8 * wide.len()));
        let opts = CalibrationOptions { plan: plan(wide), ..Default::default() };
        let c = cal::calibrate(&model, images.to_str().unwrap(), &out, &opts, &mut |_, _, _| {})
            .expect("calibrate");
        assert_eq!(c.manifest.quantized_nodes, ["scratch.output_conv.2"]);
        assert_eq!(c.manifest.wide_weight_nodes.len(), wide.len());
        assert_eq!(c.manifest.weight_scheme.contains("int16"), !wide.is_empty());
        std::fs::write(&out, &c.model_bytes).unwrap();
        let s = Session::load(&out, &SessionOptions::default()).unwrap();
        if s.int8_isa.is_some() {
            assert_eq!((s.int8.convs, s.int8.wide_weight_convs), (1, wide.len()), "{:?}", s.int8);
        }
        let total: f64 = frames
            .iter()
            .map(|f| {
                let (a, b) = (fp32.infer(f).unwrap(), s.infer(f).unwrap());
                edge_depth_metrics::drift(&a, &b, &cal::sensitivity::scan_options())
                    .unwrap()
                    .abs_rel
            })
            .sum();
        drifts.push(total / frames.len() as f64);
    }
    eprintln!(
        "output_conv.2 alone: drift with 8-bit weights {:.6}, 16-bit {:.6}",
        drifts[0], drifts[1]
    );
    assert!(drifts[1] < 0.8 * drifts[0], "{drifts:?}");
    let opts = CalibrationOptions { plan: plan(&["no_such_conv"]), ..Default::default() };
    let e = cal::calibrate(
        &model,
        images.to_str().unwrap(),
        &dir.path().join("x.onnx"),
        &opts,
        &mut |_, _, _| {},
    )
    .err()
    .unwrap();
    assert!(e.to_string().contains("--wide-weights no_such_conv"), "{e}");
}

/// `--weight-bits 6`: every quantized weight but those of the layers reading 16-bit activations
/// (the words step runs them whatever their weights) becomes int8 codes within +-32 (a standard
/// QDQ file), each channel reaching +-32; the manifest names the layers; the session runs them
/// as 6-bit products, on AVX2 without VNNI on the byte-pair step, with the same bits as the
/// scalar reference; and the coarser weights drift more from fp32 than 8-bit ones.
#[test]
fn six_bit_weights_are_standard_int8_codes_and_run_exactly_on_the_byte_step() {
    use edge_depth_runtime::quantized::Isa;
    use tract_onnx::pb::tensor_proto::DataType;
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let images = calibration_folder(dir.path());
    let calibrate = |six_bit_weights: bool, out: &Path| {
        let plan = cal::plan::PlanOptions { six_bit_weights, ..Default::default() };
        // Every layer 6-bit (no layer back to 8 bits by its output error): the kernels' test.
        let opts =
            CalibrationOptions { plan, six_bit_max_error: f64::INFINITY, ..Default::default() };
        let c = cal::calibrate(&model, images.to_str().unwrap(), out, &opts, &mut |_, _, _| {})
            .expect("calibrate");
        std::fs::write(out, &c.model_bytes).unwrap();
        c.manifest
    };
    let (six, eight) = (dir.path().join("tiny.w6.onnx"), dir.path().join("tiny.w8.onnx"));
    let m = calibrate(true, &six);
    calibrate(false, &eight);
    let wide_readers: Vec<&String> = m.wide_activations.iter().flat_map(|w| &w.nodes).collect();
    assert!(!wide_readers.is_empty());
    let expected: Vec<&String> =
        m.quantized_nodes.iter().filter(|n| !wide_readers.contains(n)).collect();
    assert_eq!(m.six_bit_weight_nodes.iter().collect::<Vec<_>>(), expected);
    assert!(m.weight_scheme.contains("6 bits"), "{}", m.weight_scheme);

    // In the file: every int8 weight (the inputs of a DequantizeLinear with an axis) within
    // +-32, and the largest code of each channel at 32.
    let file: tract_onnx::pb::ModelProto =
        prost::Message::decode(&std::fs::read(&six).unwrap()[..]).unwrap();
    let g = file.graph.as_ref().unwrap();
    let mut weights = 0;
    for n in g.node.iter().filter(|n| n.op_type == "DequantizeLinear" && n.input[0].ends_with("_6"))
    {
        let t = g.initializer.iter().find(|t| t.name == n.input[0]).unwrap();
        assert_eq!(t.data_type, DataType::Int8 as i32, "{}", t.name);
        let codes: Vec<i8> = t.raw_data.iter().map(|&b| b as i8).collect();
        assert!(codes.iter().all(|c| c.unsigned_abs() <= 32), "{}", t.name);
        assert!(codes.iter().any(|c| c.unsigned_abs() == 32), "{}", t.name);
        weights += 1;
    }
    assert!(weights >= expected.len() - 1 && weights <= expected.len(), "{weights} weights");

    let load = |path: &Path, kernels: Option<Isa>| {
        Session::load(
            path,
            &SessionOptions { int8: Int8Path::Integer, kernels, ..Default::default() },
        )
        .unwrap()
    };
    let s = load(&six, None);
    assert_eq!(s.int8.six_bit_weight_products, expected.len(), "{:?}", s.int8);
    assert!(s.arithmetic().contains("with 6-bit weights"), "{}", s.arithmetic());
    if s.isa == Isa::Avx2 {
        for k in s.kernels().iter().filter(|k| k.op.starts_with("EdgeDepthInt8")) {
            assert!(k.kernel.contains("_bytes") || k.kernel.contains("_a16"), "{k:?}");
        }
    }
    let reference = load(&six, Some(Isa::Portable));
    let fp32 = Session::load(&model, &SessionOptions::default()).unwrap();
    let eight = load(&eight, None);
    let (mut d6, mut d8, mut identical, mut frames) = (0.0, 0.0, 0, 0);
    for e in std::fs::read_dir(&images).unwrap() {
        let frame = image::open(e.unwrap().path()).unwrap().to_rgb8();
        let got = s.infer(&frame).unwrap();
        let want = reference.infer(&frame).unwrap();
        // The int8 products are the same integers; the float ops between them (attention,
        // norms, resize) differ by summation order between families, so now and then a
        // last-bit change crosses a rounding boundary and moves one code downstream (the 8-bit
        // file does the same, measured: 1 frame in 16 at 1.3e-3 of the range). So: most
        // frames bit for bit, every frame within 5e-3 of the range.
        let range = want.inverse.iter().fold(0f32, |m, &v| m.max(v.abs()));
        let worst =
            got.inverse.iter().zip(&want.inverse).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        assert!(
            worst <= 5e-3 * range,
            "{} against the reference kernels: {worst} of {range}",
            s.isa
        );
        identical += usize::from(worst == 0.0);
        frames += 1;
        let f = fp32.infer(&frame).unwrap();
        let opts = cal::sensitivity::scan_options();
        d6 += edge_depth_metrics::drift(&f, &got, &opts).unwrap().abs_rel;
        d8 += edge_depth_metrics::drift(&f, &eight.infer(&frame).unwrap(), &opts).unwrap().abs_rel;
    }
    assert!(2 * identical > frames, "{identical} of {frames} frames bit for bit on {}", s.isa);
    eprintln!("drift from fp32 (sum over the frames): 6-bit weights {d6:.5}, 8-bit {d8:.5}");
    assert!(d6 > d8, "6-bit {d6} vs 8-bit {d8}");
}

/// `--weight-bits 6 --max-drift`: the scan starts from 6-bit weights and can step a layer back
/// to 8 bits (timed in an all-8-bit plan) before 16-bit weights or float; the written file's
/// 6-bit layers are the manifest's, the 8-bit ones the scan's, and it meets the bound it
/// reports on the held-out frames.
#[test]
fn max_drift_on_six_bit_weights_steps_layers_back_to_eight_bits_first() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let images = calibration_folder(dir.path());
    let out = dir.path().join("tiny.w6.mixed.onnx");
    let opts = |max_drift| CalibrationOptions {
        method: Method::Percentile,
        max_drift: Some(max_drift),
        plan: cal::plan::PlanOptions { six_bit_weights: true, ..Default::default() },
        six_bit_max_error: f64::INFINITY,
        ..Default::default()
    };
    let probe = cal::calibrate(
        &model,
        images.to_str().unwrap(),
        &out,
        &opts(f64::INFINITY),
        &mut |_, _, _| {},
    )
    .expect("calibrate");
    let r = probe.manifest.sensitivity.clone().unwrap();
    let six: Vec<&String> = probe.manifest.six_bit_weight_nodes.iter().collect();
    assert!(!six.is_empty());
    // Every 6-bit layer was timed with 8-bit weights; the others have no such time.
    for l in &r.per_layer {
        assert_eq!(l.eight_bit_ms > 0.0, six.contains(&&l.node), "{l:?}");
    }
    // The steps are priced with fixed times (`--layer-times`), so that the choice does not
    // depend on how loaded this machine is: 8-bit weights cost a twentieth of float.
    let mut priced = probe.manifest.clone();
    for l in &mut priced.sensitivity.as_mut().unwrap().per_layer {
        l.int8_ms = 1.0;
        l.eight_bit_ms = if six.contains(&&l.node) { 1.05 } else { 0.0 };
        l.wide_ms = if l.wide_ms > 0.0 { 1.5 } else { 0.0 };
        l.float_ms = 2.0;
    }
    let times_path = dir.path().join("priced.manifest.json");
    std::fs::write(&times_path, serde_json::to_vec(&priced).unwrap()).unwrap();
    let given = cal::sensitivity::GivenTimes::from_manifest(&times_path).unwrap();
    let target = r.all_int8_drift / 2.0;
    let priced_opts =
        |max_drift| CalibrationOptions { layer_times: Some(given.clone()), ..opts(max_drift) };
    let c = cal::calibrate(
        &model,
        images.to_str().unwrap(),
        &out,
        &priced_opts(target),
        &mut |_, _, _| {},
    )
    .expect("calibrate");
    let s = c.manifest.sensitivity.clone().unwrap();
    assert_eq!(s.times_from.as_deref(), Some(times_path.to_str().unwrap()));
    for l in &s.per_layer {
        assert_eq!((l.int8_ms, l.float_ms), (1.0, 2.0), "{l:?}");
    }
    eprintln!(
        "6-bit all {:.5} -> {:.5}: {} back to 8 bits, {} to 16-bit weights, {} float; steps {:?}",
        s.all_int8_drift,
        s.final_drift,
        s.eight_bit_weights.len(),
        s.widened_weights.len(),
        s.kept_float.len(),
        s.steps
    );
    assert!(s.met && s.final_drift <= target, "{s:?}");
    assert!(s.steps.iter().any(|st| st.to == "8-bit weights"), "{:?}", s.steps);
    // In the file: the layers at 8 bits are exactly the scan's (codes past +-32), the 6-bit
    // ones the manifest's.
    let written: tract_onnx::pb::ModelProto = prost::Message::decode(&c.model_bytes[..]).unwrap();
    let g = written.graph.as_ref().unwrap();
    for node in &c.manifest.quantized_nodes {
        let n = g.node.iter().find(|n| &n.name == node).unwrap();
        let dq = g.node.iter().find(|d| d.output.first() == n.input.get(1)).unwrap();
        let codes = g.initializer.iter().find(|t| t.name == dq.input[0]).unwrap();
        let widest = codes.raw_data.iter().map(|&b| (b as i8).unsigned_abs()).max().unwrap();
        let six_bit = c.manifest.six_bit_weight_nodes.contains(node);
        if codes.data_type == tract_onnx::pb::tensor_proto::DataType::Int8 as i32 {
            assert_eq!(widest <= 32, six_bit, "{node}: widest code {widest}");
        }
        if s.eight_bit_weights.contains(node) {
            assert!(!six_bit && widest > 32, "{node}");
        }
    }
}

/// `--layer-times` from a manifest that cannot price the scan: one without a scan, one of
/// another model (a layer missing), or without `--max-drift`: each a clear error naming the file.
#[test]
fn layer_times_that_cannot_price_the_scan_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let images = calibration_folder(dir.path());
    let out = dir.path().join("tiny.int8.onnx");
    let plain = cal::calibrate(
        &model,
        images.to_str().unwrap(),
        &out,
        &CalibrationOptions::default(),
        &mut |_, _, _| {},
    )
    .unwrap();
    let no_scan = dir.path().join("no-scan.manifest.json");
    std::fs::write(&no_scan, serde_json::to_vec(&plain.manifest).unwrap()).unwrap();
    let e = cal::sensitivity::GivenTimes::from_manifest(&no_scan).unwrap_err().to_string();
    assert!(e.contains("no-scan.manifest.json") && e.contains("--max-drift"), "{e}");

    let probe_opts = CalibrationOptions { max_drift: Some(f64::INFINITY), ..Default::default() };
    let probe =
        cal::calibrate(&model, images.to_str().unwrap(), &out, &probe_opts, &mut |_, _, _| {})
            .unwrap();
    let mut other = probe.manifest.clone();
    let dropped = other.sensitivity.as_mut().unwrap().per_layer.remove(0).node;
    let other_path = dir.path().join("other.manifest.json");
    std::fs::write(&other_path, serde_json::to_vec(&other).unwrap()).unwrap();
    let given = cal::sensitivity::GivenTimes::from_manifest(&other_path).unwrap();
    let opts = CalibrationOptions { layer_times: Some(given.clone()), ..probe_opts.clone() };
    let e = cal::calibrate(&model, images.to_str().unwrap(), &out, &opts, &mut |_, _, _| {})
        .err()
        .expect("a layer without times")
        .to_string();
    assert!(e.contains("other.manifest.json") && e.contains(&dropped), "{e}");

    let opts = CalibrationOptions { layer_times: Some(given), ..Default::default() };
    let e = cal::calibrate(&model, images.to_str().unwrap(), &out, &opts, &mut |_, _, _| {})
        .err()
        .expect("times without a scan")
        .to_string();
    assert!(e.contains("other.manifest.json") && e.contains("--max-drift"), "{e}");

    let mut negative = probe.manifest.clone();
    negative.sensitivity.as_mut().unwrap().per_layer[0].float_ms = -1.0;
    let negative_path = dir.path().join("negative.manifest.json");
    std::fs::write(&negative_path, serde_json::to_vec(&negative).unwrap()).unwrap();
    let e = cal::sensitivity::GivenTimes::from_manifest(&negative_path).unwrap_err().to_string();
    assert!(e.contains("negative.manifest.json") && e.contains(">= 0"), "{e}");
}
