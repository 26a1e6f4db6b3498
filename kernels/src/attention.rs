//! Fused attention in f32: `out = softmax(scale * A . B) . V` over the last axis, one block of
//! query rows at a time, so the N x M score matrix never exists in full.
//!
//! MonoFormer's position attention at 1/4 resolution relates 7680 positions to 7680: as
//! separate ops that is a 236 MB score matrix written, soft-maxed, packed and read again (tract:
//! ~800 ms of a 2.2 s hybrid run). Here a block of 8 rows of scores (8 x M floats) stays in cache.

use crate::parallel::{self, SharedMut};
use crate::{err, Result};

/// Query rows per block.
const ROWS: usize = 8;

/// Shapes of one fused attention: `a` [batch][n][dk], `b` [batch][dk][m], `v` [batch][m][dv].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AttentionShape {
    pub batch: usize,
    pub n: usize,
    pub dk: usize,
    pub m: usize,
    pub dv: usize,
}

impl AttentionShape {
    pub fn macs(&self) -> u64 {
        (self.batch * self.n * self.m * (self.dk + self.dv)) as u64
    }
}

/// Multiply-add as the target does it best: fused where the CPU has FMA (inside the
/// feature-enabled wrapper), plain elsewhere (a libm `fmaf` call per element would be slower).
pub(crate) trait MulAdd {
    fn mul_add(a: f32, b: f32, c: f32) -> f32;
}

pub(crate) struct Fused;
// aarch64 always fuses (FMA is baseline there); its unit tests still use the plain form.
#[cfg_attr(target_arch = "aarch64", allow(dead_code))]
pub(crate) struct Plain;

impl MulAdd for Fused {
    #[inline(always)]
    fn mul_add(a: f32, b: f32, c: f32) -> f32 {
        a.mul_add(b, c)
    }
}

impl MulAdd for Plain {
    #[inline(always)]
    fn mul_add(a: f32, b: f32, c: f32) -> f32 {
        a * b + c
    }
}

/// e^x for x <= 0 (scores minus their row maximum), branch-free so that it vectorises:
/// x = n ln2 + r with |r| <= ln2 / 2 (Cody-Waite, ln2 in two parts), e^r by a degree-7 Taylor
/// polynomial, 2^n added to the exponent bits. Relative error below 3e-7.
#[inline(always)]
fn exp_nonpositive<F: MulAdd>(x: f32) -> f32 {
    // Round to nearest by the 1.5 * 2^23 trick: no libm call, vectorises on any SIMD level.
    const ROUND: f32 = 12_582_912.0;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    let x = x.max(-87.0);
    let shifted = x * std::f32::consts::LOG2_E + ROUND;
    let n = shifted - ROUND;
    // n as an integer is in the low mantissa bits of `shifted`: no float -> int conversion
    // (Rust's saturating `as` keeps a loop scalar).
    let n_bits = shifted.to_bits().wrapping_sub(ROUND.to_bits());
    let r = F::mul_add(-n, LN2_LO, F::mul_add(-n, LN2_HI, x));
    let mut p = 1.0 / 5040.0f32;
    for c in [1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
        p = F::mul_add(p, r, c);
    }
    f32::from_bits(p.to_bits().wrapping_add(n_bits << 23))
}

#[inline(always)]
fn block<F: MulAdd>(shape: &AttentionShape, scale: f32, a: &[f32], b: &[f32], v: &[f32], out: *mut f32, rows: std::ops::Range<usize>, scores: &mut [f32], acc: &mut [f32]) {
    let AttentionShape { dk, m, dv, .. } = *shape;
    let count = rows.len();
    // Scores: for each row, sum_k a[r][k] * b[k][:] (rows of b are contiguous).
    for (i, r) in rows.clone().enumerate() {
        let row = &mut scores[i * m..(i + 1) * m];
        row.fill(0.0);
        for k in 0..dk {
            let s = a[r * dk + k] * scale;
            let brow = &b[k * m..(k + 1) * m];
            for (d, &x) in row.iter_mut().zip(brow) {
                *d = F::mul_add(s, x, *d);
            }
        }
    }
    // Softmax numerators in place; the 1 / sum is applied to the output row.
    let mut inv = [0f32; ROWS];
    for i in 0..count {
        let row = &mut scores[i * m..(i + 1) * m];
        // Reductions in 16 independent lanes: a single running max / sum is a serial chain
        // the compiler may not reorder, which would keep this loop scalar.
        let mut lanes = [f32::NEG_INFINITY; 16];
        let mut chunks = row.chunks_exact(16);
        for c in &mut chunks {
            for (l, &x) in lanes.iter_mut().zip(c) {
                *l = if x > *l { x } else { *l };
            }
        }
        let max = chunks.remainder().iter().chain(lanes.iter()).copied().fold(f32::NEG_INFINITY, f32::max);
        for x in row.iter_mut() {
            *x = exp_nonpositive::<F>(*x - max);
        }
        let mut sums = [0f32; 16];
        let mut chunks = row.chunks_exact(16);
        for c in &mut chunks {
            for (l, &x) in sums.iter_mut().zip(c) {
                *l += x;
            }
        }
        inv[i] = 1.0 / (chunks.remainder().iter().sum::<f32>() + sums.iter().sum::<f32>());
    }
    // Context: out[r][:] = sum_j p[r][j] * v[j][:], rows of v contiguous.
    let acc = &mut acc[..count * dv];
    acc.fill(0.0);
    for j in 0..m {
        let vrow = &v[j * dv..(j + 1) * dv];
        for i in 0..count {
            let p = scores[i * m + j];
            for (d, &x) in acc[i * dv..(i + 1) * dv].iter_mut().zip(vrow) {
                *d = F::mul_add(p, x, *d);
            }
        }
    }
    for (i, r) in rows.enumerate() {
        for c in 0..dv {
            // SAFETY: row r of this batch belongs to this block only.
            unsafe { *out.add(r * dv + c) = acc[i * dv + c] * inv[i] };
        }
    }
}

/// The same block with explicit AVX-512: scores 16 columns at a time with the k loop inside
/// (one store per 16 scores), context 4 rows x 64 columns in 16 registers.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx2,fma")]
unsafe fn block_avx512(shape: &AttentionShape, scale: f32, a: &[f32], b: &[f32], v: &[f32], out: *mut f32, rows: std::ops::Range<usize>, scores: &mut [f32], acc: &mut [f32]) {
    use std::arch::x86_64::*;
    let AttentionShape { dk, m, dv, .. } = *shape;
    let count = rows.len();
    let tail = |left: usize| -> u16 { if left >= 16 { 0xffff } else { ((1u32 << left) - 1) as u16 } };
    let (bp, vp, sp) = (b.as_ptr(), v.as_ptr(), scores.as_mut_ptr());
    // Scores for all rows of the block at once, 16 columns at a time: each 16-wide piece of a
    // row of B is loaded once per block and used by every query row.
    let mut scaled = [0f32; ROWS * 64];
    let kchunk = dk.min(64);
    let mut vmax = [_mm512_set1_ps(f32::NEG_INFINITY); ROWS];
    let mut k0 = 0;
    loop {
        let kn = (dk - k0).min(kchunk);
        for (i, r) in rows.clone().enumerate() {
            for k in 0..kn {
                scaled[i * 64 + k] = a[r * dk + k0 + k] * scale;
            }
        }
        let last = k0 + kn >= dk;
        let mut j = 0;
        while j < m {
            let mask = tail(m - j);
            let mut acc = [_mm512_setzero_ps(); ROWS];
            if k0 > 0 {
                for (i, ac) in acc.iter_mut().enumerate().take(count) {
                    *ac = _mm512_maskz_loadu_ps(mask, sp.add(i * m + j));
                }
            }
            for k in 0..kn {
                let bk = _mm512_maskz_loadu_ps(mask, bp.add((k0 + k) * m + j));
                for (i, ac) in acc.iter_mut().enumerate().take(count) {
                    *ac = _mm512_fmadd_ps(_mm512_set1_ps(scaled[i * 64 + k]), bk, *ac);
                }
            }
            for (i, ac) in acc.iter().enumerate().take(count) {
                _mm512_mask_storeu_ps(sp.add(i * m + j), mask, *ac);
                if last {
                    vmax[i] = _mm512_mask_max_ps(vmax[i], mask, vmax[i], *ac);
                }
            }
            j += 16;
        }
        k0 += kn;
        if last {
            break;
        }
    }
    let mut inv = [0f32; ROWS];
    for i in 0..count {
        let srow = sp.add(i * m);
        let max = _mm512_reduce_max_ps(vmax[i]);
        let row = std::slice::from_raw_parts_mut(srow, m);
        for x in row.iter_mut() {
            *x = exp_nonpositive::<Fused>(*x - max);
        }
        let mut vsum = _mm512_setzero_ps();
        let mut j = 0;
        while j < m {
            vsum = _mm512_add_ps(vsum, _mm512_maskz_loadu_ps(tail(m - j), srow.add(j)));
            j += 16;
        }
        inv[i] = 1.0 / _mm512_reduce_add_ps(vsum);
    }
    // Context: 8 rows x 32 columns of accumulators per pass over the keys (16 registers), so
    // each pass over V serves eight query rows.
    let mut c0 = 0;
    while c0 < dv {
        let masks: [u16; 2] = std::array::from_fn(|q| tail(dv.saturating_sub(c0 + 16 * q)));
        let mut acc8 = [[_mm512_setzero_ps(); 2]; ROWS];
        for jj in 0..m {
            let vrow = vp.add(jj * dv + c0);
            let v0 = _mm512_maskz_loadu_ps(masks[0], vrow);
            let v1 = if masks[1] != 0 { _mm512_maskz_loadu_ps(masks[1], vrow.add(16)) } else { _mm512_setzero_ps() };
            for (rr, accr) in acc8.iter_mut().enumerate().take(count) {
                let p = _mm512_set1_ps(*sp.add(rr * m + jj));
                accr[0] = _mm512_fmadd_ps(p, v0, accr[0]);
                accr[1] = _mm512_fmadd_ps(p, v1, accr[1]);
            }
        }
        for (rr, accr) in acc8.iter().enumerate().take(count) {
            let r = rows.start + rr;
            let norm = _mm512_set1_ps(inv[rr]);
            for q in 0..2 {
                if masks[q] != 0 {
                    _mm512_mask_storeu_ps(out.add(r * dv + c0 + 16 * q), masks[q], _mm512_mul_ps(accr[q], norm));
                }
            }
        }
        c0 += 32;
    }
    let _ = acc;
}

/// Runs the fused attention; `threads` splits the query blocks over the current rayon pool.
pub fn attention(shape: AttentionShape, scale: f32, a: &[f32], b: &[f32], v: &[f32], out: &mut [f32], threads: usize) -> Result<()> {
    let AttentionShape { batch, n, dk, m, dv } = shape;
    for (name, got, want) in [("A", a.len(), batch * n * dk), ("B", b.len(), batch * dk * m), ("V", v.len(), batch * m * dv), ("output", out.len(), batch * n * dv)] {
        if got != want {
            return err(format!("attention {shape:?}: {name} has {got} values, expected {want}"));
        }
    }
    if m == 0 {
        return err("attention over zero keys");
    }
    #[cfg(target_arch = "x86_64")]
    let wide = std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("avx512bw") && std::is_x86_feature_detected!("fma");
    let blocks = n.div_ceil(ROWS);
    let dst = SharedMut(out.as_mut_ptr());
    parallel::for_each(batch * blocks, threads, |item| {
        let (bi, blk) = (item / blocks, item % blocks);
        let rows = blk * ROWS..((blk + 1) * ROWS).min(n);
        let (a, b, v) = (&a[bi * n * dk..(bi + 1) * n * dk], &b[bi * dk * m..(bi + 1) * dk * m], &v[bi * m * dv..(bi + 1) * m * dv]);
        // SAFETY: each item writes its own rows of its own batch.
        let out = unsafe { dst.ptr().add(bi * n * dv) };
        SCRATCH.with(|s| {
            let mut s = s.borrow_mut();
            let (scores, acc) = s.buffers(ROWS * m, ROWS * dv);
            #[cfg(target_arch = "x86_64")]
            if wide {
                // SAFETY: features detected above.
                unsafe { block_avx512(&shape, scale, a, b, v, out, rows, scores, acc) };
                return;
            }
            #[cfg(target_arch = "aarch64")]
            block::<Fused>(&shape, scale, a, b, v, out, rows, scores, acc);
            #[cfg(not(target_arch = "aarch64"))]
            block::<Plain>(&shape, scale, a, b, v, out, rows, scores, acc);
        });
    });
    Ok(())
}

/// Per-thread scratch, reused across calls so the hot loop allocates nothing.
#[derive(Default)]
struct Scratch {
    scores: Vec<f32>,
    acc: Vec<f32>,
}

impl Scratch {
    fn buffers(&mut self, scores: usize, acc: usize) -> (&mut [f32], &mut [f32]) {
        if self.scores.len() < scores {
            self.scores.resize(scores, 0.0);
        }
        if self.acc.len() < acc {
            self.acc.resize(acc, 0.0);
        }
        (&mut self.scores[..scores], &mut self.acc[..acc])
    }
}

thread_local! {
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::new(Scratch::default());
}

/// Straightforward reference: materialised scores, libm exp.
pub fn attention_reference(shape: AttentionShape, scale: f32, a: &[f32], b: &[f32], v: &[f32]) -> Vec<f32> {
    let AttentionShape { batch, n, dk, m, dv } = shape;
    let mut out = vec![0f32; batch * n * dv];
    for bi in 0..batch {
        for r in 0..n {
            let s: Vec<f64> = (0..m)
                .map(|j| (0..dk).map(|k| a[(bi * n + r) * dk + k] as f64 * b[(bi * dk + k) * m + j] as f64).sum::<f64>() * scale as f64)
                .collect();
            let max = s.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let e: Vec<f64> = s.iter().map(|x| (x - max).exp()).collect();
            let sum: f64 = e.iter().sum();
            for c in 0..dv {
                out[(bi * n + r) * dv + c] = (e.iter().enumerate().map(|(j, p)| p * v[(bi * m + j) * dv + c] as f64).sum::<f64>() / sum) as f32;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_is_accurate_on_its_domain() {
        let mut worst = 0f64;
        for i in 0..=200_000 {
            let x = -87.0 * i as f32 / 200_000.0;
            let rel = ((exp_nonpositive::<Fused>(x) as f64 - (x as f64).exp()) / (x as f64).exp()).abs();
            worst = worst.max(rel);
        }
        assert!(worst < 5e-7, "worst relative error {worst}");
        assert_eq!(exp_nonpositive::<Plain>(0.0), 1.0);
        assert!(exp_nonpositive::<Plain>(-1000.0) < 1e-37);
    }
}
