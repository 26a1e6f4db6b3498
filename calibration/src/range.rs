//! Choosing a symmetric int8 range [-t, t] for an activation from its statistics.
//!
//! - `minmax`: t = max |x| (nothing clipped; outliers cost resolution).
//! - `percentile`: t = the p-th percentile of |x| (e.g. 99.99).
//! - `entropy`: t minimising the KL divergence between the clipped distribution and its 127-level
//!   quantized version, the search TensorRT's entropy calibrator does (Migacz, GTC 2017).
//! - `mse`: t minimising the expected squared quantization error (clipping + rounding) over the
//!   histogram.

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
        Method::Entropy => entropy_threshold(h),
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

fn entropy_threshold(h: &AbsHistogram) -> f32 {
    let hist: Vec<f64> = h.counts.iter().map(|&c| c as f64).collect();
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
    fn zero_tensor_and_parse() {
        let (s, h) = stats_hist(&[0.0; 10]);
        assert!(threshold(Method::Entropy, &s, Some(&h), 99.0) >= 0.0);
        assert_eq!("entropy".parse::<Method>().unwrap(), Method::Entropy);
        assert!("kl".parse::<Method>().unwrap_err().to_string().contains("kl"));
    }
}
