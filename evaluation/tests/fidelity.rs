//! Int8 fidelity of the shipped trained model under the default calibration, by the protocol of
//! the fidelity issue in small: street scenes rendered in KITTI layout, `calibrate` on the
//! training drives, drift against fp32 on the held-out drives as `eval` scores it.

use std::path::{Path, PathBuf};

use edge_depth_calibration::{self as cal, range::ActivationScheme, Method};
use edge_depth_eval::dataset::{DatasetSpec, GtSource};
use edge_depth_eval::evaluate::{evaluate, parse_shifts, EvalConfig};
use edge_depth_eval::metrics::Metrics;
use edge_depth_eval::shift::style::StyleChoice;
use edge_depth_models::{self as models, Config, Weights};
use edge_depth_scenes::dataset::{write_dataset, DatasetConfig};

fn trained_tiny(dir: &Path) -> PathBuf {
    let weights = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/weights/tiny.safetensors");
    let built =
        models::build(&Config::tiny(), Weights::from_safetensors(&weights).unwrap(), "x").unwrap();
    let path = dir.join("tiny-trained.onnx");
    std::fs::write(&path, models::encode(&built.model)).unwrap();
    path
}

fn calibrate(
    fp32: &Path,
    images: &str,
    out: &Path,
    scheme: ActivationScheme,
    method: Method,
) -> cal::Calibrated {
    // The 8-bit schemes, compared without the 16-bit ends (the last check adds them).
    let opts = cal::CalibrationOptions {
        activations: scheme,
        method,
        threads: 2,
        wide_ends: false,
        ..Default::default()
    };
    calibrate_with(fp32, images, out, &opts)
}

fn calibrate_with(
    fp32: &Path,
    images: &str,
    out: &Path,
    opts: &cal::CalibrationOptions,
) -> cal::Calibrated {
    let c = cal::calibrate(fp32, images, out, opts, &mut |_, _, _| {}).unwrap();
    std::fs::write(out, &c.model_bytes).unwrap();
    c
}

fn config(model: &Path, root: &Path, gt: GtSource, gt_below_max: bool) -> EvalConfig {
    EvalConfig {
        gt_below_max,
        model: model.to_path_buf(),
        reference: None,
        dataset: DatasetSpec::Kitti {
            root: root.to_path_buf(),
            split: root.join("test_files.txt"),
            gt,
        },
        shifts: parse_shifts("none").unwrap(),
        threads: 2,
        size: None,
        style_model: None,
        style: StyleChoice::Cycle,
        max_frames: None,
        attention: Default::default(),
        pictures: None,
    }
}

/// Drift of `model` against `fp32` on the held-out drives (no texture shift).
fn drift(model: &Path, fp32: &Path, root: &Path) -> Metrics {
    let cfg = EvalConfig {
        reference: Some(fp32.to_path_buf()),
        ..config(model, root, GtSource::Velodyne, false)
    };
    let report = evaluate(&cfg, &mut |_, _| {}).unwrap();
    let row = report.rows.iter().find(|r| r.precision == "int8").expect("an int8 row");
    row.drift.as_ref().unwrap().vs_reference
}

#[test]
fn unsigned_codes_for_non_negative_tensors_cut_the_trained_models_drift() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("scenes");
    let scenes = DatasetConfig {
        train_sequences: 4,
        frames_per_sequence: 4,
        test_sequences: 2,
        test_frames_per_sequence: 8,
        seed: 7,
        ..Default::default()
    };
    write_dataset(&scenes, &root, &|_, _| {}).unwrap();
    let fp32 = trained_tiny(dir.path());
    // The dense maps scored by Monodepth2's uncropped protocol and by the training script's rule
    // (ground truth below 80 m only): PyTorch's 0.156 on the full held-out set is the second
    // (BENCHMARKS.md), and both come from one set of depth maps here.
    let score = |below: bool| {
        let r =
            evaluate(&config(&fp32, &root, GtSource::Benchmark, below), &mut |_, _| {}).unwrap();
        r.rows[0].gt.unwrap()
    };
    let (all, below) = (score(false), score(true));
    eprintln!(
        "fp32 dense abs_rel: every gt > 0 {:.4}, gt below 80 m {:.4}",
        all.abs_rel, below.abs_rel
    );
    assert!(below.abs_rel < all.abs_rel && below.abs_rel > 0.5 * all.abs_rel, "{below:?} {all:?}");
    let images = format!("{}/*/*_drive_0*_sync/image_02/data/*.png", root.display());

    let sym = dir.path().join("symmetric.onnx");
    let auto = dir.path().join("auto.onnx");
    let s = calibrate(&fp32, &images, &sym, ActivationScheme::Symmetric, Method::Mse).manifest;
    let a = calibrate(&fp32, &images, &auto, ActivationScheme::Auto, Method::Mse).manifest;
    assert!(s.tensors.iter().all(|t| t.dtype == "int8" && t.zero_point == 0));
    // ReLU outputs (and the image, in [0, 1]) go unsigned with zero point 0, GELU outputs
    // (min -0.17) with a small one; LayerNorm outputs stay symmetric int8.
    let unsigned: Vec<_> = a.tensors.iter().filter(|t| t.dtype == "uint8").collect();
    assert!(unsigned.len() >= 30, "{} of {} tensors uint8", unsigned.len(), a.tensors.len());
    assert!(unsigned.iter().all(|t| -t.min <= 0.5 * t.max && (0..=255).contains(&t.zero_point)));
    assert!(unsigned.iter().any(|t| t.min == 0.0 && t.zero_point == 0));
    assert!(unsigned.iter().any(|t| t.min < 0.0 && t.zero_point > 0));
    assert!(a.tensors.iter().any(|t| t.dtype == "int8" && t.name.contains("norm1")));
    assert!(a.activation_scheme.contains("uint8"), "{}", a.activation_scheme);
    assert!(a.bias_corrected_nodes.is_empty(), "bias correction is opt-in");
    // A glob over several drives, whose file stems repeat: every frame is recorded by its own
    // file and hash.
    let files: std::collections::HashSet<&str> =
        a.calibration_frames.iter().map(|f| f.path.as_str()).collect();
    assert_eq!(files.len(), a.calibration_frames.len(), "{:?}", a.calibration_frames);
    assert!(
        a.calibration_frames.iter().all(|f| Path::new(&f.path).is_file() && f.sha256.len() == 64),
        "{:?}",
        a.calibration_frames
    );
    assert_eq!(a.equalized.len(), 3, "{:?}", a.equalized);

    let (ds, da) = (drift(&sym, &fp32, &root), drift(&auto, &fp32, &root));
    eprintln!("drift abs_rel: symmetric {:.5}, auto {:.5}", ds.abs_rel, da.abs_rel);
    assert!(da.abs_rel < 0.95 * ds.abs_rel, "auto {:?} vs symmetric {:?}", da, ds);
    assert!(da.a1 >= 0.99, "{da:?}");

    // Range equalisation (the default) against none: 10-20% less drift on the two render
    // sets, `scripts/eval-trained`'s held-out set and Middlebury (BENCHMARKS.md); on this small
    // set the two are within 1-2% of each other, so the test asks for no loss beyond that.
    let plain = dir.path().join("not-equalised.onnx");
    let opts = cal::CalibrationOptions {
        equalize: false,
        wide_ends: false,
        threads: 2,
        ..Default::default()
    };
    calibrate_with(&fp32, &images, &plain, &opts);
    let dp = drift(&plain, &fp32, &root);
    eprintln!("drift abs_rel: not equalised {:.5}", dp.abs_rel);
    assert!(da.abs_rel < 1.05 * dp.abs_rel, "equalised {da:?} vs not {dp:?}");

    // Bias correction (opt-in): every plain convolution's bias absorbs its mean error, written
    // as a new initializer the Conv reads; the file runs and drifts about as much.
    let corrected = dir.path().join("corrected.onnx");
    let opts = cal::CalibrationOptions {
        bias_correction: true,
        wide_ends: false,
        threads: 2,
        ..Default::default()
    };
    let c = calibrate_with(&fp32, &images, &corrected, &opts);
    let b = &c.manifest;
    assert!(b.bias_corrected_nodes.len() >= 60, "{}", b.bias_corrected_nodes.len());
    assert!(b.bias_corrected_nodes.iter().all(|n| b.quantized_nodes.contains(n)));
    let proto: tract_onnx::pb::ModelProto = prost::Message::decode(&c.model_bytes[..]).unwrap();
    let reads = proto
        .graph
        .unwrap()
        .node
        .iter()
        .filter(|n| {
            n.op_type == "Conv" && n.input.get(2).is_some_and(|b| b.ends_with("_bias_corrected"))
        })
        .count();
    assert_eq!(reads, b.bias_corrected_nodes.len());
    let db = drift(&corrected, &fp32, &root);
    eprintln!("drift abs_rel: bias-corrected {:.5}", db.abs_rel);
    assert!(db.abs_rel < 1.25 * da.abs_rel && db.a1 >= 0.99, "{db:?} vs {da:?}");

    // Entropy (KL) calibration: it drifted 0.39-0.52 abs_rel here, clipping ReLU outputs to a
    // tenth of their range because of their zeros and the input image because its histogram is
    // a comb of 8-bit values. The zeros are left out of the search now, and the image falls back
    // to mse, which the manifest says.
    let entropy = dir.path().join("entropy.onnx");
    let e = calibrate(&fp32, &images, &entropy, ActivationScheme::Auto, Method::Entropy).manifest;
    let image = e.tensors.iter().find(|t| t.name == "image").unwrap();
    assert!(image.note.as_deref().is_some_and(|n| n.contains("comb")), "{image:?}");
    assert!(image.threshold > 0.9 * image.max, "{image:?}");
    let relu = e.tensors.iter().find(|t| t.name == "level1.relu").unwrap();
    assert!(relu.note.is_none() && relu.threshold > 0.5 * relu.max, "{relu:?}");
    let de = drift(&entropy, &fp32, &root);
    eprintln!("drift abs_rel: entropy {:.5}", de.abs_rel);
    assert!(de.abs_rel < 3.0 * da.abs_rel && de.a1 >= 0.99, "{de:?}");

    // The default: the convolutions at the two ends on 16-bit activations. On the sets
    // they cut drift by 20-35% (BENCHMARKS.md); on this small set 0.00498 -> 0.00380 (Zen 3),
    // and the test asks for more than 8%.
    let wide = dir.path().join("wide-ends.onnx");
    let opts = cal::CalibrationOptions { threads: 2, ..Default::default() };
    let w = calibrate_with(&fp32, &images, &wide, &opts).manifest;
    assert_eq!(w.wide_activations.len(), 4, "{:?}", w.wide_activations);
    let dw = drift(&wide, &fp32, &root);
    eprintln!("drift abs_rel: 16-bit ends {:.5}", dw.abs_rel);
    assert!(dw.abs_rel < 0.92 * da.abs_rel && dw.a1 >= 0.99, "{dw:?} vs {da:?}");

    // Weight codes by each layer's output error (GPTQ, the default) against each weight to its
    // nearest code: less drift on the held-out drives (the sets: 8-17% with 8-bit
    // weights, 25-35% with 6-bit ones; here 0.00460 -> 0.00380 and 0.00695 -> 0.00567 on Zen 3),
    // every layer with enough samples rounded so, its output error on the calibration frames
    // at most nearest's.
    assert_eq!(w.weight_rounding, "gptq");
    let by_gptq: Vec<_> = w.rounded_weights.iter().filter(|l| l.rounding == "gptq").collect();
    assert!(by_gptq.len() * 2 > w.quantized_nodes.len(), "{:?}", w.rounded_weights);
    // (Nearest is kept where it does better, so no layer is worse; some come out level.)
    assert!(by_gptq.iter().all(|l| l.output_error_vs_nearest <= 1.0), "{by_gptq:?}");
    let better = by_gptq.iter().filter(|l| l.output_error_vs_nearest < 0.5).count();
    assert!(better * 3 > by_gptq.len() * 2, "{by_gptq:?}");
    let nearest = |six_bit_weights: bool, out: &Path| {
        let opts = cal::CalibrationOptions {
            threads: 2,
            weight_rounding: cal::WeightRounding::Nearest,
            plan: cal::plan::PlanOptions { six_bit_weights, ..Default::default() },
            ..Default::default()
        };
        let m = calibrate_with(&fp32, &images, out, &opts).manifest;
        assert_eq!(m.weight_rounding, "nearest");
        assert!(m.rounded_weights.is_empty());
        drift(out, &fp32, &root)
    };
    let dn = nearest(false, &dir.path().join("nearest.onnx"));
    eprintln!("drift abs_rel: 8-bit weights, nearest {:.5}, gptq {:.5}", dn.abs_rel, dw.abs_rel);
    assert!(dw.abs_rel < dn.abs_rel, "gptq {dw:?} vs nearest {dn:?}");
    let six = dir.path().join("six-bit.onnx");
    let opts = cal::CalibrationOptions {
        threads: 2,
        plan: cal::plan::PlanOptions { six_bit_weights: true, ..Default::default() },
        ..Default::default()
    };
    let m6 = calibrate_with(&fp32, &images, &six, &opts).manifest;
    let (d6, d6n) = (drift(&six, &fp32, &root), nearest(true, &dir.path().join("six-near.onnx")));
    eprintln!("drift abs_rel: 6-bit weights, nearest {:.5}, gptq {:.5}", d6n.abs_rel, d6.abs_rel);
    assert!(d6.abs_rel < 0.9 * d6n.abs_rel && d6.a1 >= 0.99, "gptq {d6:?} vs nearest {d6n:?}");
    // The layers whose 6-bit output error is above the bound took 8-bit weights: the manifest
    // names them, each with its measured error, and the rest stayed 6-bit.
    let error_of = |node: &String, bits| {
        m6.rounded_weights
            .iter()
            .find(|l| &l.node == node && l.weight_bits == bits)
            .map(|l| l.relative_output_error)
    };
    assert!(!m6.eight_bit_by_error.is_empty() && !m6.six_bit_weight_nodes.is_empty());
    for node in &m6.eight_bit_by_error {
        assert!(error_of(node, 6).unwrap() > cal::SIX_BIT_MAX_ERROR, "{node}");
        assert!(!m6.six_bit_weight_nodes.contains(node), "{node}");
    }
    for node in &m6.six_bit_weight_nodes {
        assert!(error_of(node, 6).unwrap_or(0.0) <= cal::SIX_BIT_MAX_ERROR, "{node}");
    }
}
