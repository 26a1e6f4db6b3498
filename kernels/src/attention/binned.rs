//! Attention with one key dimension over binned keys: the keys of a dk-1 attention grouped into
//! `KEY_BINS` levels per call, each level stood in for by two keys that keep its moments.
//!
//! With dk 1 a query row's scores are `t * k_j` (t = scale * q), so keys of nearly one value can
//! be taken together. For the keys of one bin, at offsets d_j from their mean k (variance s^2,
//! `C = sum d_j v_j` per value column), `sum_j exp(t k_j) v_j` is, to second order in t d,
//! `exp(t k) (n v + t C + t^2 n s^2 v / 2)`; two keys at `k +- s`, each weighing n/2, with
//! values `v +- C / (n s)` give exactly that. So the bin's keys become two, weights in the
//! scores as `ln(n / 2) / scale` on a second key dimension against a query component of 1: a dk-2
//! attention over at most 2 * `KEY_BINS` keys on the same exact kernels, its error of the order
//! of `(t * bin width)^2 / 8` of the bin's value spread. Binning is taken only where the scores
//! span at most `MAX_SPAN` (past that a softmax is nearly one-hot and the exact kernel runs).
//! The tiny model's position attention (1920 keys at 320x96, 7680 at 640x192) takes 7.5x and
//! 30x fewer exponentials.
//!
//! Not exact, so never the fp32 plans' arithmetic: int8 plans, whose keys come from 8-bit
//! activations already, and f16-compute plans take it (`AttentionPrecision::BinnedKeys`); its
//! drift is measured with theirs.

use super::{Attention, AttentionPrecision, AttentionShape};
use crate::Result;

/// Bins per call; each becomes at most two keys.
pub const KEY_BINS: usize = 128;

/// The widest span of scores (`max |scale * q| * (max k - min k)`) that is binned: a bin is
/// then at most 16 / 127 wide in score units, an error of at most ~0.2% of a bin's value
/// spread.
pub const MAX_SPAN: f32 = 16.0;

/// True for the shapes binning can take: dk 1 with at least twice as many keys as the binned
/// ones (below that they save too little), a finite non-zero scale. Whether a call bins also
/// depends on its scores' span (`MAX_SPAN`).
pub fn takes(shape: &AttentionShape, scale: f32) -> bool {
    shape.dk == 1 && shape.m >= 4 * KEY_BINS && scale.is_finite() && scale != 0.0
}

/// One batch item's binned operands: queries [n][2], keys [2][keys], values [keys][dv].
#[derive(Default)]
struct Binned {
    queries: Vec<f32>,
    keys: Vec<f32>,
    values: Vec<f32>,
    counts: Vec<u32>,
    /// Per bin: sum of k, sum of k^2.
    key_sums: Vec<[f64; 2]>,
    /// Per bin and value column: sum of v, sum of k v.
    value_sums: Vec<[f64; 2]>,
    /// Per non-empty bin: (count, mean, deviation).
    moments: Vec<(f64, f64, f64)>,
}

impl Binned {
    /// Bins one item's keys `k` [m] and values `v` [m][dv] for queries `a` [n]; the number of
    /// keys standing in for them, or None where a key or query is not finite or the scores
    /// span more than `MAX_SPAN` (the exact kernel then runs).
    fn bin(&mut self, a: &[f32], k: &[f32], v: &[f32], dv: usize, scale: f32) -> Option<usize> {
        let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
        for &x in k {
            if !x.is_finite() {
                return None;
            }
            (lo, hi) = (lo.min(x), hi.max(x));
        }
        let mut widest = 0f32;
        for &q in a {
            if !q.is_finite() {
                return None;
            }
            widest = widest.max((q * scale).abs());
        }
        let range = hi as f64 - lo as f64;
        if widest as f64 * range > MAX_SPAN as f64 {
            return None;
        }
        let step = range / (KEY_BINS - 1) as f64;
        let inverse = if step > 0.0 { 1.0 / step } else { 0.0 };
        self.counts.clear();
        self.counts.resize(KEY_BINS, 0);
        self.key_sums.clear();
        self.key_sums.resize(KEY_BINS, [0.0; 2]);
        self.value_sums.clear();
        self.value_sums.resize(KEY_BINS * dv, [0.0; 2]);
        for (j, &x) in k.iter().enumerate() {
            let x = x as f64;
            let bin = (((x - lo as f64) * inverse).round() as usize).min(KEY_BINS - 1);
            self.counts[bin] += 1;
            let ks = &mut self.key_sums[bin];
            (ks[0], ks[1]) = (ks[0] + x, ks[1] + x * x);
            let sums = &mut self.value_sums[bin * dv..(bin + 1) * dv];
            for (s, &y) in sums.iter_mut().zip(&v[j * dv..(j + 1) * dv]) {
                let y = y as f64;
                (s[0], s[1]) = (s[0] + y, s[1] + x * y);
            }
        }
        // Per bin: (count, mean, deviation); two keys where the deviation is not 0.
        self.moments.clear();
        self.moments.extend(self.counts.iter().zip(&self.key_sums).filter(|(&c, _)| c > 0).map(
            |(&c, &[sum, squares])| {
                let (c, mean) = (c as f64, sum / c as f64);
                let variance = (squares / c - mean * mean).max(0.0);
                // Deviations below f32 resolution of the mean stand in as one key.
                let deviation = variance.sqrt();
                let deviation =
                    if deviation > 1e-6 * mean.abs().max(step) { deviation } else { 0.0 };
                (c, mean, deviation)
            },
        ));
        let keys: usize = self.moments.iter().map(|&(_, _, d)| if d > 0.0 { 2 } else { 1 }).sum();
        self.keys.clear();
        self.keys.resize(2 * keys, 0.0);
        self.values.clear();
        self.values.resize(keys * dv, 0.0);
        let filled = self.counts.iter().enumerate().filter(|(_, &c)| c > 0).map(|(b, _)| b);
        let mut t = 0;
        for (bin, &(c, mean, deviation)) in filled.zip(&self.moments) {
            let sums = &self.value_sums[bin * dv..(bin + 1) * dv];
            if deviation == 0.0 {
                self.keys[t] = mean as f32;
                self.keys[keys + t] = (c.ln() / scale as f64) as f32;
                for (out, s) in self.values[t * dv..(t + 1) * dv].iter_mut().zip(sums) {
                    *out = (s[0] / c) as f32;
                }
                t += 1;
                continue;
            }
            let weight = ((c / 2.0).ln() / scale as f64) as f32;
            for (side, sign) in [(0, 1.0), (1, -1.0)] {
                self.keys[t + side] = (mean + sign * deviation) as f32;
                self.keys[keys + t + side] = weight;
            }
            for (col, s) in sums.iter().enumerate() {
                let value = s[0] / c;
                // sum_j (k_j - mean) v_j / (n s)
                let tilt = (s[1] - mean * s[0]) / (c * deviation);
                self.values[t * dv + col] = (value + tilt) as f32;
                self.values[(t + 1) * dv + col] = (value - tilt) as f32;
            }
            t += 2;
        }
        debug_assert_eq!(t, keys);
        Some(keys)
    }
}

thread_local! {
    static BINNED: std::cell::RefCell<Binned> = std::cell::RefCell::new(Binned::default());
}

/// Runs a shape `takes` accepts, batch item by item, on `isa`'s exact f32 kernel over the
/// bins (operands checked by the caller).
#[allow(clippy::too_many_arguments)]
pub(super) fn run(
    exact: &Attention,
    shape: AttentionShape,
    scale: f32,
    a: &[f32],
    b: &[f32],
    v: &[f32],
    out: &mut [f32],
    threads: usize,
) -> Result<()> {
    debug_assert!(takes(&shape, scale) && exact.precision == AttentionPrecision::F32);
    let AttentionShape { batch, n, m, dv, .. } = shape;
    let one = AttentionShape { batch: 1, ..shape };
    super::with_kept(&BINNED, |binned| {
        for bi in 0..batch {
            let (a, b, v) = (
                &a[bi * n..(bi + 1) * n],
                &b[bi * m..(bi + 1) * m],
                &v[bi * m * dv..(bi + 1) * m * dv],
            );
            let out = &mut out[bi * n * dv..(bi + 1) * n * dv];
            let Some(stand_ins) = binned.bin(a, b, v, dv, scale) else {
                exact.run(one, scale, a, b, v, out, threads)?;
                continue;
            };
            binned.queries.clear();
            binned.queries.extend(a.iter().flat_map(|&q| [q, 1.0]));
            let Binned { queries, keys, values, .. } = &*binned;
            let over_bins = AttentionShape { batch: 1, n, dk: 2, m: stand_ins, dv };
            exact.run(over_bins, scale, queries, keys, values, out, threads)?;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::attention::attention_reference;
    use crate::Isa;

    /// Keys, queries and values with the structure of a position attention: smooth in the
    /// position, a few outliers; scores spanning up to ~12 (`MAX_SPAN` is 16).
    fn operands(n: usize, m: usize, dv: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let wave = |i: usize, f: f32| (i as f32 * f).sin() + 0.3 * (i as f32 * 0.37 * f).cos();
        let a: Vec<f32> = (0..n).map(|i| 1.2 * wave(i, 0.013)).collect();
        let mut b: Vec<f32> = (0..m).map(|j| 1.5 * wave(j, 0.021)).collect();
        b[7] = 4.0;
        b[m / 2] = -3.5;
        let v: Vec<f32> = (0..m * dv).map(|x| wave(x, 0.05) + 0.2).collect();
        (a, b, v)
    }

    fn run(
        kernel: &Attention,
        shape: AttentionShape,
        scale: f32,
        a: &[f32],
        b: &[f32],
        v: &[f32],
    ) -> Vec<f32> {
        let mut out = vec![0f32; shape.batch * shape.n * shape.dv];
        kernel.run(shape, scale, a, b, v, &mut out, 2).unwrap();
        out
    }

    fn binned() -> Attention {
        Attention::new(AttentionPrecision::BinnedKeys, Isa::best()).unwrap()
    }

    fn exact() -> Attention {
        Attention::f32(Isa::best()).unwrap()
    }

    fn bits(x: &[f32]) -> Vec<u32> {
        x.iter().map(|v| v.to_bits()).collect()
    }

    #[test]
    fn binned_keys_stay_close_to_the_exact_attention() {
        let (n, m, dv) = (300, 1920, 8);
        let (a, b, v) = operands(n, m, dv);
        let shape = AttentionShape { batch: 1, n, dk: 1, m, dv };
        assert!(takes(&shape, 1.0));
        let want = attention_reference(shape, 1.0, &a, &b, &v);
        let got = run(&binned(), shape, 1.0, &a, &b, &v);
        let worst = got.iter().zip(&want).map(|(g, w)| (g - w).abs()).fold(0f32, f32::max);
        eprintln!("binned keys: worst error {worst:.2e}");
        // Values spread over ~2.6; one key per bin at its mean is first-order off (1.3e-3
        // here), the two moment-keeping keys second-order (5.5e-6 on AVX2).
        assert!(worst < 5e-5, "worst error {worst}");
        assert_ne!(bits(&got), bits(&run(&exact(), shape, 1.0, &a, &b, &v)), "not binned?");
    }

    #[test]
    fn every_key_in_one_bin_is_the_mean_value() {
        let (n, m, dv) = (5, 600, 3);
        let b = vec![0.25f32; m];
        let v: Vec<f32> = (0..m * dv).map(|x| (x % 7) as f32).collect();
        let a = vec![1.0f32; n];
        let shape = AttentionShape { batch: 1, n, dk: 1, m, dv };
        let got = run(&binned(), shape, 0.5, &a, &b, &v);
        let want = attention_reference(shape, 0.5, &a, &b, &v);
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() < 1e-4, "{g} vs {w}");
        }
    }

    #[test]
    fn few_keys_wide_spans_and_non_finite_keys_take_the_exact_kernel() {
        let (n, dv) = (10, 4);
        // Too few keys: the exact kernel's bits.
        let m = 4 * KEY_BINS - 1;
        let (a, b, v) = operands(n, m, dv);
        let shape = AttentionShape { batch: 1, n, dk: 1, m, dv };
        assert_eq!(
            bits(&run(&binned(), shape, 1.0, &a, &b, &v)),
            bits(&run(&exact(), shape, 1.0, &a, &b, &v))
        );
        // Scores spanning more than MAX_SPAN: exact too.
        let m = 4 * KEY_BINS;
        let (a, b, v) = operands(n, m, dv);
        let shape = AttentionShape { m, ..shape };
        assert_ne!(
            bits(&run(&binned(), shape, 1.0, &a, &b, &v)),
            bits(&run(&exact(), shape, 1.0, &a, &b, &v))
        );
        assert_eq!(
            bits(&run(&binned(), shape, 40.0, &a, &b, &v)),
            bits(&run(&exact(), shape, 40.0, &a, &b, &v))
        );
        // A key at infinity in the first of two items: that item exact, the other binned.
        let (a, mut b, v) = operands(2 * n, 2 * m, dv);
        b[3] = f32::INFINITY;
        let shape = AttentionShape { batch: 2, ..shape };
        let (got, want) = (
            bits(&run(&binned(), shape, 1.0, &a, &b, &v)),
            bits(&run(&exact(), shape, 1.0, &a, &b, &v)),
        );
        assert_eq!(got[..n * dv], want[..n * dv]);
        assert_ne!(got[n * dv..], want[n * dv..]);
    }
}
