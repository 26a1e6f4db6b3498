//! The AVX2 + FMA attention blocks (f32): 24 query rows with keys in the lanes, register
//! blocks of 6 rows x 16 columns, and the 8-lane exponential the GELU epilogue shares; and for
//! few key dimensions and a narrow V, 8 query rows in the lanes (`block_query_lanes_avx2`).

use crate::attention::{
    finish_block, max_rescale, query_lane_dispatch, query_lanes, start_block, write_lane_rows,
    AttentionShape, EXP2_FLUSH, EXP2_POLY, EXP_FLUSH,
};

/// Query rows per block of the AVX2 kernel (four register blocks of `AVX2_RB` rows).
pub(crate) const AVX2_ROWS: usize = 24;
/// Rows per register block of the AVX2 kernel: 6 rows x 16 columns of accumulators are 12 of
/// the 16 ymm registers, leaving two for the other operand and one for the broadcast.
const AVX2_RB: usize = 6;
/// Keys per chunk of the AVX2 kernel: the chunk's scores (24 x 128) stay in L1.
pub(crate) const AVX2_KEY_CHUNK: usize = 128;

/// e^x for x <= 0 on 8 lanes, the same range reduction and polynomial as `exp_nonpositive`.
#[inline]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn exp8(x: std::arch::x86_64::__m256) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::*;
    const ROUND: f32 = 12_582_912.0;
    let x = _mm256_max_ps(x, _mm256_set1_ps(-87.0));
    let shifted =
        _mm256_fmadd_ps(x, _mm256_set1_ps(std::f32::consts::LOG2_E), _mm256_set1_ps(ROUND));
    let n = _mm256_sub_ps(shifted, _mm256_set1_ps(ROUND));
    let n_bits =
        _mm256_sub_epi32(_mm256_castps_si256(shifted), _mm256_set1_epi32(ROUND.to_bits() as i32));
    let r = _mm256_fnmadd_ps(
        n,
        _mm256_set1_ps(1.428_606_8e-6),
        _mm256_fnmadd_ps(n, _mm256_set1_ps(0.693_145_75), x),
    );
    let mut p = _mm256_set1_ps(1.0 / 5040.0);
    for c in [1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
        p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(c));
    }
    let e = _mm256_castsi256_ps(_mm256_add_epi32(
        _mm256_castps_si256(p),
        _mm256_slli_epi32::<23>(n_bits),
    ));
    _mm256_and_ps(e, _mm256_cmp_ps::<_CMP_GE_OQ>(x, _mm256_set1_ps(EXP_FLUSH)))
}

/// All-ones in the first `n` (<= 8) lanes: the mask of `vmaskmovps`.
#[inline(always)]
unsafe fn prefix8(n: usize) -> std::arch::x86_64::__m256i {
    use std::arch::x86_64::*;
    _mm256_cmpgt_epi32(
        _mm256_set1_epi32(n.min(8) as i32),
        _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
    )
}

#[inline(always)]
unsafe fn hmax8(v: std::arch::x86_64::__m256) -> f32 {
    use std::arch::x86_64::*;
    let m = _mm_max_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
    let m = _mm_max_ps(m, _mm_movehl_ps(m, m));
    _mm_cvtss_f32(_mm_max_ss(m, _mm_shuffle_ps::<1>(m, m)))
}

#[inline(always)]
unsafe fn hmin8(v: std::arch::x86_64::__m256) -> f32 {
    use std::arch::x86_64::*;
    let m = _mm_min_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
    let m = _mm_min_ps(m, _mm_movehl_ps(m, m));
    _mm_cvtss_f32(_mm_min_ss(m, _mm_shuffle_ps::<1>(m, m)))
}

#[inline(always)]
unsafe fn hsum8(v: std::arch::x86_64::__m256) -> f32 {
    use std::arch::x86_64::*;
    let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
    let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
    _mm_cvtss_f32(_mm_add_ss(s, _mm_shuffle_ps::<1>(s, s)))
}

/// Scores of RN query rows against 16 keys: `s[i] = sum_k q[i][k] * b[k][j..j + 16]`, k
/// innermost; keys past `left` read as 0 and are stored as -inf.
#[inline(always)]
unsafe fn avx2_scores<const RN: usize>(
    dk: usize,
    m: usize,
    queries: *const f32,
    brow0: *const f32,
    left: usize,
    dst: *mut f32,
) {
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
            let v = if full {
                si[h]
            } else {
                _mm256_blendv_ps(minus_inf, si[h], _mm256_castsi256_ps(masks[h]))
            };
            _mm256_storeu_ps(dst.add(i * AVX2_KEY_CHUNK + 8 * h), v);
        }
    }
}

/// The context of RN rows over one chunk of keys, 16 columns: `acc[i] += sum_j p[i][j] v[j]`,
/// the accumulators in registers for the whole chunk. Columns past `cols` are left alone.
#[inline(always)]
unsafe fn avx2_context<const RN: usize>(
    chunk: usize,
    dv: usize,
    probs: *const f32,
    v0: *const f32,
    cols: usize,
    acc: *mut f32,
) {
    use std::arch::x86_64::*;
    let full = cols >= 16;
    let masks = [prefix8(cols), prefix8(cols.saturating_sub(8))];
    let mut c = [[_mm256_setzero_ps(); 2]; RN];
    for (i, ci) in c.iter_mut().enumerate() {
        let row = acc.add(i * dv);
        *ci = if full {
            [_mm256_loadu_ps(row), _mm256_loadu_ps(row.add(8))]
        } else {
            [_mm256_maskload_ps(row, masks[0]), _mm256_maskload_ps(row.add(8), masks[1])]
        };
    }
    for j in 0..chunk {
        let vrow = v0.add(j * dv);
        let vj = if full {
            [_mm256_loadu_ps(vrow), _mm256_loadu_ps(vrow.add(8))]
        } else {
            [_mm256_maskload_ps(vrow, masks[0]), _mm256_maskload_ps(vrow.add(8), masks[1])]
        };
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

/// `avx2_context` for at most 8 columns (V of 8 columns: the tiny model's level-1 position
/// attention): one vector per row, so no FMA on a masked-off half. (Measured slower: 12-row
/// blocks, and even/odd keys in separate accumulators.)
#[inline(always)]
unsafe fn avx2_context_narrow<const RN: usize>(
    chunk: usize,
    dv: usize,
    probs: *const f32,
    v0: *const f32,
    cols: usize,
    acc: *mut f32,
) {
    use std::arch::x86_64::*;
    let full = cols >= 8;
    let mask = prefix8(cols);
    let load = |p: *const f32| if full { _mm256_loadu_ps(p) } else { _mm256_maskload_ps(p, mask) };
    let mut c = [_mm256_setzero_ps(); RN];
    for (i, ci) in c.iter_mut().enumerate() {
        *ci = load(acc.add(i * dv));
    }
    for j in 0..chunk {
        let vj = load(v0.add(j * dv));
        for (i, ci) in c.iter_mut().enumerate() {
            let p = _mm256_set1_ps(*probs.add(i * AVX2_KEY_CHUNK + j));
            *ci = _mm256_fmadd_ps(p, vj, *ci);
        }
    }
    for (i, ci) in c.iter().enumerate() {
        if full {
            _mm256_storeu_ps(acc.add(i * dv), *ci);
        } else {
            _mm256_maskstore_ps(acc.add(i * dv), mask, *ci);
        }
    }
}

/// Calls `$f::<RN>` for a run-time row count `$rn` of 1..=AVX2_RB, so that every register
/// block has a constant size (its accumulators then stay in registers).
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
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn block_avx2(
    shape: &AttentionShape,
    scale: f32,
    a: &[f32],
    b: &[f32],
    v: &[f32],
    out: *mut f32,
    rows: std::ops::Range<usize>,
    scores: &mut [f32],
    acc: &mut [f32],
    queries: &mut [f32],
) {
    use std::arch::x86_64::*;
    let AttentionShape { dk, m, dv, .. } = *shape;
    let count = rows.len();
    start_block(a, shape, scale, rows.clone(), queries, acc);
    let (bp, vp, sp, ap, qp) =
        (b.as_ptr(), v.as_ptr(), scores.as_mut_ptr(), acc.as_mut_ptr(), queries.as_ptr());
    let mut row_max = [f32::NEG_INFINITY; AVX2_ROWS];
    let mut row_sum = [0f32; AVX2_ROWS];
    let mut j0 = 0;
    while j0 < m {
        let chunk = (m - j0).min(AVX2_KEY_CHUNK);
        for jv in (0..chunk).step_by(16) {
            for r0 in (0..count).step_by(AVX2_RB) {
                let rn = (count - r0).min(AVX2_RB);
                with_rows!(
                    rn,
                    avx2_scores(
                        dk,
                        m,
                        qp.add(r0 * dk),
                        bp.add(j0 + jv),
                        chunk - jv,
                        sp.add(r0 * AVX2_KEY_CHUNK + jv)
                    )
                );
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
                let correction = max_rescale(row_max[i], max);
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
                let (probs, v0, acc0) =
                    (sp.add(r0 * AVX2_KEY_CHUNK), vp.add(j0 * dv + c0), ap.add(r0 * dv + c0));
                if dv - c0 <= 8 {
                    with_rows!(rn, avx2_context_narrow(chunk, dv, probs, v0, dv - c0, acc0));
                } else {
                    with_rows!(rn, avx2_context(chunk, dv, probs, v0, dv - c0, acc0));
                }
            }
        }
        j0 += chunk;
    }
    finish_block(out, acc, &row_sum, rows, dv);
}

/// Query rows per query-lane block: one per lane.
pub(crate) const QUERY_LANE_ROWS: usize = 8;

/// The shapes of the query-lane block: dk 1..=4, V of at most 8 columns (8 accumulators; the
/// exponentials of four keys and the constants take the other 8 registers).
pub(crate) fn takes_query_lanes(shape: &AttentionShape) -> bool {
    crate::attention::takes_query_lanes(shape, 8)
}

/// 2^t for t <= 1/2 on 8 lanes: t = n + r with n = round(t), 2^r by `EXP2_POLY` in Estrin's
/// order (12 cycles of dependent FMAs instead of Horner's 20: the query-lane loop is bound by
/// how many keys' chains the out-of-order window holds), 2^n into the exponent bits. 0 below
/// `EXP2_FLUSH` (and for a NaN). No clamp first: the lanes whose 2^n would not be a normal
/// float are all below the flush bound, and the mask clears them.
#[inline(always)]
unsafe fn exp2_nonpositive8(t: std::arch::x86_64::__m256) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::*;
    let n = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(t);
    let r = _mm256_sub_ps(t, n);
    let c = |i: usize| _mm256_set1_ps(EXP2_POLY[i]);
    let r2 = _mm256_mul_ps(r, r);
    let low = _mm256_fmadd_ps(c(1), r, c(0));
    let mid = _mm256_fmadd_ps(c(3), r, c(2));
    let high = _mm256_fmadd_ps(c(5), r, c(4));
    let p = _mm256_fmadd_ps(_mm256_fmadd_ps(high, r2, mid), r2, low);
    let e = _mm256_castsi256_ps(_mm256_add_epi32(
        _mm256_castps_si256(p),
        _mm256_slli_epi32::<23>(_mm256_cvtps_epi32(n)),
    ));
    _mm256_and_ps(e, _mm256_cmp_ps::<_CMP_GE_OQ>(t, _mm256_set1_ps(EXP2_FLUSH)))
}

/// The 8 rows' scores against key j, in log2 units: sum_k q[k] b[k][j], the same rounding in
/// both passes (for dk 1 the maximum comes from K's extremes instead: see `minus_max`).
#[inline(always)]
unsafe fn lane_scores<const DK: usize>(
    q: &[std::arch::x86_64::__m256; DK],
    b: *const f32,
    m: usize,
    j: usize,
) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::*;
    let mut s = _mm256_mul_ps(q[0], _mm256_broadcast_ss(&*b.add(j)));
    for (k, &qk) in q.iter().enumerate().skip(1) {
        s = _mm256_fmadd_ps(qk, _mm256_broadcast_ss(&*b.add(k * m + j)), s);
    }
    s
}

/// The 8 rows' scores against key j minus their maximum: for dk 1 in one rounding (q b - max
/// fused; at the maximum's key that leaves only the product's rounding error, a few ulps of
/// either sign, which the exponential takes as it is).
#[inline(always)]
unsafe fn minus_max<const DK: usize>(
    q: &[std::arch::x86_64::__m256; DK],
    b: *const f32,
    m: usize,
    j: usize,
    max: std::arch::x86_64::__m256,
) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::*;
    if DK == 1 {
        _mm256_fmsub_ps(q[0], _mm256_broadcast_ss(&*b.add(j)), max)
    } else {
        _mm256_sub_ps(lane_scores::<DK>(q, b, m, j), max)
    }
}

/// One block of up to 8 query rows, row i in lane i, against all m keys: the rows' maximum
/// score first (for dk 1 from K's extremes: q * k is monotone in k), then per key its scores,
/// their exponentials, the sum and DV context accumulators, nothing stored until the end.
#[target_feature(enable = "avx2,fma")]
unsafe fn query_lane_block<const DK: usize, const DV: usize>(
    shape: &AttentionShape,
    scale: f32,
    a: &[f32],
    b: &[f32],
    v: &[f32],
    out: *mut f32,
    rows: std::ops::Range<usize>,
) {
    use std::arch::x86_64::*;
    let m = shape.m;
    let lanes = query_lanes::<QUERY_LANE_ROWS>(a, DK, scale, rows.clone());
    let q: [__m256; DK] = std::array::from_fn(|k| _mm256_loadu_ps(lanes[k].as_ptr()));
    let (bp, vp) = (b.as_ptr(), v.as_ptr());
    let max = if DK == 1 {
        let (mut hi, mut lo) = (_mm256_set1_ps(f32::NEG_INFINITY), _mm256_set1_ps(f32::INFINITY));
        let whole = m - m % 8;
        for j in (0..whole).step_by(8) {
            let x = _mm256_loadu_ps(bp.add(j));
            (hi, lo) = (_mm256_max_ps(hi, x), _mm256_min_ps(lo, x));
        }
        let (mut hi, mut lo) = (hmax8(hi), hmin8(lo));
        for &x in &b[whole..m] {
            (hi, lo) = (hi.max(x), lo.min(x));
        }
        _mm256_max_ps(
            _mm256_mul_ps(q[0], _mm256_set1_ps(hi)),
            _mm256_mul_ps(q[0], _mm256_set1_ps(lo)),
        )
    } else {
        let mut max = _mm256_set1_ps(f32::NEG_INFINITY);
        for j in 0..m {
            max = _mm256_max_ps(max, lane_scores::<DK>(&q, bp, m, j));
        }
        max
    };
    let mut sum = _mm256_setzero_ps();
    let mut acc = [_mm256_setzero_ps(); DV];
    let key = |j: usize, sum: &mut __m256, acc: &mut [__m256; DV], e: __m256| {
        *sum = _mm256_add_ps(*sum, e);
        let vrow = vp.add(j * DV);
        for (d, c) in acc.iter_mut().enumerate() {
            *c = _mm256_fmadd_ps(e, _mm256_broadcast_ss(&*vrow.add(d)), *c);
        }
    };
    // Four keys per step, their exponentials written out one after another: each is a chain
    // of ~30 cycles, and in this order the scheduler finds independent work without waiting
    // for the window to reach the next key (1, 2, 3, 4, 6, 8 keys: 2.0, 1.8, 1.75, 1.65, 1.65,
    // 1.65 ms on the tiny model's 1920 x 1920).
    const UNROLL: usize = 4;
    let whole = m - m % UNROLL;
    for j in (0..whole).step_by(UNROLL) {
        let e: [__m256; UNROLL] =
            std::array::from_fn(|u| exp2_nonpositive8(minus_max::<DK>(&q, bp, m, j + u, max)));
        for (u, &eu) in e.iter().enumerate() {
            key(j + u, &mut sum, &mut acc, eu);
        }
    }
    for j in whole..m {
        let e = exp2_nonpositive8(minus_max::<DK>(&q, bp, m, j, max));
        key(j, &mut sum, &mut acc, e);
    }
    let mut norm = [0f32; QUERY_LANE_ROWS];
    _mm256_storeu_ps(norm.as_mut_ptr(), _mm256_div_ps(_mm256_set1_ps(1.0), sum));
    let mut context = [[0f32; QUERY_LANE_ROWS]; DV];
    for (c, lane) in acc.iter().zip(context.iter_mut()) {
        _mm256_storeu_ps(lane.as_mut_ptr(), _mm256_mul_ps(*c, _mm256_loadu_ps(norm.as_ptr())));
    }
    write_lane_rows(&context, rows, out);
}

/// The query-lane block for a shape `takes_query_lanes` accepts: DK and DV as constants, so
/// that the scores, exponentials and every accumulator stay in registers.
///
/// # Safety
/// AVX2 and FMA are available; `out` holds the batch's [n][dv] output, rows `rows` of which
/// (at most `QUERY_LANE_ROWS`) belong to this block only.
pub(crate) unsafe fn block_query_lanes_avx2(
    shape: &AttentionShape,
    scale: f32,
    a: &[f32],
    b: &[f32],
    v: &[f32],
    out: *mut f32,
    rows: std::ops::Range<usize>,
) {
    debug_assert!(takes_query_lanes(shape) && rows.len() <= QUERY_LANE_ROWS);
    query_lane_dispatch!(
        query_lane_block(shape, scale, a, b, v, out, rows),
        shape,
        [1, 2, 3, 4, 5, 6, 7] else 8
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp2_is_accurate_on_its_domain() {
        use std::arch::x86_64::*;
        if !(is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")) {
            return;
        }
        #[target_feature(enable = "avx2,fma")]
        unsafe fn exp2(t: f32) -> f32 {
            _mm256_cvtss_f32(exp2_nonpositive8(_mm256_set1_ps(t)))
        }
        let mut worst = 0f64;
        for i in 0..=400_000 {
            let t = EXP2_FLUSH * i as f32 / 400_000.0;
            let want = (t as f64).exp2();
            worst = worst.max(((unsafe { exp2(t) }) as f64 - want).abs() / want);
        }
        assert!(worst < 3e-7, "worst relative error {worst}");
        unsafe {
            assert_eq!(exp2(0.0), 1.0);
            assert_eq!(exp2(EXP2_FLUSH - 0.5), 0.0);
            for t in [-126.5, -127.0, -150.0, -200.0, -1e6, -1e30, f32::NEG_INFINITY] {
                assert_eq!(exp2(t), 0.0, "2^{t}");
            }
            assert_eq!(exp2(f32::NAN), 0.0);
            // Just above the flush bound the result is the normal float 2^t, not garbage bits.
            let t = EXP2_FLUSH + 0.25;
            assert!((exp2(t) as f64 / (t as f64).exp2() - 1.0).abs() < 3e-7);
        }
    }
}
