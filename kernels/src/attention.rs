//! Fused attention in f32: `out = softmax(scale * A . B) . V` over the last axis, one block of
//! query rows at a time, so the N x M score matrix never exists in full.
//!
//! MonoFormer's position attention at 1/4 resolution relates 7680 positions to 7680: as
//! separate ops that is a 236 MB score matrix written, soft-maxed, packed and read again (tract:
//! ~800 ms of a 2.2 s hybrid run). Here a block of 8 rows of scores (8 x M floats) stays in cache;
//! the AVX-512 kernel goes further with 32 rows against chunks of 128 keys and an online softmax.

use crate::isa::{Isa, Width};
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

/// Below this, e^x is taken as 0: e^-80 is 2e-35 of the row's largest term, and products of
/// anything nearer the f32 limit with V would be subnormal, which x86 multiplies through a
/// microcode assist (measured 7x slower on a peaked ViT attention).
pub(crate) const EXP_FLUSH: f32 = -80.0;

/// e^x for x <= 0 (scores minus their row maximum), branch-free so that it vectorises:
/// x = n ln2 + r with |r| <= ln2 / 2 (Cody-Waite, ln2 in two parts), e^r by a degree-7 Taylor
/// polynomial, 2^n added to the exponent bits. Relative error below 3e-7; 0 below `EXP_FLUSH`.
#[inline(always)]
fn exp_nonpositive<F: MulAdd>(x: f32) -> f32 {
    let e = exp_nonpositive_unflushed::<F>(x);
    if x < EXP_FLUSH {
        0.0
    } else {
        e
    }
}

#[inline(always)]
fn exp_nonpositive_unflushed<F: MulAdd>(x: f32) -> f32 {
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

/// Query rows per block of the AVX-512 kernel.
#[cfg(target_arch = "x86_64")]
const WIDE_ROWS: usize = 32;
/// Keys per chunk of the AVX-512 kernel: the chunk's scores (32 x 128) stay in L1.
#[cfg(target_arch = "x86_64")]
const KEY_CHUNK: usize = 128;

/// e^x for x <= 0 on 16 lanes, the same range reduction and polynomial as `exp_nonpositive`.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn exp16(x: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512 {
    use std::arch::x86_64::*;
    const ROUND: f32 = 12_582_912.0;
    let x = _mm512_max_ps(x, _mm512_set1_ps(-87.0));
    let shifted = _mm512_fmadd_ps(x, _mm512_set1_ps(std::f32::consts::LOG2_E), _mm512_set1_ps(ROUND));
    let n = _mm512_sub_ps(shifted, _mm512_set1_ps(ROUND));
    let n_bits = _mm512_sub_epi32(_mm512_castps_si512(shifted), _mm512_set1_epi32(ROUND.to_bits() as i32));
    let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(1.428_606_8e-6), _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693_145_75), x));
    let mut p = _mm512_set1_ps(1.0 / 5040.0);
    for c in [1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
    }
    let e = _mm512_castsi512_ps(_mm512_add_epi32(_mm512_castps_si512(p), _mm512_slli_epi32::<23>(n_bits)));
    _mm512_maskz_mov_ps(_mm512_cmp_ps_mask::<_CMP_GE_OQ>(x, _mm512_set1_ps(EXP_FLUSH)), e)
}

/// The AVX-512 block: 32 query rows against the keys in chunks of 128 with an online softmax
/// (running maximum and sum per row, the context rescaled when the maximum grows), so that the
/// chunk's scores stay in L1 and V is streamed once per 32 rows, not once per 8 rows and
/// 32 columns as a whole-row softmax needs (at 7680 keys, V is 2 MB: it does not stay in L2).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx2,fma")]
unsafe fn block_avx512(shape: &AttentionShape, scale: f32, a: &[f32], b: &[f32], v: &[f32], out: *mut f32, rows: std::ops::Range<usize>, scores: &mut [f32], acc: &mut [f32], queries: &mut [f32]) {
    use std::arch::x86_64::*;
    let AttentionShape { dk, m, dv, .. } = *shape;
    let count = rows.len();
    let tail = |left: usize| -> u16 { if left >= 16 { 0xffff } else { ((1u32 << left) - 1) as u16 } };
    let (bp, vp, sp, ap) = (b.as_ptr(), v.as_ptr(), scores.as_mut_ptr(), acc.as_mut_ptr());
    for (i, r) in rows.clone().enumerate() {
        for k in 0..dk {
            queries[i * dk + k] = a[r * dk + k] * scale;
        }
    }
    acc[..count * dv].fill(0.0);
    let mut row_max = [f32::NEG_INFINITY; WIDE_ROWS];
    let mut row_sum = [0f32; WIDE_ROWS];
    let mut j0 = 0;
    while j0 < m {
        let chunk = (m - j0).min(KEY_CHUNK);
        // Scores of the chunk, 4 rows x 64 keys per register block (4 loads and 4 broadcasts
        // per 16 multiply-adds), k innermost; keys past the end read as -inf.
        for jv in (0..chunk).step_by(64) {
            let masks: [u16; 4] = std::array::from_fn(|q| tail(chunk.saturating_sub(jv + 16 * q)));
            for r0 in (0..count).step_by(4) {
                let rn = (count - r0).min(4);
                let mut s = [[_mm512_setzero_ps(); 4]; 4];
                for k in 0..dk {
                    let brow = bp.add(k * m + j0 + jv);
                    let bk: [__m512; 4] = std::array::from_fn(|q| _mm512_maskz_loadu_ps(masks[q], brow.add(16 * q)));
                    for (i, si) in s.iter_mut().enumerate().take(rn) {
                        let qa = _mm512_set1_ps(queries[(r0 + i) * dk + k]);
                        for q in 0..4 {
                            si[q] = _mm512_fmadd_ps(qa, bk[q], si[q]);
                        }
                    }
                }
                for (i, si) in s.iter().enumerate().take(rn) {
                    for q in 0..4 {
                        if masks[q] != 0 {
                            let v = _mm512_mask_blend_ps(masks[q], _mm512_set1_ps(f32::NEG_INFINITY), si[q]);
                            _mm512_storeu_ps(sp.add((r0 + i) * KEY_CHUNK + jv + 16 * q), v);
                        }
                    }
                }
            }
        }
        // Online softmax: new maximum, rescale what was accumulated, exponentiate the chunk.
        let vectors = chunk.div_ceil(16);
        for i in 0..count {
            let srow = sp.add(i * KEY_CHUNK);
            let mut vmax = _mm512_set1_ps(f32::NEG_INFINITY);
            for q in 0..vectors {
                vmax = _mm512_max_ps(vmax, _mm512_loadu_ps(srow.add(16 * q)));
            }
            let max = _mm512_reduce_max_ps(vmax).max(row_max[i]);
            if max > row_max[i] {
                let correction = if row_max[i] == f32::NEG_INFINITY { 0.0 } else { exp_nonpositive::<Fused>(row_max[i] - max) };
                row_sum[i] *= correction;
                let arow = ap.add(i * dv);
                let c = _mm512_set1_ps(correction);
                for c0 in (0..dv).step_by(16) {
                    let mask = tail(dv - c0);
                    _mm512_mask_storeu_ps(arow.add(c0), mask, _mm512_mul_ps(c, _mm512_maskz_loadu_ps(mask, arow.add(c0))));
                }
                row_max[i] = max;
            }
            let vm = _mm512_set1_ps(max);
            let mut vsum = _mm512_setzero_ps();
            for q in 0..vectors {
                let mask = tail(chunk - 16 * q);
                let p = _mm512_maskz_mov_ps(mask, exp16(_mm512_sub_ps(_mm512_loadu_ps(srow.add(16 * q)), vm)));
                _mm512_storeu_ps(srow.add(16 * q), p);
                vsum = _mm512_add_ps(vsum, p);
            }
            row_sum[i] += _mm512_reduce_add_ps(vsum);
        }
        // Context: 4 rows x 64 columns of accumulators over the chunk's keys.
        for r0 in (0..count).step_by(4) {
            let rn = (count - r0).min(4);
            for c0 in (0..dv).step_by(64) {
                let masks: [u16; 4] = std::array::from_fn(|q| tail(dv.saturating_sub(c0 + 16 * q)));
                let mut acc4 = [[_mm512_setzero_ps(); 4]; 4];
                for (rr, accr) in acc4.iter_mut().enumerate().take(rn) {
                    let arow = ap.add((r0 + rr) * dv + c0);
                    for q in 0..4 {
                        accr[q] = _mm512_maskz_loadu_ps(masks[q], arow.add(16 * q));
                    }
                }
                for jj in 0..chunk {
                    let vrow = vp.add((j0 + jj) * dv + c0);
                    let vq: [__m512; 4] = std::array::from_fn(|q| _mm512_maskz_loadu_ps(masks[q], vrow.add(16 * q)));
                    for (rr, accr) in acc4.iter_mut().enumerate().take(rn) {
                        let p = _mm512_set1_ps(*sp.add((r0 + rr) * KEY_CHUNK + jj));
                        for q in 0..4 {
                            accr[q] = _mm512_fmadd_ps(p, vq[q], accr[q]);
                        }
                    }
                }
                for (rr, accr) in acc4.iter().enumerate().take(rn) {
                    let arow = ap.add((r0 + rr) * dv + c0);
                    for q in 0..4 {
                        _mm512_mask_storeu_ps(arow.add(16 * q), masks[q], accr[q]);
                    }
                }
            }
        }
        j0 += chunk;
    }
    for (i, r) in rows.enumerate() {
        let norm = _mm512_set1_ps(1.0 / row_sum[i]);
        for c0 in (0..dv).step_by(16) {
            let mask = tail(dv - c0);
            _mm512_mask_storeu_ps(out.add(r * dv + c0), mask, _mm512_mul_ps(norm, _mm512_maskz_loadu_ps(mask, ap.add(i * dv + c0))));
        }
    }
}

/// Query rows per block of the AVX2 kernel (four register blocks of `AVX2_RB` rows).
#[cfg(target_arch = "x86_64")]
const AVX2_ROWS: usize = 24;
/// Rows per register block of the AVX2 kernel: 6 rows x 16 columns of accumulators are 12 of
/// the 16 ymm registers, leaving two for the other operand and one for the broadcast.
#[cfg(target_arch = "x86_64")]
const AVX2_RB: usize = 6;
/// Keys per chunk of the AVX2 kernel: the chunk's scores (24 x 128) stay in L1.
#[cfg(target_arch = "x86_64")]
const AVX2_KEY_CHUNK: usize = 128;

/// e^x for x <= 0 on 8 lanes, the same range reduction and polynomial as `exp_nonpositive`.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn exp8(x: std::arch::x86_64::__m256) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::*;
    const ROUND: f32 = 12_582_912.0;
    let x = _mm256_max_ps(x, _mm256_set1_ps(-87.0));
    let shifted = _mm256_fmadd_ps(x, _mm256_set1_ps(std::f32::consts::LOG2_E), _mm256_set1_ps(ROUND));
    let n = _mm256_sub_ps(shifted, _mm256_set1_ps(ROUND));
    let n_bits = _mm256_sub_epi32(_mm256_castps_si256(shifted), _mm256_set1_epi32(ROUND.to_bits() as i32));
    let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(1.428_606_8e-6), _mm256_fnmadd_ps(n, _mm256_set1_ps(0.693_145_75), x));
    let mut p = _mm256_set1_ps(1.0 / 5040.0);
    for c in [1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
        p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(c));
    }
    let e = _mm256_castsi256_ps(_mm256_add_epi32(_mm256_castps_si256(p), _mm256_slli_epi32::<23>(n_bits)));
    _mm256_and_ps(e, _mm256_cmp_ps::<_CMP_GE_OQ>(x, _mm256_set1_ps(EXP_FLUSH)))
}

/// All-ones in the first `n` (<= 8) lanes: the mask of `vmaskmovps`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn prefix8(n: usize) -> std::arch::x86_64::__m256i {
    use std::arch::x86_64::*;
    _mm256_cmpgt_epi32(_mm256_set1_epi32(n.min(8) as i32), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7))
}

#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn hmax8(v: std::arch::x86_64::__m256) -> f32 {
    use std::arch::x86_64::*;
    let m = _mm_max_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
    let m = _mm_max_ps(m, _mm_movehl_ps(m, m));
    _mm_cvtss_f32(_mm_max_ss(m, _mm_shuffle_ps::<1>(m, m)))
}

#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn hsum8(v: std::arch::x86_64::__m256) -> f32 {
    use std::arch::x86_64::*;
    let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
    let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
    _mm_cvtss_f32(_mm_add_ss(s, _mm_shuffle_ps::<1>(s, s)))
}

/// Scores of RN query rows against 16 keys: `s[i] = sum_k q[i][k] * b[k][j..j + 16]`, k
/// innermost; keys past `left` read as 0 and are stored as -inf.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn avx2_scores<const RN: usize>(dk: usize, m: usize, queries: *const f32, brow0: *const f32, left: usize, dst: *mut f32) {
    use std::arch::x86_64::*;
    let full = left >= 16;
    let masks = [prefix8(left), prefix8(left.saturating_sub(8))];
    let mut s = [[_mm256_setzero_ps(); 2]; RN];
    for k in 0..dk {
        let brow = brow0.add(k * m);
        let bk = if full {
            [_mm256_loadu_ps(brow), _mm256_loadu_ps(brow.add(8))]
        } else {
            [_mm256_maskload_ps(brow, masks[0]), _mm256_maskload_ps(brow.add(8), masks[1])]
        };
        for (i, si) in s.iter_mut().enumerate() {
            let q = _mm256_set1_ps(*queries.add(i * dk + k));
            si[0] = _mm256_fmadd_ps(q, bk[0], si[0]);
            si[1] = _mm256_fmadd_ps(q, bk[1], si[1]);
        }
    }
    let minus_inf = _mm256_set1_ps(f32::NEG_INFINITY);
    for (i, si) in s.iter().enumerate() {
        for h in 0..2 {
            let v = if full { si[h] } else { _mm256_blendv_ps(minus_inf, si[h], _mm256_castsi256_ps(masks[h])) };
            _mm256_storeu_ps(dst.add(i * AVX2_KEY_CHUNK + 8 * h), v);
        }
    }
}

/// The context of RN rows over one chunk of keys, 16 columns: `acc[i] += sum_j p[i][j] v[j]`,
/// the accumulators in registers for the whole chunk. Columns past `cols` are left alone.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn avx2_context<const RN: usize>(chunk: usize, dv: usize, probs: *const f32, v0: *const f32, cols: usize, acc: *mut f32) {
    use std::arch::x86_64::*;
    let full = cols >= 16;
    let masks = [prefix8(cols), prefix8(cols.saturating_sub(8))];
    let mut c = [[_mm256_setzero_ps(); 2]; RN];
    for (i, ci) in c.iter_mut().enumerate() {
        let row = acc.add(i * dv);
        *ci = if full { [_mm256_loadu_ps(row), _mm256_loadu_ps(row.add(8))] } else { [_mm256_maskload_ps(row, masks[0]), _mm256_maskload_ps(row.add(8), masks[1])] };
    }
    for j in 0..chunk {
        let vrow = v0.add(j * dv);
        let vj = if full { [_mm256_loadu_ps(vrow), _mm256_loadu_ps(vrow.add(8))] } else { [_mm256_maskload_ps(vrow, masks[0]), _mm256_maskload_ps(vrow.add(8), masks[1])] };
        for (i, ci) in c.iter_mut().enumerate() {
            let p = _mm256_set1_ps(*probs.add(i * AVX2_KEY_CHUNK + j));
            ci[0] = _mm256_fmadd_ps(p, vj[0], ci[0]);
            ci[1] = _mm256_fmadd_ps(p, vj[1], ci[1]);
        }
    }
    for (i, ci) in c.iter().enumerate() {
        let row = acc.add(i * dv);
        if full {
            _mm256_storeu_ps(row, ci[0]);
            _mm256_storeu_ps(row.add(8), ci[1]);
        } else {
            _mm256_maskstore_ps(row, masks[0], ci[0]);
            _mm256_maskstore_ps(row.add(8), masks[1], ci[1]);
        }
    }
}

/// Calls `$f::<RN>` for a run-time row count `$rn` of 1..=AVX2_RB, so that every register
/// block has a constant size (its accumulators then stay in registers).
#[cfg(target_arch = "x86_64")]
macro_rules! with_rows {
    ($rn:expr, $f:ident($($arg:expr),*)) => {
        match $rn {
            6 => $f::<6>($($arg),*),
            5 => $f::<5>($($arg),*),
            4 => $f::<4>($($arg),*),
            3 => $f::<3>($($arg),*),
            2 => $f::<2>($($arg),*),
            _ => $f::<1>($($arg),*),
        }
    };
}

/// The AVX2 + FMA block: the AVX-512 plan on 8-lane registers. 24 query rows against the keys
/// in chunks of 128 with an online softmax, register blocks of 6 rows x 16 columns for both
/// products (12 accumulators of 16 ymm registers), V streamed once per 24 rows.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn block_avx2(shape: &AttentionShape, scale: f32, a: &[f32], b: &[f32], v: &[f32], out: *mut f32, rows: std::ops::Range<usize>, scores: &mut [f32], acc: &mut [f32], queries: &mut [f32]) {
    use std::arch::x86_64::*;
    let AttentionShape { dk, m, dv, .. } = *shape;
    let count = rows.len();
    for (i, r) in rows.clone().enumerate() {
        for k in 0..dk {
            queries[i * dk + k] = a[r * dk + k] * scale;
        }
    }
    acc[..count * dv].fill(0.0);
    let (bp, vp, sp, ap, qp) = (b.as_ptr(), v.as_ptr(), scores.as_mut_ptr(), acc.as_mut_ptr(), queries.as_ptr());
    let mut row_max = [f32::NEG_INFINITY; AVX2_ROWS];
    let mut row_sum = [0f32; AVX2_ROWS];
    let mut j0 = 0;
    while j0 < m {
        let chunk = (m - j0).min(AVX2_KEY_CHUNK);
        for jv in (0..chunk).step_by(16) {
            for r0 in (0..count).step_by(AVX2_RB) {
                let rn = (count - r0).min(AVX2_RB);
                with_rows!(rn, avx2_scores(dk, m, qp.add(r0 * dk), bp.add(j0 + jv), chunk - jv, sp.add(r0 * AVX2_KEY_CHUNK + jv)));
            }
        }
        // Online softmax: new maximum, rescale what was accumulated, exponentiate the chunk
        // (the -inf past the chunk's end gives 0).
        let vectors = chunk.div_ceil(8);
        for i in 0..count {
            let srow = sp.add(i * AVX2_KEY_CHUNK);
            let mut vmax = _mm256_set1_ps(f32::NEG_INFINITY);
            for q in 0..vectors {
                vmax = _mm256_max_ps(vmax, _mm256_loadu_ps(srow.add(8 * q)));
            }
            let max = hmax8(vmax).max(row_max[i]);
            if max > row_max[i] {
                let correction = if row_max[i] == f32::NEG_INFINITY { 0.0 } else { exp_nonpositive::<Fused>(row_max[i] - max) };
                row_sum[i] *= correction;
                for c in 0..dv {
                    *ap.add(i * dv + c) *= correction;
                }
                row_max[i] = max;
            }
            let vm = _mm256_set1_ps(max);
            let mut vsum = _mm256_setzero_ps();
            for q in 0..vectors {
                let p = exp8(_mm256_sub_ps(_mm256_loadu_ps(srow.add(8 * q)), vm));
                _mm256_storeu_ps(srow.add(8 * q), p);
                vsum = _mm256_add_ps(vsum, p);
            }
            row_sum[i] += hsum8(vsum);
        }
        for r0 in (0..count).step_by(AVX2_RB) {
            let rn = (count - r0).min(AVX2_RB);
            for c0 in (0..dv).step_by(16) {
                with_rows!(rn, avx2_context(chunk, dv, sp.add(r0 * AVX2_KEY_CHUNK), vp.add(j0 * dv + c0), dv - c0, ap.add(r0 * dv + c0)));
            }
        }
        j0 += chunk;
    }
    for (i, r) in rows.enumerate() {
        let norm = 1.0 / row_sum[i];
        for c in 0..dv {
            *out.add(r * dv + c) = *ap.add(i * dv + c) * norm;
        }
    }
}

/// Where one operand's elements are: element (batch item b, row r, column c) at
/// `offset + (b / heads) * batch_stride + (b % heads) * head_stride + r * row_stride + c * col_stride`.
/// Batch items are (sample, head) pairs, so heads can sit interleaved inside each row, as a
/// transformer's fused QKV projection writes them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct OperandLayout {
    pub offset: usize,
    pub heads: usize,
    pub batch_stride: usize,
    pub head_stride: usize,
    pub row_stride: usize,
    pub col_stride: usize,
}

impl OperandLayout {
    /// A dense [batch][rows][cols] tensor.
    pub fn dense(rows: usize, cols: usize) -> Self {
        OperandLayout { offset: 0, heads: 1, batch_stride: rows * cols, head_stride: 0, row_stride: cols, col_stride: 1 }
    }

    #[inline(always)]
    fn base(&self, b: usize) -> usize {
        self.offset + (b / self.heads) * self.batch_stride + (b % self.heads) * self.head_stride
    }

    #[inline(always)]
    fn at(&self, b: usize, r: usize, c: usize) -> usize {
        self.base(b) + r * self.row_stride + c * self.col_stride
    }

    /// One past the largest offset of a [batch][rows][cols] operand (0 when empty).
    fn extent(&self, batch: usize, rows: usize, cols: usize) -> usize {
        if batch == 0 || rows == 0 || cols == 0 || self.heads == 0 {
            return 0;
        }
        self.at(batch - 1, 0, 0).max(self.base(0)) + (rows - 1) * self.row_stride + (cols - 1) * self.col_stride + 1
    }
}

/// The layouts of `a` [batch][n][dk], `b` [batch][dk][m], `v` [batch][m][dv] and the output
/// [batch][n][dv].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct AttentionLayout {
    pub a: OperandLayout,
    pub b: OperandLayout,
    pub v: OperandLayout,
    pub out: OperandLayout,
}

impl AttentionLayout {
    pub fn dense(s: &AttentionShape) -> Self {
        AttentionLayout { a: OperandLayout::dense(s.n, s.dk), b: OperandLayout::dense(s.dk, s.m), v: OperandLayout::dense(s.m, s.dv), out: OperandLayout::dense(s.n, s.dv) }
    }

    /// Transformer heads as a fused projection leaves them: q, k and v are column ranges
    /// starting at `q_offset`, `k_offset`, `v_offset` of [samples][tokens][width] rows, head h
    /// at columns h * head_dim.. of its range, and the output is [samples][tokens][heads][dv].
    /// `b` is then K itself, key-major (element (d, j) at key j's row).
    #[allow(clippy::too_many_arguments)]
    pub fn interleaved_heads(s: &AttentionShape, heads: usize, tokens_q: usize, tokens_k: usize, widths: [usize; 3], offsets: [usize; 3]) -> Self {
        let [wq, wk, wv] = widths;
        let [oq, ok, ov] = offsets;
        AttentionLayout {
            a: OperandLayout { offset: oq, heads, batch_stride: tokens_q * wq, head_stride: s.dk, row_stride: wq, col_stride: 1 },
            b: OperandLayout { offset: ok, heads, batch_stride: tokens_k * wk, head_stride: s.dk, row_stride: 1, col_stride: wk },
            v: OperandLayout { offset: ov, heads, batch_stride: tokens_k * wv, head_stride: s.dv, row_stride: wv, col_stride: 1 },
            out: OperandLayout { offset: 0, heads, batch_stride: tokens_q * heads * s.dv, head_stride: s.dv, row_stride: heads * s.dv, col_stride: 1 },
        }
    }
}

/// Copies a strided operand into a dense [batch][rows][cols] one, reading along whichever
/// axis is contiguous in the source (a key-major K read across its keys misses on every value).
fn densify(x: &[f32], l: &OperandLayout, batch: usize, rows: usize, cols: usize) -> Vec<f32> {
    let mut out = vec![0f32; batch * rows * cols];
    for bi in 0..batch {
        let dst = &mut out[bi * rows * cols..(bi + 1) * rows * cols];
        let base = l.base(bi);
        if l.row_stride == 1 && l.col_stride != 1 {
            for c in 0..cols {
                let src = &x[base + c * l.col_stride..];
                for r in 0..rows {
                    dst[r * cols + c] = src[r];
                }
            }
        } else {
            for r in 0..rows {
                for c in 0..cols {
                    dst[r * cols + c] = x[base + r * l.row_stride + c * l.col_stride];
                }
            }
        }
    }
    out
}

/// The arithmetic of the two products.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum AttentionPrecision {
    /// f32 throughout: the reference arithmetic of the fp32 plans.
    F32,
    /// Q, K, probabilities and V rounded to bf16, products summed in f32 on AMX-BF16 tiles, the
    /// softmax in f32 (see `attention_bf16`); only where [`AttentionPrecision::bf16_supported`].
    Bf16,
}

impl AttentionPrecision {
    /// True when this CPU has AMX-BF16 (and AVX512-BF16) and the tile state is granted.
    pub fn bf16_supported() -> bool {
        #[cfg(target_arch = "x86_64")]
        return crate::attention_bf16::supported();
        #[cfg(not(target_arch = "x86_64"))]
        false
    }
}

/// One fused attention kernel: its arithmetic and the family whose vector code runs it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Attention {
    pub precision: AttentionPrecision,
    pub isa: Isa,
}

impl Attention {
    /// An error where this CPU cannot run the family, or bf16 where it lacks AMX-BF16.
    pub fn new(precision: AttentionPrecision, isa: Isa) -> Result<Self> {
        isa.check()?;
        if precision == AttentionPrecision::Bf16 && !AttentionPrecision::bf16_supported() {
            return err("bf16 attention needs AMX-BF16 and AVX512-BF16, which this CPU lacks");
        }
        Ok(Attention { precision, isa })
    }

    /// f32 attention on `isa`'s vector width.
    pub fn f32(isa: Isa) -> Result<Self> {
        Attention::new(AttentionPrecision::F32, isa)
    }

    /// The kernel's name as `info` and the profile show it.
    pub fn kernel_name(&self, s: &AttentionShape) -> String {
        let kernel = match (self.precision, self.isa.width()) {
            (AttentionPrecision::Bf16, _) => "amx_bf16_softmax_attention_16x64",
            #[cfg(target_arch = "x86_64")]
            (AttentionPrecision::F32, Width::Avx512) => "avx512_softmax_attention_f32",
            #[cfg(target_arch = "x86_64")]
            (AttentionPrecision::F32, Width::Avx2) => "avx2_softmax_attention_f32",
            (AttentionPrecision::F32, Width::Baseline) => "fused_softmax_attention_f32",
        };
        format!("{kernel} {}x({}x{} . {}x{}) . {}x{}", s.batch, s.n, s.dk, s.dk, s.m, s.m, s.dv)
    }

    /// Runs on dense operands; `threads` splits the query blocks over the current rayon pool.
    #[allow(clippy::too_many_arguments)]
    pub fn run(&self, shape: AttentionShape, scale: f32, a: &[f32], b: &[f32], v: &[f32], out: &mut [f32], threads: usize) -> Result<()> {
        let AttentionShape { batch, n, dk, m, dv } = shape;
        for (name, got, want) in [("A", a.len(), batch * n * dk), ("B", b.len(), batch * dk * m), ("V", v.len(), batch * m * dv), ("output", out.len(), batch * n * dv)] {
            if got != want {
                return err(format!("attention {shape:?}: {name} has {got} values, expected {want}"));
            }
        }
        if m == 0 {
            return err("attention over zero keys");
        }
        if self.precision == AttentionPrecision::Bf16 {
            #[cfg(target_arch = "x86_64")]
            crate::attention_bf16::attention(shape, &AttentionLayout::dense(&shape), scale, a, b, v, out, threads);
            return Ok(());
        }
        let width = self.isa.width();
        let block_rows = match width {
            #[cfg(target_arch = "x86_64")]
            Width::Avx512 => WIDE_ROWS,
            #[cfg(target_arch = "x86_64")]
            Width::Avx2 => AVX2_ROWS,
            Width::Baseline => ROWS,
        };
        let blocks = n.div_ceil(block_rows);
        let dst = SharedMut(out.as_mut_ptr());
        parallel::for_each(batch * blocks, threads, |item| {
            let (bi, blk) = (item / blocks, item % blocks);
            let rows = blk * block_rows..((blk + 1) * block_rows).min(n);
            let (a, b, v) = (&a[bi * n * dk..(bi + 1) * n * dk], &b[bi * dk * m..(bi + 1) * dk * m], &v[bi * m * dv..(bi + 1) * m * dv]);
            // SAFETY: each item writes its own rows of its own batch.
            let out = unsafe { dst.ptr().add(bi * n * dv) };
            SCRATCH.with(|s| {
                let mut s = s.borrow_mut();
                match width {
                    #[cfg(target_arch = "x86_64")]
                    Width::Avx512 => {
                        let (scores, acc, queries) = s.buffers(WIDE_ROWS * KEY_CHUNK, WIDE_ROWS * dv, WIDE_ROWS * dk);
                        // SAFETY: the family was checked at construction.
                        unsafe { block_avx512(&shape, scale, a, b, v, out, rows, scores, acc, queries) };
                    }
                    #[cfg(target_arch = "x86_64")]
                    Width::Avx2 => {
                        let (scores, acc, queries) = s.buffers(AVX2_ROWS * AVX2_KEY_CHUNK, AVX2_ROWS * dv, AVX2_ROWS * dk);
                        // SAFETY: the family was checked at construction.
                        unsafe { block_avx2(&shape, scale, a, b, v, out, rows, scores, acc, queries) };
                    }
                    Width::Baseline => {
                        let (scores, acc, _) = s.buffers(ROWS * m, ROWS * dv, 0);
                        #[cfg(target_arch = "aarch64")]
                        block::<Fused>(&shape, scale, a, b, v, out, rows, scores, acc);
                        #[cfg(not(target_arch = "aarch64"))]
                        block::<Plain>(&shape, scale, a, b, v, out, rows, scores, acc);
                    }
                }
            });
        });
        Ok(())
    }

    /// Runs the fused attention on operands in `layout` (any strides; the inputs may be one and
    /// the same buffer). The bf16 kernel reads interleaved heads in place; other cases go through
    /// dense copies.
    #[allow(clippy::too_many_arguments)]
    pub fn run_strided(&self, shape: AttentionShape, layout: &AttentionLayout, scale: f32, a: &[f32], b: &[f32], v: &[f32], out: &mut [f32], threads: usize) -> Result<()> {
        let AttentionShape { batch, n, dk, m, dv } = shape;
        for (name, got, l, rows, cols) in [("A", a.len(), &layout.a, n, dk), ("B", b.len(), &layout.b, dk, m), ("V", v.len(), &layout.v, m, dv), ("output", out.len(), &layout.out, n, dv)] {
            let need = l.extent(batch, rows, cols);
            if got < need || l.heads == 0 {
                return err(format!("attention {shape:?}: {name} has {got} values, its layout {l:?} reaches {need}"));
            }
        }
        if *layout == AttentionLayout::dense(&shape) {
            return self.run(shape, scale, a, b, v, out, threads);
        }
        #[cfg(target_arch = "x86_64")]
        if self.precision == AttentionPrecision::Bf16 && crate::attention_bf16::takes(layout) && m > 0 {
            crate::attention_bf16::attention(shape, layout, scale, a, b, v, out, threads);
            return Ok(());
        }
        let (ad, bd, vd) = (densify(a, &layout.a, batch, n, dk), densify(b, &layout.b, batch, dk, m), densify(v, &layout.v, batch, m, dv));
        let mut od = vec![0f32; batch * n * dv];
        self.run(shape, scale, &ad, &bd, &vd, &mut od, threads)?;
        for bi in 0..batch {
            for r in 0..n {
                let at = layout.out.at(bi, r, 0);
                for c in 0..dv {
                    out[at + c * layout.out.col_stride] = od[(bi * n + r) * dv + c];
                }
            }
        }
        Ok(())
    }
}

/// Per-thread scratch, reused across calls so the hot loop allocates nothing.
#[derive(Default)]
struct Scratch {
    scores: Vec<f32>,
    acc: Vec<f32>,
    queries: Vec<f32>,
}

impl Scratch {
    fn buffers(&mut self, scores: usize, acc: usize, queries: usize) -> (&mut [f32], &mut [f32], &mut [f32]) {
        for (buf, len) in [(&mut self.scores, scores), (&mut self.acc, acc), (&mut self.queries, queries)] {
            if buf.len() < len {
                buf.resize(len, 0.0);
            }
        }
        (&mut self.scores[..scores], &mut self.acc[..acc], &mut self.queries[..queries])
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
            let x = EXP_FLUSH * i as f32 / 200_000.0;
            let rel = ((exp_nonpositive::<Fused>(x) as f64 - (x as f64).exp()) / (x as f64).exp()).abs();
            worst = worst.max(rel);
        }
        assert!(worst < 5e-7, "worst relative error {worst}");
        assert_eq!(exp_nonpositive::<Plain>(0.0), 1.0);
        assert_eq!(exp_nonpositive::<Plain>(-1000.0), 0.0);
        assert_eq!(exp_nonpositive::<Fused>(EXP_FLUSH - 0.5), 0.0);
    }
}
