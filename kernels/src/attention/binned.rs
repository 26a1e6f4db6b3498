//! Attention with one key dimension over binned keys: the keys of a dk-1 attention rounded to
//! `KEY_BINS` levels per call, the keys of one level merged into one.
//!
//! With dk 1 a query row's scores are `scale * q * k_j`, so keys of (nearly) one value can be
//! taken together: the `c_j` keys of bin j weigh `c_j * exp(scale * q * mean_j)`, which is
//! `exp(scale * (q * mean_j + ln(c_j) / scale))` — a dk-2 attention whose queries are `[q, 1]`,
//! whose keys are `[mean_j, ln(c_j) / scale]` and whose values are each bin's mean value row.
//! Taking the bin's mean key (not its centre) leaves only second-order errors: for keys spread
//! by `d` in a bin, a weight is off by about `(scale * q * d)^2 / 24`. Each query then takes at
//! most `KEY_BINS` exponentials instead of m: the tiny model's position attention (dk 1, 1920
//! keys at 320x96, 7680 at 640x192) is 7.5x and 30x fewer.
//!
//! Not exact, so never the fp32 plans' arithmetic: int8 plans, whose keys come from 8-bit
//! activations already, take it (`AttentionPrecision::BinnedKeys`); its drift is measured with
//! the rest of int8's.

use super::{Attention, AttentionPrecision, AttentionShape};
use crate::Result;

/// Levels per call: as many as an 8-bit code has.
pub const KEY_BINS: usize = 256;

/// True for the shapes binning takes: dk 1 with at least twice `KEY_BINS` keys (below that
/// the bins save too little), a finite non-zero scale.
pub fn takes(shape: &AttentionShape, scale: f32) -> bool {
    shape.dk == 1 && shape.m >= 2 * KEY_BINS && scale.is_finite() && scale != 0.0
}

/// One batch item's binned operands: queries [n][2], keys [2][bins], values [bins][dv].
#[derive(Default)]
struct Binned {
    queries: Vec<f32>,
    keys: Vec<f32>,
    values: Vec<f32>,
    counts: Vec<u32>,
    key_sums: Vec<f64>,
    value_sums: Vec<f64>,
}

impl Binned {
    /// Bins one item's keys `k` [m] and values `v` [m][dv]; the number of non-empty bins, or
    /// None where a key is not finite (the exact kernel then gives what it gives).
    fn bin(&mut self, k: &[f32], v: &[f32], dv: usize, scale: f32) -> Option<usize> {
        let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
        for &x in k {
            if !x.is_finite() {
                return None;
            }
            (lo, hi) = (lo.min(x), hi.max(x));
        }
        let step = (hi as f64 - lo as f64) / (KEY_BINS - 1) as f64;
        let inverse = if step > 0.0 { 1.0 / step } else { 0.0 };
        self.counts.clear();
        self.counts.resize(KEY_BINS, 0);
        self.key_sums.clear();
        self.key_sums.resize(KEY_BINS, 0.0);
        self.value_sums.clear();
        self.value_sums.resize(KEY_BINS * dv, 0.0);
        for (j, &x) in k.iter().enumerate() {
            let bin = (((x as f64 - lo as f64) * inverse).round() as usize).min(KEY_BINS - 1);
            self.counts[bin] += 1;
            self.key_sums[bin] += x as f64;
            let sums = &mut self.value_sums[bin * dv..(bin + 1) * dv];
            for (s, &y) in sums.iter_mut().zip(&v[j * dv..(j + 1) * dv]) {
                *s += y as f64;
            }
        }
        let bins = self.counts.iter().filter(|&&c| c > 0).count();
        self.keys.clear();
        self.keys.resize(2 * bins, 0.0);
        self.values.clear();
        self.values.resize(bins * dv, 0.0);
        let filled = self.counts.iter().enumerate().filter(|(_, &c)| c > 0);
        for (t, (bin, &count)) in filled.enumerate() {
            let c = count as f64;
            self.keys[t] = (self.key_sums[bin] / c) as f32;
            self.keys[bins + t] = (c.ln() / scale as f64) as f32;
            for (out, &s) in self.values[t * dv..(t + 1) * dv]
                .iter_mut()
                .zip(&self.value_sums[bin * dv..(bin + 1) * dv])
            {
                *out = (s / c) as f32;
            }
        }
        Some(bins)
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
    BINNED.with(|cell| {
        // A thread already inside a binned attention (rayon can run another one while this
        // one waits for its tasks) takes fresh buffers.
        let mut fresh = Binned::default();
        let mut kept = cell.try_borrow_mut();
        let binned = match kept.as_deref_mut() {
            Ok(x) => x,
            Err(_) => &mut fresh,
        };
        for bi in 0..batch {
            let (a, b, v) = (
                &a[bi * n..(bi + 1) * n],
                &b[bi * m..(bi + 1) * m],
                &v[bi * m * dv..(bi + 1) * m * dv],
            );
            let out = &mut out[bi * n * dv..(bi + 1) * n * dv];
            let Some(bins) = binned.bin(b, v, dv, scale) else {
                exact.run(one, scale, a, b, v, out, threads)?;
                continue;
            };
            binned.queries.clear();
            binned.queries.extend(a.iter().flat_map(|&q| [q, 1.0]));
            let Binned { queries, keys, values, .. } = &*binned;
            let over_bins = AttentionShape { batch: 1, n, dk: 2, m: bins, dv };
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
    /// position, a few outliers.
    fn operands(n: usize, m: usize, dv: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let wave = |i: usize, f: f32| (i as f32 * f).sin() + 0.3 * (i as f32 * 0.37 * f).cos();
        let a: Vec<f32> = (0..n).map(|i| 2.0 * wave(i, 0.013)).collect();
        let mut b: Vec<f32> = (0..m).map(|j| 1.5 * wave(j, 0.021)).collect();
        b[7] = 6.0;
        b[m / 2] = -5.0;
        let v: Vec<f32> = (0..m * dv).map(|x| wave(x, 0.05) + 0.2).collect();
        (a, b, v)
    }

    #[test]
    fn binned_keys_stay_close_to_the_exact_attention() {
        let (n, m, dv) = (300, 1920, 8);
        let (a, b, v) = operands(n, m, dv);
        let shape = AttentionShape { batch: 1, n, dk: 1, m, dv };
        assert!(takes(&shape, 1.0));
        let want = attention_reference(shape, 1.0, &a, &b, &v);
        let kernel = Attention::new(AttentionPrecision::BinnedKeys, Isa::best()).unwrap();
        let mut got = vec![0f32; n * dv];
        kernel.run(shape, 1.0, &a, &b, &v, &mut got, 2).unwrap();
        let worst = got.iter().zip(&want).map(|(g, w)| (g - w).abs()).fold(0f32, f32::max);
        // Values spread over ~2.6: a worst error of 1e-3 of that is far below int8's own.
        assert!(worst < 2.5e-3, "worst error {worst}");
        // Bin centres instead of means would be first-order off: the test can tell.
        let mut exact = vec![0f32; n * dv];
        Attention::f32(Isa::best()).unwrap().run(shape, 1.0, &a, &b, &v, &mut exact, 1).unwrap();
        assert_ne!(got, exact, "binning changed nothing: not taken?");
    }

    #[test]
    fn every_key_in_one_bin_is_the_mean_value() {
        let (n, m, dv) = (5, 600, 3);
        let b = vec![0.25f32; m];
        let v: Vec<f32> = (0..m * dv).map(|x| (x % 7) as f32).collect();
        let a = vec![1.0f32; n];
        let shape = AttentionShape { batch: 1, n, dk: 1, m, dv };
        let kernel = Attention::new(AttentionPrecision::BinnedKeys, Isa::best()).unwrap();
        let mut got = vec![0f32; n * dv];
        kernel.run(shape, 0.5, &a, &b, &v, &mut got, 1).unwrap();
        let want = attention_reference(shape, 0.5, &a, &b, &v);
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() < 1e-4, "{g} vs {w}");
        }
    }

    #[test]
    fn few_keys_and_non_finite_keys_take_the_exact_kernel() {
        let kernel = Attention::new(AttentionPrecision::BinnedKeys, Isa::best()).unwrap();
        let exact = Attention::f32(Isa::best()).unwrap();
        let (n, dv) = (10, 4);
        let run = |k: &Attention, shape: AttentionShape, a: &[f32], b: &[f32], v: &[f32]| {
            let mut out = vec![0f32; shape.batch * n * dv];
            k.run(shape, 1.0, a, b, v, &mut out, 1).unwrap();
            out.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        };
        // Too few keys: the exact kernel's bits.
        let m = 2 * KEY_BINS - 1;
        let (a, b, v) = operands(n, m, dv);
        let shape = AttentionShape { batch: 1, n, dk: 1, m, dv };
        assert_eq!(run(&kernel, shape, &a, &b, &v), run(&exact, shape, &a, &b, &v));
        // A key at infinity in the first of two items: that item exact, the other binned.
        let m = 2 * KEY_BINS;
        let (a, b, v) = operands(2 * n, 2 * m, dv);
        let mut b = b;
        b[3] = f32::INFINITY;
        let shape = AttentionShape { batch: 2, n, dk: 1, m, dv };
        let (got, want) = (run(&kernel, shape, &a, &b, &v), run(&exact, shape, &a, &b, &v));
        assert_eq!(got[..n * dv], want[..n * dv]);
        assert_ne!(got[n * dv..], want[n * dv..]);
    }
}
