//! Golden tests of the Monodepth2 metric protocol on inputs small enough to work out by hand.

use edge_depth_eval::metrics::Error;
use edge_depth_eval::metrics::{
    compute, drift, evaluate_image, garg_crop, metric_delta, EvalOptions, GtMap, Metrics,
};
use edge_depth_runtime::postprocess::DepthMap;

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

fn assert_metrics(got: &Metrics, want: &Metrics, tol: f64) {
    let (g, w) = (got.to_array(), want.to_array());
    for (i, name) in ["abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"].iter().enumerate()
    {
        assert!(close(g[i], w[i], tol), "{name}: got {}, want {} (all: {got:?})", g[i], w[i]);
    }
}

fn exact_zero(m: &Metrics) {
    assert_eq!((m.abs_rel, m.sq_rel, m.rmse, m.rmse_log), (0.0, 0.0, 0.0, 0.0), "{m:?}");
    assert_eq!((m.a1, m.a2, m.a3), (1.0, 1.0, 1.0), "{m:?}");
}

fn no_crop() -> EvalOptions {
    EvalOptions { garg_crop: false, ..EvalOptions::default() }
}

#[test]
fn defaults_are_monodepth2() {
    let o = EvalOptions::default();
    assert_eq!((o.min_depth, o.max_depth, o.garg_crop, o.median_scaling), (1e-3, 80.0, true, true));
}

#[test]
fn compute_by_hand() {
    // pairs (g, p): (1,2) (2,2) (4,2) (3,2) (5,4)
    // |g-p|/g  = 1, 0, 1/2, 1/3, 1/5
    // (g-p)^2/g = 1, 0, 1, 1/3, 1/5
    // (g-p)^2  = 1, 0, 4, 1, 1
    // ln g - ln p = -ln2, 0, ln2, ln1.5, ln1.25
    // max(g/p,p/g) = 2, 1, 2, 1.5, 1.25 (exactly 1.25: not < 1.25)
    let gt = [1.0f32, 2.0, 4.0, 3.0, 5.0];
    let pred = [2.0f32, 2.0, 2.0, 2.0, 4.0];
    let l2 = 2f64.ln();
    let want = Metrics {
        abs_rel: (1.0 + 0.0 + 0.5 + 1.0 / 3.0 + 0.2) / 5.0,
        sq_rel: (1.0 + 0.0 + 1.0 + 1.0 / 3.0 + 0.2) / 5.0,
        rmse: (7.0f64 / 5.0).sqrt(),
        rmse_log: ((2.0 * l2 * l2 + 1.5f64.ln().powi(2) + 1.25f64.ln().powi(2)) / 5.0).sqrt(),
        a1: 1.0 / 5.0, // only 1
        a2: 3.0 / 5.0, // 1, 1.5, 1.25 < 1.5625
        a3: 3.0 / 5.0, // 2 is not < 1.953125
    };
    assert_metrics(&compute(&gt, &pred), &want, 1e-12);

    // 1.9 < 1.953125 counts for a3 only.
    let m = compute(&[1.9], &[1.0]);
    assert_eq!((m.a1, m.a2, m.a3), (0.0, 0.0, 1.0));
}

#[test]
fn compute_is_symmetric_in_thresholds_and_empty_is_nan() {
    let m = compute(&[2.0], &[1.0]);
    let n = compute(&[1.0], &[2.0]);
    assert_eq!((m.a1, m.a2, m.a3), (n.a1, n.a2, n.a3));
    assert!(compute(&[], &[]).abs_rel.is_nan());
}

#[test]
fn mean_and_delta() {
    let a =
        Metrics { abs_rel: 0.1, sq_rel: 1.0, rmse: 4.0, rmse_log: 0.2, a1: 0.9, a2: 0.95, a3: 1.0 };
    let b =
        Metrics { abs_rel: 0.3, sq_rel: 2.0, rmse: 6.0, rmse_log: 0.4, a1: 0.7, a2: 0.85, a3: 0.9 };
    let m = Metrics::mean(&[a, b]);
    assert_metrics(
        &m,
        &Metrics {
            abs_rel: 0.2,
            sq_rel: 1.5,
            rmse: 5.0,
            rmse_log: 0.3,
            a1: 0.8,
            a2: 0.9,
            a3: 0.95,
        },
        1e-15,
    );
    let d = metric_delta(&a, &b);
    assert_metrics(
        &d,
        &Metrics {
            abs_rel: 0.2,
            sq_rel: 1.0,
            rmse: 2.0,
            rmse_log: 0.2,
            a1: -0.2,
            a2: -0.1,
            a3: -0.1,
        },
        1e-15,
    );
    assert!(Metrics::mean(&[]).rmse.is_nan());
    // Averaging is per image, not per pixel: the same as a plain field mean whatever the counts.
    assert_eq!(Metrics::mean(&[a]), a);
}

#[test]
fn serde_field_names() {
    let a =
        Metrics { abs_rel: 0.1, sq_rel: 1.0, rmse: 4.0, rmse_log: 0.2, a1: 0.9, a2: 0.95, a3: 1.0 };
    let v = serde_json::to_value(a).unwrap();
    let mut keys: Vec<_> = v.as_object().unwrap().keys().cloned().collect();
    keys.sort();
    assert_eq!(keys, ["a1", "a2", "a3", "abs_rel", "rmse", "rmse_log", "sq_rel"]);
    let back: Metrics = serde_json::from_value(v).unwrap();
    assert_eq!(back, a);
}

#[test]
fn crop_on_kitti_size() {
    // int(0.40810811*375) = int(153.04) = 153, int(0.99189189*375) = int(371.96) = 371,
    // int(0.03594771*1242) = int(44.65) = 44, int(0.96405229*1242) = int(1197.35) = 1197.
    assert_eq!(garg_crop(1242, 375), (153..371, 44..1197));
    // 10x10: rows int(4.08)=4 .. int(9.92)=9, cols int(0.36)=0 .. int(9.64)=9
    assert_eq!(garg_crop(10, 10), (4..9, 0..9));
}

#[test]
fn crop_boundaries_on_kitti_size() {
    let (w, h) = (1242usize, 375usize);
    let mut depth = vec![0.0f32; w * h];
    // Just outside and just inside each edge of the crop.
    let probes = [
        (152, 600, false),
        (153, 600, true),
        (370, 600, true),
        (371, 600, false),
        (200, 43, false),
        (200, 44, true),
        (200, 1196, true),
        (200, 1197, false),
    ];
    for &(r, c, _) in &probes {
        depth[r * w + c] = 10.0;
    }
    let gt = GtMap::new("probe", w, h, depth).unwrap();
    let pred = DepthMap::new(w, h, vec![0.1; w * h]).unwrap();
    let e = evaluate_image(&gt, &pred, &EvalOptions::default()).unwrap();
    assert_eq!(e.valid, probes.iter().filter(|p| p.2).count());

    // The full crop of a dense map.
    let gt = GtMap::new("dense", w, h, vec![10.0; w * h]).unwrap();
    let e = evaluate_image(&gt, &pred, &EvalOptions::default()).unwrap();
    assert_eq!(e.valid, (371 - 153) * (1197 - 44));
    assert_eq!(e.ratio, 1.0);
    exact_zero(&e.metrics);
}

#[test]
fn depth_range_validity() {
    // 10x10 crop is rows 4..9, cols 0..9: put values on row 5.
    let (w, h) = (10, 10);
    let mut depth = vec![0.0f32; w * h];
    let vals = [1e-3f32, 2e-3, 79.9, 80.0, 100.0, -1.0];
    for (c, v) in vals.iter().enumerate() {
        depth[5 * w + c] = *v;
    }
    depth[2 * w + 3] = 5.0; // row 2 is outside the crop
    let gt = GtMap::new("range", w, h, depth).unwrap();
    let pred = DepthMap::new(w, h, vec![1.0; w * h]).unwrap();
    let e = evaluate_image(&gt, &pred, &EvalOptions::default()).unwrap();
    assert_eq!(e.valid, 2, "only 2e-3 and 79.9 are inside (1e-3, 80)");
    // Without the crop (Monodepth2's non-eigen splits) every gt > 0 counts, even beyond 80.
    let e = evaluate_image(&gt, &pred, &no_crop()).unwrap();
    assert_eq!(e.valid, 6);
}

#[test]
fn median_scaling_by_hand() {
    // No crop, 3x1: gt 2, 4, 6; predicted depth 1, 2, 3 (inverse 1, 0.5, 1/3).
    // ratio = median(gt) / median(pred) = 4 / 2 = 2, so the scaled prediction equals gt.
    let gt = GtMap::new("median", 3, 1, vec![2.0, 4.0, 6.0]).unwrap();
    let pred = DepthMap::new(3, 1, vec![1.0, 0.5, 1.0 / 3.0]).unwrap();
    let e = evaluate_image(&gt, &pred, &no_crop()).unwrap();
    assert!(close(e.ratio, 2.0, 1e-6), "{}", e.ratio);
    assert!(e.metrics.abs_rel < 1e-6 && e.metrics.a1 == 1.0, "{:?}", e.metrics);

    // Even count: median(gt 1, 3) = 2, median(pred 1, 1) = 1 -> ratio 2, pred 2, 2.
    // abs_rel = (1/1 + 1/3) / 2 = 2/3; rmse = sqrt((1 + 1)/2) = 1.
    let gt = GtMap::new("even", 2, 1, vec![1.0, 3.0]).unwrap();
    let pred = DepthMap::new(2, 1, vec![1.0, 1.0]).unwrap();
    let e = evaluate_image(&gt, &pred, &no_crop()).unwrap();
    assert_eq!(e.ratio, 2.0);
    assert!(close(e.metrics.abs_rel, 2.0 / 3.0, 1e-12));
    assert!(close(e.metrics.rmse, 1.0, 1e-12));

    // Without median scaling the ratio is 1 and the error shows.
    let e =
        evaluate_image(&gt, &pred, &EvalOptions { median_scaling: false, ..no_crop() }).unwrap();
    assert_eq!(e.ratio, 1.0);
    // pred 1, 1: abs_rel = (0 + 2/3) / 2 = 1/3
    assert!(close(e.metrics.abs_rel, 1.0 / 3.0, 1e-12));
}

#[test]
fn clamping() {
    let opts = EvalOptions { median_scaling: false, ..no_crop() };
    // predicted 10 km clamps to 80 against gt 40: abs_rel = 40/40 = 1, rmse = 40.
    let gt = GtMap::new("far", 1, 1, vec![40.0]).unwrap();
    let e = evaluate_image(&gt, &DepthMap::new(1, 1, vec![1e-4]).unwrap(), &opts).unwrap();
    assert!(
        close(e.metrics.abs_rel, 1.0, 1e-6) && close(e.metrics.rmse, 40.0, 1e-4),
        "{:?}",
        e.metrics
    );
    // predicted 10 um clamps to 1 mm against gt 1 m: abs_rel = 0.999.
    let gt = GtMap::new("near", 1, 1, vec![1.0]).unwrap();
    let e = evaluate_image(&gt, &DepthMap::new(1, 1, vec![1e5]).unwrap(), &opts).unwrap();
    assert!(close(e.metrics.abs_rel, 0.999, 1e-6), "{:?}", e.metrics);
    // Clamping happens after median scaling: gt 50, 90(>80 is kept without crop), pred 1, 2 ->
    // ratio = 70 / 1.5; scaled pred 46.67, 93.3 -> clamped 46.67, 80.
    let gt = GtMap::new("after", 2, 1, vec![50.0, 90.0]).unwrap();
    let e = evaluate_image(&gt, &DepthMap::new(2, 1, vec![1.0, 0.5]).unwrap(), &no_crop()).unwrap();
    let r = 70.0 / 1.5;
    let want_abs = ((50.0 - r) / 50.0 + (90.0f64 - 80.0) / 90.0) / 2.0;
    assert!(close(e.metrics.abs_rel, want_abs, 1e-5), "{:?} want {want_abs}", e.metrics);
}

#[test]
fn prediction_is_resized_bilinearly_to_gt_size() {
    // 2x1 inverse [0.5, 0.25] to 4x1, half-pixel centres: src x = (d + 0.5) / 2 - 0.5
    // = -0.25 (clamped 0), 0.25, 0.75, 1.25 (clamped 1) -> 0.5, 0.4375, 0.3125, 0.25.
    let want_inv = [0.5f64, 0.4375, 0.3125, 0.25];
    let gt =
        GtMap::new("resize", 4, 1, want_inv.iter().map(|i| (1.0 / i) as f32).collect()).unwrap();
    let pred = DepthMap::new(2, 1, vec![0.5, 0.25]).unwrap();
    let e =
        evaluate_image(&gt, &pred, &EvalOptions { median_scaling: false, ..no_crop() }).unwrap();
    assert_eq!(e.valid, 4);
    assert!(e.metrics.abs_rel < 1e-6 && e.metrics.rmse < 1e-5, "{:?}", e.metrics);
}

#[test]
fn no_valid_pixel_names_the_image() {
    let gt = GtMap::new("2011_09_26_drive_0002_sync 69", 10, 10, vec![0.0; 100]).unwrap();
    let pred = DepthMap::new(10, 10, vec![1.0; 100]).unwrap();
    let err = evaluate_image(&gt, &pred, &EvalOptions::default()).unwrap_err();
    assert!(matches!(err, Error::Invalid(_)));
    assert!(err.to_string().contains("2011_09_26_drive_0002_sync 69"), "{err}");
}

#[test]
fn bad_inputs_are_errors() {
    let gt = GtMap { width: 3, height: 3, depth: vec![1.0; 4], name: "short".into() };
    let pred = DepthMap::new(3, 3, vec![1.0; 9]).unwrap();
    assert!(evaluate_image(&gt, &pred, &no_crop()).unwrap_err().to_string().contains("short"));
    assert!(GtMap::new("x", 2, 2, vec![0.0; 3]).is_err());
    // A NaN inverse depth at a scored pixel is refused rather than giving NaN metrics.
    let gt = GtMap::new("nan", 2, 1, vec![1.0, 1.0]).unwrap();
    let err = evaluate_image(&gt, &DepthMap::new(2, 1, vec![1.0, f32::NAN]).unwrap(), &no_crop())
        .unwrap_err();
    assert!(err.to_string().contains("nan") && err.to_string().contains("non-finite"), "{err}");
}

#[test]
fn zero_inverse_depth_is_far_as_the_runtime_reads_it() {
    // A ReLU head outputs exactly 0 for "no surface": depth 10^6 m, clamped to max_depth (80 m)
    // like any prediction beyond the range, not an error.
    let gt = GtMap::new("far", 3, 1, vec![1.0, 1.0, 1.0]).unwrap();
    let opts = EvalOptions { median_scaling: false, ..no_crop() };
    let e = evaluate_image(&gt, &DepthMap::new(3, 1, vec![1.0, 1.0, 0.0]).unwrap(), &opts).unwrap();
    let m = e.metrics;
    assert!((m.abs_rel - 79.0 / 3.0).abs() < 1e-4, "abs_rel {}", m.abs_rel);
    assert!((m.a1 - 2.0 / 3.0).abs() < 1e-6, "a1 {}", m.a1);
}

fn pattern(w: usize, h: usize, seed: u64) -> Vec<f32> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    (0..w * h).map(|_| rng.gen_range(0.02f32..1.0)).collect()
}

#[test]
fn drift_of_identical_maps_is_exact() {
    let (w, h) = (64, 40);
    let a = DepthMap::new(w, h, pattern(w, h, 1)).unwrap();
    exact_zero(&drift(&a, &a, &EvalOptions::default()).unwrap());
    exact_zero(&drift(&a, &a, &no_crop()).unwrap());
    exact_zero(
        &drift(&a, &a, &EvalOptions { median_scaling: false, ..EvalOptions::default() }).unwrap(),
    );
}

#[test]
fn drift_median_scaling_removes_a_global_scale() {
    let (w, h) = (32, 16);
    let inv = pattern(w, h, 2);
    let a = DepthMap::new(w, h, inv.clone()).unwrap();
    // Doubling inverse depth halves depth exactly (powers of two), so the ratio is exactly 2.
    let b = DepthMap::new(w, h, inv.iter().map(|v| v * 2.0).collect()).unwrap();
    exact_zero(&drift(&a, &b, &EvalOptions::default()).unwrap());
    let m =
        drift(&a, &b, &EvalOptions { median_scaling: false, ..EvalOptions::default() }).unwrap();
    assert!(close(m.abs_rel, 0.5, 1e-12), "{m:?}");
    assert_eq!(m.a1, 0.0); // ratio 2 everywhere
    assert_eq!(m.a3, 0.0); // 2 > 1.953125
}

#[test]
fn drift_by_hand_and_reference_clamp() {
    // 2x1, no crop, no scaling: reference inverse 0.5, 0.001 -> depth 2, 1000 clamped to 80;
    // quantized inverse 0.25, 0.0125 -> depth 4, 80.
    // abs_rel = (2/2 + 0) / 2 = 0.5; rmse = sqrt(4 / 2).
    let a = DepthMap::new(2, 1, vec![0.5, 0.001]).unwrap();
    let b = DepthMap::new(2, 1, vec![0.25, 0.0125]).unwrap();
    let m = drift(&a, &b, &EvalOptions { median_scaling: false, ..no_crop() }).unwrap();
    assert!(close(m.abs_rel, 0.5, 1e-6) && close(m.rmse, 2f64.sqrt(), 1e-5), "{m:?}");
    assert_eq!((m.a1, m.a2, m.a3), (0.5, 0.5, 0.5));
}

#[test]
fn drift_needs_equal_sizes() {
    let a = DepthMap::new(4, 4, vec![1.0; 16]).unwrap();
    let b = DepthMap::new(2, 8, vec![1.0; 16]).unwrap();
    let err = drift(&a, &b, &EvalOptions::default()).unwrap_err();
    assert!(err.to_string().contains("4x4") && err.to_string().contains("2x8"), "{err}");
}

#[test]
fn split_mean_is_per_image() {
    // Image A: 1 pixel abs_rel 1; image B: 3 pixels abs_rel 0. Per-image mean = 0.5, not 0.25.
    let opts = EvalOptions { median_scaling: false, ..no_crop() };
    let a = evaluate_image(
        &GtMap::new("a", 1, 1, vec![1.0]).unwrap(),
        &DepthMap::new(1, 1, vec![0.5]).unwrap(),
        &opts,
    )
    .unwrap();
    let b = evaluate_image(
        &GtMap::new("b", 3, 1, vec![1.0; 3]).unwrap(),
        &DepthMap::new(3, 1, vec![1.0; 3]).unwrap(),
        &opts,
    )
    .unwrap();
    assert!(close(Metrics::mean(&[a.metrics, b.metrics]).abs_rel, 0.5, 1e-12));
}

#[test]
fn ground_truth_beyond_the_maximum_counts_in_monodepth2s_uncropped_protocol_only() {
    // The same maps scored two ways: Monodepth2's uncropped splits keep every gt > 0 (the far
    // pixels score against a prediction clamped to 80 m); the training script's held-out metric
    // (`models/train/train.py`) keeps 1e-3 < gt < 80 only.
    let gt = GtMap::new("far", 4, 1, vec![10.0, 20.0, 90.0, 100.0]).unwrap();
    let pred = DepthMap::new(4, 1, vec![0.1, 0.05, 1.0 / 80.0, 1.0 / 80.0]).unwrap();
    let plain = EvalOptions { median_scaling: false, ..no_crop() };
    let all = evaluate_image(&gt, &pred, &plain).unwrap();
    let below = evaluate_image(&gt, &pred, &EvalOptions { gt_below_max: true, ..plain }).unwrap();
    assert_eq!((all.valid, below.valid), (4, 2));
    assert!(close(all.metrics.abs_rel, (10.0 / 90.0 + 20.0 / 100.0) / 4.0, 1e-6), "{:?}", all);
    assert!(below.metrics.abs_rel < 1e-6, "{below:?}");
    // With the crop the bound applies anyway.
    let cropped = EvalOptions { median_scaling: false, ..EvalOptions::default() };
    assert_eq!(cropped, EvalOptions { gt_below_max: false, ..cropped });
}
