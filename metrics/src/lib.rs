//! The Monodepth2 depth-metric protocol (KITTI Eigen split), and drift against a reference model.
//!
//! Per image: the predicted inverse depth is resized (bilinear, half-pixel centres) to the
//! ground-truth size, inverted, restricted to the valid pixels, median-scaled against the ground
//! truth, clamped to `[min_depth, max_depth]`, and scored with [`compute`]. A split's figure is the
//! plain average of the per-image metrics ([`Metrics::mean`]).
//!
//! Valid pixels follow Monodepth2's `evaluate_depth.py`:
//! - with `garg_crop` (its `eigen` split): `min_depth < gt < max_depth` inside the Garg/Eigen crop
//!   rows `[int(0.40810811 h), int(0.99189189 h))`, cols `[int(0.03594771 w), int(0.96405229 w))`;
//! - without (its other splits, e.g. `eigen_benchmark`): every pixel with `gt > 0`, no crop and no
//!   upper bound on the ground truth (the prediction is still clamped).

use edge_depth_runtime::postprocess::{DepthMap, MIN_INVERSE};
use edge_depth_runtime::preprocess::resize_bilinear_f32;
use serde::{Deserialize, Serialize};

pub use edge_depth_formats::GtMap;

/// Inputs a metric cannot score (sizes differ, no valid pixel, non-finite predictions).
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{0}")]
    Invalid(String),
    #[error(transparent)]
    Runtime(#[from] edge_depth_runtime::Error),
    #[error(transparent)]
    Format(#[from] edge_depth_formats::Error),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

/// The seven Monodepth2 error and accuracy figures.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    /// mean(|g - p| / g)
    pub abs_rel: f64,
    /// mean((g - p)^2 / g)
    pub sq_rel: f64,
    /// sqrt(mean((g - p)^2))
    pub rmse: f64,
    /// sqrt(mean((ln g - ln p)^2))
    pub rmse_log: f64,
    /// mean(max(g/p, p/g) < 1.25)
    pub a1: f64,
    /// mean(max(g/p, p/g) < 1.25^2)
    pub a2: f64,
    /// mean(max(g/p, p/g) < 1.25^3)
    pub a3: f64,
}

impl Metrics {
    /// The field values in the order Monodepth2 prints them.
    pub fn to_array(&self) -> [f64; 7] {
        [self.abs_rel, self.sq_rel, self.rmse, self.rmse_log, self.a1, self.a2, self.a3]
    }

    fn from_array(v: [f64; 7]) -> Metrics {
        Metrics {
            abs_rel: v[0],
            sq_rel: v[1],
            rmse: v[2],
            rmse_log: v[3],
            a1: v[4],
            a2: v[5],
            a3: v[6],
        }
    }

    /// Field-wise average over images (Monodepth2 averages the per-image metrics, each image
    /// weighing the same whatever its number of valid pixels). An empty slice gives NaN everywhere.
    pub fn mean(items: &[Metrics]) -> Metrics {
        if items.is_empty() {
            return Metrics::from_array([f64::NAN; 7]);
        }
        let mut sum = [0.0f64; 7];
        for m in items {
            for (s, v) in sum.iter_mut().zip(m.to_array()) {
                *s += v;
            }
        }
        let n = items.len() as f64;
        Metrics::from_array(sum.map(|s| s / n))
    }
}

/// Metrics of already-selected (valid, scaled, clamped) ground-truth / prediction pairs.
/// An empty input gives NaN everywhere.
///
/// # Panics
/// If the slices differ in length: the caller paired them wrongly.
pub fn compute(gt: &[f32], pred: &[f32]) -> Metrics {
    assert_eq!(
        gt.len(),
        pred.len(),
        "metrics::compute: {} ground-truth values, {} predictions",
        gt.len(),
        pred.len()
    );
    if gt.is_empty() {
        return Metrics::from_array([f64::NAN; 7]);
    }
    let (t1, t2, t3) = (1.25f64, 1.25f64 * 1.25, 1.25f64 * 1.25 * 1.25);
    let mut s = [0.0f64; 7];
    for (&g, &p) in gt.iter().zip(pred) {
        let (g, p) = (g as f64, p as f64);
        let d = g - p;
        let thresh = (g / p).max(p / g);
        s[0] += d.abs() / g;
        s[1] += d * d / g;
        s[2] += d * d;
        let dl = g.ln() - p.ln();
        s[3] += dl * dl;
        s[4] += (thresh < t1) as u8 as f64;
        s[5] += (thresh < t2) as u8 as f64;
        s[6] += (thresh < t3) as u8 as f64;
    }
    let n = gt.len() as f64;
    Metrics {
        abs_rel: s[0] / n,
        sq_rel: s[1] / n,
        rmse: (s[2] / n).sqrt(),
        rmse_log: (s[3] / n).sqrt(),
        a1: s[4] / n,
        a2: s[5] / n,
        a3: s[6] / n,
    }
}

/// `b - a` for every field: the change of each metric from `a` (e.g. fp32) to `b` (quantized).
pub fn metric_delta(a: &Metrics, b: &Metrics) -> Metrics {
    let (a, b) = (a.to_array(), b.to_array());
    Metrics::from_array(std::array::from_fn(|i| b[i] - a[i]))
}

/// Evaluation settings; the default is Monodepth2's monocular KITTI Eigen protocol.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EvalOptions {
    pub min_depth: f32,
    pub max_depth: f32,
    /// Garg/Eigen crop and `min < gt < max` validity (Monodepth2's `eigen` split); when false,
    /// every `gt > 0` pixel is valid (its other splits).
    pub garg_crop: bool,
    /// Per-image median scaling (monocular models); when false the ratio is 1.
    pub median_scaling: bool,
    /// Without the crop, score only `min < gt < max` too (the rule of `models/train/train.py`,
    /// whose held-out figures therefore leave out ground truth at 80 m and beyond); Monodepth2's
    /// uncropped splits keep every `gt > 0`. No effect with `garg_crop`, which bounds anyway.
    #[serde(default)]
    pub gt_below_max: bool,
}

impl Default for EvalOptions {
    fn default() -> Self {
        EvalOptions {
            min_depth: 1e-3,
            max_depth: 80.0,
            garg_crop: true,
            median_scaling: true,
            gt_below_max: false,
        }
    }
}

/// One image's result.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ImageEval {
    pub metrics: Metrics,
    /// The median-scaling ratio applied to the prediction (1 without median scaling).
    pub ratio: f64,
    /// Number of valid pixels scored.
    pub valid: usize,
}

/// The Garg/Eigen crop of a `width x height` map as half-open ranges `(rows, cols)`, with
/// Monodepth2's arithmetic: the fractions times the size in float64, truncated to integers.
pub fn garg_crop(width: usize, height: usize) -> (std::ops::Range<usize>, std::ops::Range<usize>) {
    let (h, w) = (height as f64, width as f64);
    let t = |v: f64| v as usize; // truncation toward zero; the values are non-negative
    (t(0.40810811 * h)..t(0.99189189 * h), t(0.03594771 * w)..t(0.96405229 * w))
}

/// Indices of the pixels inside the crop (or all of them without `garg_crop`).
fn region(width: usize, height: usize, crop: bool) -> Vec<usize> {
    let (rows, cols) = if crop { garg_crop(width, height) } else { (0..height, 0..width) };
    let mut out = Vec::with_capacity(rows.len() * cols.len());
    for r in rows {
        for c in cols.clone() {
            out.push(r * width + c);
        }
    }
    out
}

/// Median as numpy computes it: the middle value, or the mean of the two middle values.
/// `values` must be non-empty and NaN-free; it is reordered.
fn median(values: &mut [f32]) -> f64 {
    let n = values.len();
    let mid = n / 2;
    let (_, &mut hi, _) = values.select_nth_unstable_by(mid, f32::total_cmp);
    if n % 2 == 1 {
        hi as f64
    } else {
        let lo = values[..mid].iter().copied().fold(f32::NEG_INFINITY, f32::max);
        (lo as f64 + hi as f64) / 2.0
    }
}

/// Scales `pred` by `median(truth) / median(pred)` (when asked) and clamps it to the depth range;
/// returns the ratio.
fn scale_and_clamp(truth: &[f32], pred: &mut [f32], opts: &EvalOptions) -> f64 {
    let ratio = if opts.median_scaling {
        let mut t = truth.to_vec();
        let mut p = pred.to_vec();
        median(&mut t) / median(&mut p)
    } else {
        1.0
    };
    for p in pred.iter_mut() {
        *p = ((*p as f64 * ratio) as f32).clamp(opts.min_depth, opts.max_depth);
    }
    ratio
}

/// Depth of a predicted inverse depth as the runtime reads it (`DepthMap::depth`): zero or a
/// slightly negative output is "far" (capped at 10^6 m, then clamped to the evaluated range like
/// any prediction), NaN or infinity stays non-finite and is refused by [`check_pred`].
fn pred_depth(inverse: f32) -> f32 {
    if inverse.is_finite() {
        1.0 / inverse.max(MIN_INVERSE)
    } else {
        f32::NAN
    }
}

/// Checks that predicted depths at the selected pixels are usable.
fn check_pred(pred: &[f32], what: &str) -> Result<()> {
    let bad = pred.iter().filter(|p| !(p.is_finite() && **p > 0.0)).count();
    if bad > 0 {
        return Err(Error::Invalid(format!(
            "{what}: {bad} of {} scored pixels have a non-finite inverse depth",
            pred.len()
        )));
    }
    Ok(())
}

/// Scores one prediction against its ground truth with Monodepth2's protocol (see the module
/// documentation).
pub fn evaluate_image(
    gt_depth: &GtMap,
    pred_inverse: &DepthMap,
    opts: &EvalOptions,
) -> Result<ImageEval> {
    gt_depth.check()?;
    pred_inverse.check()?;
    let (w, h) = (gt_depth.width, gt_depth.height);
    let inv = resize_bilinear_f32(
        &pred_inverse.inverse,
        pred_inverse.width,
        pred_inverse.height,
        1,
        w,
        h,
    );
    let (lo, hi) = (opts.min_depth, opts.max_depth);
    let mut gt = Vec::new();
    let mut pred = Vec::new();
    for i in region(w, h, opts.garg_crop) {
        let g = gt_depth.depth[i];
        let ok = if opts.garg_crop || opts.gt_below_max { g > lo && g < hi } else { g > 0.0 };
        if ok {
            gt.push(g);
            pred.push(pred_depth(inv[i]));
        }
    }
    if gt.is_empty() {
        return Err(Error::Invalid(format!(
            "ground truth {}: no valid pixel ({w}x{h})",
            gt_depth.name
        )));
    }
    check_pred(&pred, &format!("prediction for {}", gt_depth.name))?;
    let ratio = scale_and_clamp(&gt, &mut pred, opts);
    Ok(ImageEval { metrics: compute(&gt, &pred), ratio, valid: gt.len() })
}

/// Drift of a (quantized) prediction from the reference model's: the same metrics with the
/// reference depth as truth. Every pixel of the region (the crop with `garg_crop`, else the whole
/// map) is valid, the reference depth clamped to `[min_depth, max_depth]`; the quantized depth is
/// median-scaled against the reference (when asked) and clamped as for ground truth. Identical
/// maps give zero errors and accuracies of one. The maps must have the same size.
pub fn drift(
    reference_inverse: &DepthMap,
    quantized_inverse: &DepthMap,
    opts: &EvalOptions,
) -> Result<Metrics> {
    reference_inverse.check()?;
    quantized_inverse.check()?;
    let (w, h) = (reference_inverse.width, reference_inverse.height);
    if (quantized_inverse.width, quantized_inverse.height) != (w, h) {
        return Err(Error::Invalid(format!(
            "drift: reference map is {w}x{h}, quantized map is {}x{}",
            quantized_inverse.width, quantized_inverse.height
        )));
    }
    let idx = region(w, h, opts.garg_crop);
    if idx.is_empty() {
        return Err(Error::Invalid(format!(
            "drift: a {w}x{h} map has no pixel in the evaluated region"
        )));
    }
    let mut truth = Vec::with_capacity(idx.len());
    let mut pred = Vec::with_capacity(idx.len());
    for &i in &idx {
        truth.push(pred_depth(reference_inverse.inverse[i]));
        pred.push(pred_depth(quantized_inverse.inverse[i]));
    }
    check_pred(&truth, "drift reference")?;
    check_pred(&pred, "drift prediction")?;
    for t in truth.iter_mut() {
        *t = t.clamp(opts.min_depth, opts.max_depth);
    }
    scale_and_clamp(&truth, &mut pred, opts);
    Ok(compute(&truth, &pred))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numpy_median() {
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&mut [4.0, 1.0, 3.0, 2.0]), 2.5);
        assert_eq!(median(&mut [5.0]), 5.0);
    }

    #[test]
    fn kitti_crop() {
        assert_eq!(garg_crop(1242, 375), (153..371, 44..1197));
    }
}
