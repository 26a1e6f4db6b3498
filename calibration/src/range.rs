//! Choosing a symmetric int8 range [-t, t] for an activation from its statistics.
//!
//! - `minmax`: t = max |x| (nothing clipped; outliers cost resolution).
//! - `percentile`: t = the p-th percentile of |x| (e.g. 99.99).
//! - `entropy`: t minimising the KL divergence between the clipped distribution and its 127-level
//!   quantized version, the search TensorRT's entropy calibrator does (Migacz, GTC 2017), over
//!   the non-zero values: with a ReLU's zeros (half the tensor) in the first bin, merging that
//!   bin with its neighbours costs more divergence than any clipping, and the search took the
//!   smallest threshold it tries (0.06-0.14 of the max on the trained model's ReLU outputs,
//!   drift 0.39 abs_rel). Zero is a code of every quantizer: it carries no error to weigh.
//! - `mse`: t minimising the expected squared quantization error (clipping + rounding) over the
//!   histogram.
//!
//! Tensors that are mostly non-negative (after ReLU, GELU, a residual of ReLUs) waste the sign
//! bit of a symmetric int8 code. Under the `auto` activation scheme they get uint8 codes over
//! [min, t] instead, min being the observed minimum (zero after a ReLU, -0.17 after a GELU) and
//! t the method's threshold of the positive side: twice the resolution for the same kernels, which
//! take any uint8 zero point exactly.

use crate::histogram::{AbsHistogram, TensorStats, BINS};
use crate::{Error, Result};

/// Positive int8 levels of a symmetric quantizer (-127..=127; -128 is unused).
pub const LEVELS: usize = 127;

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    MinMax,
    Percentile,
    Entropy,
    Mse,
}

impl std::str::FromStr for Method {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "minmax" => Ok(Method::MinMax),
            "percentile" => Ok(Method::Percentile),
            "entropy" => Ok(Method::Entropy),
            "mse" => Ok(Method::Mse),
            other => Err(Error::Invalid(format!(
                "unknown calibration method {other:?} (minmax, percentile, entropy, mse)"
            ))),
        }
    }
}

impl Method {
    pub fn name(&self) -> &'static str {
        match self {
            Method::MinMax => "minmax",
            Method::Percentile => "percentile",
            Method::Entropy => "entropy",
            Method::Mse => "mse",
        }
    }

    pub fn needs_histogram(&self) -> bool {
        !matches!(self, Method::MinMax)
    }
}

/// The clipping threshold t for one tensor.
pub fn threshold(
    method: Method,
    stats: &TensorStats,
    hist: Option<&AbsHistogram>,
    percentile: f64,
) -> f32 {
    let abs_max = stats.abs_max();
    let Some(h) = hist else { return abs_max };
    if h.total() == 0 || abs_max == 0.0 {
        return abs_max;
    }
    let t = match method {
        Method::MinMax => abs_max,
        Method::Percentile => percentile_threshold(h, percentile),
        Method::Entropy if entropy_applies(h) => entropy_threshold(h),
        Method::Entropy => mse_threshold(h),
        Method::Mse => mse_threshold(h),
    };
    t.min(abs_max).max(f32::MIN_POSITIVE)
}

fn percentile_threshold(h: &AbsHistogram, p: f64) -> f32 {
    let target = (h.total() as f64 * p / 100.0).ceil() as u64;
    let mut acc = 0;
    for (i, &c) in h.counts.iter().enumerate() {
        acc += c;
        if acc >= target {
            return (i + 1) as f32 * h.bin_width();
        }
    }
    h.range
}

/// KL(p || q) over bins where p > 0; q is smoothed where it is zero so the divergence is finite.
fn kl_divergence(p: &[f64], q: &[f64]) -> f64 {
    let (sp, sq): (f64, f64) = (p.iter().sum(), q.iter().sum());
    if sp == 0.0 || sq == 0.0 {
        return f64::INFINITY;
    }
    let mut d = 0.0;
    for (&a, &b) in p.iter().zip(q) {
        if a > 0.0 {
            let pa = a / sp;
            let qb = (b / sq).max(1e-12);
            d += pa * (pa / qb).ln();
        }
    }
    d
}

/// Whether the KL search can weigh this histogram: its bulk (below the 99th percentile) must fill
/// its bins. A tensor of few distinct values (the input image: 8-bit pixels, averaged 2x2 by the
/// resize, land on every other bin) is a comb whose merged bins always look far from the
/// original, so the search took the smallest threshold (0.1 of the max on the trained model's
/// input). Such tensors fall back to `mse`; the manifest says so.
pub fn entropy_applies(h: &AbsHistogram) -> bool {
    let total = h.total();
    if total == 0 {
        return true;
    }
    let mut counts = h.counts.clone();
    counts[0] -= h.zeros;
    let bulk_mass = (total - h.zeros) as f64 * 0.99;
    let (mut acc, mut end) = (0.0, BINS);
    for (i, &c) in counts.iter().enumerate() {
        acc += c as f64;
        if acc >= bulk_mass {
            end = i + 1;
            break;
        }
    }
    let occupied = counts[..end].iter().filter(|&&c| c > 0).count();
    occupied as f64 >= 0.9 * end as f64
}

fn entropy_threshold(h: &AbsHistogram) -> f32 {
    let mut hist: Vec<f64> = h.counts.iter().map(|&c| c as f64).collect();
    hist[0] -= h.zeros as f64;
    let mut best = (f64::INFINITY, BINS);
    for i in LEVELS + 1..=BINS {
        // Reference: the first i bins, with everything beyond folded into the last one.
        let mut p = hist[..i].to_vec();
        p[i - 1] += hist[i..].iter().sum::<f64>();
        // Candidate: the first i bins merged into LEVELS groups, each group's mass spread back
        // uniformly over its non-empty bins.
        let mut q = vec![0.0; i];
        for level in 0..LEVELS {
            let start = level * i / LEVELS;
            let end = ((level + 1) * i / LEVELS).max(start + 1).min(i);
            let mass: f64 = hist[start..end].iter().sum();
            let nonzero = hist[start..end].iter().filter(|&&c| c > 0.0).count();
            if nonzero > 0 {
                for b in start..end {
                    if hist[b] > 0.0 {
                        q[b] = mass / nonzero as f64;
                    }
                }
            }
        }
        let d = kl_divergence(&p, &q);
        if d < best.0 {
            best = (d, i);
        }
    }
    (best.1 as f32 + 0.5) * h.bin_width()
}

fn mse_threshold(h: &AbsHistogram) -> f32 {
    let w = h.bin_width() as f64;
    let mut best = (f64::INFINITY, h.range);
    // Candidates at every 8th bin edge from 1/16 of the range up: fine enough, 224 evaluations.
    for i in (BINS / 16..=BINS).step_by(8) {
        let t = i as f64 * w;
        let s = t / LEVELS as f64;
        let mut err = 0.0;
        for (b, &c) in h.counts.iter().enumerate() {
            if c == 0 {
                continue;
            }
            let x = (b as f64 + 0.5) * w;
            let q = (x / s).round().min(LEVELS as f64) * s;
            err += c as f64 * (x - q) * (x - q);
        }
        if err < best.0 {
            best = (err, t as f32);
        }
    }
    best.1
}

/// Symmetric int8 scale for threshold t.
pub fn scale_for(t: f32) -> f32 {
    (t / LEVELS as f32).max(f32::MIN_POSITIVE)
}

/// Codes of a uint8 quantizer (0..=255).
pub const UNSIGNED_LEVELS: usize = 255;

/// How activations are coded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActivationScheme {
    /// int8, zero point 0, range [-t, t], for every tensor.
    Symmetric,
    /// uint8 over [min, t] for tensors whose negative side is at most `SKEW` of their positive
    /// side; symmetric int8 for the others.
    Auto,
}

impl ActivationScheme {
    pub fn name(&self) -> &'static str {
        match self {
            ActivationScheme::Symmetric => "symmetric",
            ActivationScheme::Auto => "auto",
        }
    }
}

impl std::str::FromStr for ActivationScheme {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "symmetric" => Ok(ActivationScheme::Symmetric),
            "auto" => Ok(ActivationScheme::Auto),
            other => Err(Error::Invalid(format!(
                "unknown activation scheme {other:?} (auto, symmetric)"
            ))),
        }
    }
}

/// A tensor goes unsigned when -min <= SKEW x max: below that the uint8 range [min, t] is
/// finer than the symmetric [-t, t] even after the negative side is kept unclipped.
pub const SKEW: f32 = 0.5;

/// One activation's ONNX `QuantizeLinear` parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActivationQuantizer {
    pub scale: f32,
    /// int8 (-128..=127) or uint8 (0..=255) by `unsigned`; int16 for 16-bit codes.
    pub zero_point: i32,
    pub unsigned: bool,
    /// 8, or 16 for the few tensors that `crate::wide` picks.
    pub bits: u8,
    /// The real range the codes cover: [low, high].
    pub low: f32,
    pub high: f32,
    /// Why this tensor's range was not chosen by the requested method, if it was not.
    pub note: Option<&'static str>,
}

impl ActivationQuantizer {
    pub fn symmetric(t: f32) -> Self {
        let scale = scale_for(t);
        ActivationQuantizer {
            scale,
            zero_point: 0,
            unsigned: false,
            bits: 8,
            low: -t,
            high: t,
            note: None,
        }
    }

    /// int16, symmetric over the whole range seen: at 16 bits a step is 1/256 of int8's, so
    /// nothing is gained by clipping outliers.
    pub fn wide(abs_max: f32) -> Self {
        let t = abs_max.max(f32::MIN_POSITIVE);
        let scale = (t / i16::MAX as f32).max(f32::MIN_POSITIVE);
        ActivationQuantizer {
            scale,
            zero_point: 0,
            unsigned: false,
            bits: 16,
            low: -t,
            high: t,
            note: None,
        }
    }

    /// uint8 over [low, high], low <= 0 < high: the zero point is the code of 0.0 (exact zero,
    /// so padding and ReLU floors stay exact).
    pub fn unsigned(low: f32, high: f32) -> Self {
        let low = low.min(0.0);
        let scale = ((high - low) / UNSIGNED_LEVELS as f32).max(f32::MIN_POSITIVE);
        let zero_point = ((-low / scale).round() as i32).clamp(0, UNSIGNED_LEVELS as i32);
        ActivationQuantizer { scale, zero_point, unsigned: true, bits: 8, low, high, note: None }
    }

    pub fn dtype(&self) -> &'static str {
        match (self.bits, self.unsigned) {
            (16, _) => "int16",
            (_, true) => "uint8",
            _ => "int8",
        }
    }

    /// The code range: (lowest, highest).
    pub fn code_range(&self) -> (f32, f32) {
        match (self.bits, self.unsigned) {
            (16, _) => (i16::MIN as f32, i16::MAX as f32),
            (_, true) => (0.0, 255.0),
            _ => (-128.0, 127.0),
        }
    }
}

/// The quantizer of one tensor under `scheme`.
pub fn choose(
    method: Method,
    scheme: ActivationScheme,
    stats: &TensorStats,
    hist: Option<&AbsHistogram>,
    percentile: f64,
) -> ActivationQuantizer {
    let note = match (method, hist) {
        (Method::Entropy, Some(h)) if !entropy_applies(h) => Some(
            "mse instead of entropy: too few distinct values for the KL search (a comb histogram)",
        ),
        _ => None,
    };
    let low = stats.min.min(0.0);
    let skewed = stats.max > 0.0 && -low <= SKEW * stats.max;
    if scheme == ActivationScheme::Symmetric || !skewed {
        let q = ActivationQuantizer::symmetric(threshold(method, stats, hist, percentile));
        return ActivationQuantizer { note, ..q };
    }
    let high = match (method, hist) {
        (Method::Mse, Some(h)) if h.total() > 0 => mse_threshold_unsigned(h, low),
        (Method::Entropy, Some(h)) if h.total() > 0 && note.is_some() => {
            mse_threshold_unsigned(h, low)
        }
        _ => threshold(method, stats, hist, percentile),
    };
    let q = ActivationQuantizer::unsigned(low, high.min(stats.max).max(f32::MIN_POSITIVE));
    ActivationQuantizer { note, ..q }
}

/// `mse_threshold` for the uint8 quantizer over [low, t]. The |x| histogram folds the negative
/// side (at most SKEW of the positive one) onto the positive: its error is the same there.
fn mse_threshold_unsigned(h: &AbsHistogram, low: f32) -> f32 {
    let w = h.bin_width() as f64;
    let mut best = (f64::INFINITY, h.range);
    for i in (BINS / 16..=BINS).step_by(8) {
        let t = i as f64 * w;
        let q = ActivationQuantizer::unsigned(low, t as f32);
        let s = q.scale as f64;
        let top = (UNSIGNED_LEVELS as i32 - q.zero_point) as f64;
        let mut err = 0.0;
        for (b, &c) in h.counts.iter().enumerate() {
            if c == 0 {
                continue;
            }
            let x = (b as f64 + 0.5) * w;
            let r = (x / s).round().min(top) * s;
            err += c as f64 * (x - r) * (x - r);
        }
        if err < best.0 {
            best = (err, t as f32);
        }
    }
    best.1
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn gaussian_with_outliers(n: usize) -> Vec<f32> {
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let mut v: Vec<f32> = (0..n)
            .map(|_| {
                let (u1, u2): (f32, f32) = (1.0 - rng.gen::<f32>(), rng.gen());
                (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
            })
            .collect();
        v.extend([40.0, -35.0, 50.0]);
        v
    }

    fn stats_hist(v: &[f32]) -> (TensorStats, AbsHistogram) {
        let mut s = TensorStats::new();
        s.update(v);
        let mut h = AbsHistogram::new(s.abs_max());
        h.update(v);
        (s, h)
    }

    #[test]
    fn minmax_keeps_outliers_and_others_clip_them() {
        let v = gaussian_with_outliers(200_000);
        let (s, h) = stats_hist(&v);
        assert_eq!(threshold(Method::MinMax, &s, Some(&h), 99.99), 50.0);
        let p = threshold(Method::Percentile, &s, Some(&h), 99.99);
        assert!((3.0..5.0).contains(&p), "99.99th percentile of |N(0,1)| is about 3.9, got {p}");
        let e = threshold(Method::Entropy, &s, Some(&h), 99.99);
        assert!((2.0..8.0).contains(&e), "entropy threshold {e}");
        // MSE weighs the three outliers' clipping error against 200k rounding errors: it clips
        // less than the percentile but still well inside the max.
        let m = threshold(Method::Mse, &s, Some(&h), 99.99);
        assert!(m > p && m < 45.0, "mse threshold {m}");
    }

    #[test]
    fn uniform_data_keeps_nearly_full_range() {
        let v: Vec<f32> = (0..100_000).map(|i| (i as f32 / 100_000.0) * 2.0 - 1.0).collect();
        let (s, h) = stats_hist(&v);
        for m in [Method::Entropy, Method::Mse] {
            let t = threshold(m, &s, Some(&h), 99.99);
            assert!(t > 0.9, "{m:?} clips a uniform distribution to {t}");
        }
    }

    #[test]
    fn skewed_tensors_go_unsigned_and_others_stay_symmetric() {
        // ReLU-like: exponential on [0, inf).
        let relu: Vec<f32> = (1..100_000).map(|i| -(i as f32 / 100_000.0).ln()).collect();
        let (s, h) = stats_hist(&relu);
        let sym = choose(Method::Mse, ActivationScheme::Symmetric, &s, Some(&h), 99.99);
        let auto = choose(Method::Mse, ActivationScheme::Auto, &s, Some(&h), 99.99);
        assert!(!sym.unsigned && sym.zero_point == 0);
        assert!(auto.unsigned && auto.zero_point == 0 && auto.low == 0.0, "{auto:?}");
        // Finer steps, and no more clipping than the symmetric choice.
        assert!(auto.scale < 0.75 * sym.scale, "{auto:?} vs {sym:?}");
        assert!(auto.high >= 0.9 * sym.high);
        // GELU-like: a small negative side keeps an exact zero code.
        let gelu: Vec<f32> = relu
            .iter()
            .enumerate()
            .map(|(i, &x)| if i % 3 == 0 { -0.17 * x.min(1.0) } else { x })
            .collect();
        let (s, h) = stats_hist(&gelu);
        let q = choose(Method::Mse, ActivationScheme::Auto, &s, Some(&h), 99.99);
        assert!(q.unsigned && q.zero_point > 0 && q.low < 0.0, "{q:?}");
        assert!(((q.zero_point as f32) * q.scale + q.low).abs() <= q.scale / 2.0);
        // Symmetric data stays int8 whatever the scheme.
        let v = gaussian_with_outliers(50_000);
        let (s, h) = stats_hist(&v);
        let q = choose(Method::Mse, ActivationScheme::Auto, &s, Some(&h), 99.99);
        assert!(!q.unsigned && q.zero_point == 0 && q.low == -q.high);
        assert_eq!("auto".parse::<ActivationScheme>().unwrap(), ActivationScheme::Auto);
        assert!("u8".parse::<ActivationScheme>().is_err());
    }

    #[test]
    fn entropy_ignores_a_relus_zeros_and_refuses_a_comb() {
        // Half zeros, half exponential: the zeros used to pull the KL search to its smallest
        // threshold (128 of 2048 bins, 0.06 of the max).
        let relu: Vec<f32> = (1..100_000)
            .map(|i| if i % 2 == 0 { 0.0 } else { -(i as f32 / 100_000.0).ln() })
            .collect();
        let (s, h) = stats_hist(&relu);
        assert!(h.zeros > 40_000 && entropy_applies(&h));
        let e = threshold(Method::Entropy, &s, Some(&h), 99.99);
        let m = threshold(Method::Mse, &s, Some(&h), 99.99);
        assert!(e > 0.4 * m && e > 0.2 * s.max, "entropy {e}, mse {m}, max {}", s.max);
        // 8-bit pixels: 256 distinct values in 2048 bins.
        let pixels: Vec<f32> = (0..100_000).map(|i| ((i * 7919) % 256) as f32 / 255.0).collect();
        let (s, h) = stats_hist(&pixels);
        assert!(!entropy_applies(&h));
        let q = choose(Method::Entropy, ActivationScheme::Auto, &s, Some(&h), 99.99);
        assert!(q.note.is_some() && q.high > 0.9, "{q:?}");
    }

    #[test]
    fn zero_tensor_and_parse() {
        let (s, h) = stats_hist(&[0.0; 10]);
        assert!(threshold(Method::Entropy, &s, Some(&h), 99.0) >= 0.0);
        assert_eq!("entropy".parse::<Method>().unwrap(), Method::Entropy);
        assert!("kl".parse::<Method>().unwrap_err().to_string().contains("kl"));
    }
}
