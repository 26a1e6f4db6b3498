//! The NEON attention block (f32): the AVX2 plan on 4-lane registers. 24 query rows against
//! the keys in chunks of 128 with an online softmax; register blocks of 4 rows x 16 columns for
//! both products (8 rows x 8 columns for a V of at most 8 columns), the context taking 4 keys per step with by-lane `fmla` (4 probability
//! registers, one per row, hold 4 keys each), V streamed once per 24 rows.
//!
//! NEON is baseline on aarch64, so this is the float attention of every aarch64 family.

use std::arch::aarch64::*;

use crate::attention::{
    finish_block, max_rescale, query_lane_dispatch, query_lanes, start_block, write_lane_rows,
    AttentionShape, EXP2_FLUSH, EXP2_POLY,
};

/// Query rows per block (six register blocks of `NEON_RB` rows).
pub(crate) const NEON_ROWS: usize = 24;
/// Rows per register block: 4 rows x 4 vectors of accumulators are 16 of the 32 registers,
/// leaving 4 for a key's V row (or K row) and 4 for the rows' probabilities (or queries).
const NEON_RB: usize = 4;
/// Keys per chunk: the chunk's scores (24 x 128 floats, 12 KiB) stay in L1.
pub(crate) const NEON_KEY_CHUNK: usize = 128;

/// True when the block takes this shape: whole 4-lane vectors across V's columns.
pub(crate) fn takes(shape: &AttentionShape) -> bool {
    shape.dv.is_multiple_of(4)
}

/// `x`, through an empty `asm!` so the compiler cannot see its value: a constant made once per
/// block and passed through this stays in a register, where otherwise LLVM rebuilds it with a
/// `dup` inside the loop (measured: 39 instructions per 4 exponentials, 15 of them `dup`s).
#[inline(always)]
pub(crate) unsafe fn opaque(x: float32x4_t) -> float32x4_t {
    let mut x = x;
    std::arch::asm!("/* {x:v} */", x = inout(vreg) x, options(pure, nomem, nostack, preserves_flags));
    x
}

/// 16 floats from `src`, of which only the first `left` are read (the rest are 0).
#[inline(always)]
unsafe fn load16(src: *const f32, left: usize) -> [float32x4_t; 4] {
    if left >= 16 {
        return std::array::from_fn(|q| vld1q_f32(src.add(4 * q)));
    }
    let mut padded = [0f32; 16];
    std::ptr::copy_nonoverlapping(src, padded.as_mut_ptr(), left);
    std::array::from_fn(|q| vld1q_f32(padded.as_ptr().add(4 * q)))
}

/// Scores of RN query rows against 16 keys: `s[i] = sum_k q[i][k] * b[k][j..j + 16]`, k
/// innermost; keys past `left` are stored as -inf (their exponential is then 0).
#[inline(always)]
unsafe fn scores<const RN: usize>(
    dk: usize,
    m: usize,
    queries: *const f32,
    brow0: *const f32,
    left: usize,
    dst: *mut f32,
) {
    let mut s = [[vdupq_n_f32(0.0); 4]; RN];
    for k in 0..dk {
        let bk = load16(brow0.add(k * m), left);
        for (i, si) in s.iter_mut().enumerate() {
            let q = *queries.add(i * dk + k);
            for (sq, &b) in si.iter_mut().zip(&bk) {
                *sq = vfmaq_n_f32(*sq, b, q);
            }
        }
    }
    for (i, si) in s.iter().enumerate() {
        let row = dst.add(i * NEON_KEY_CHUNK);
        for (q, &v) in si.iter().enumerate() {
            vst1q_f32(row.add(4 * q), v);
        }
        for j in left.min(16)..16 {
            *row.add(j) = f32::NEG_INFINITY;
        }
    }
}

/// The context of RN rows over one chunk of keys, NV vectors of 4 columns:
/// `acc[i] += sum_j p[i][j] v[j]`, the accumulators in registers for the whole chunk.
#[inline(always)]
unsafe fn context<const RN: usize, const NV: usize>(
    chunk: usize,
    dv: usize,
    probs: *const f32,
    v0: *const f32,
    acc: *mut f32,
) {
    let mut c = [[vdupq_n_f32(0.0); NV]; RN];
    for (i, ci) in c.iter_mut().enumerate() {
        for (q, cq) in ci.iter_mut().enumerate() {
            *cq = vld1q_f32(acc.add(i * dv + 4 * q));
        }
    }
    let step = |c: &mut [[float32x4_t; NV]; RN], j: usize, p: &[float32x4_t; RN]| {
        // Key j + L of every row: lane L of its probability register.
        macro_rules! key {
            ($l:literal) => {{
                let vrow = v0.add((j + $l) * dv);
                let vj: [float32x4_t; NV] = std::array::from_fn(|q| vld1q_f32(vrow.add(4 * q)));
                for (ci, &pi) in c.iter_mut().zip(p) {
                    for (cq, &vq) in ci.iter_mut().zip(&vj) {
                        *cq = vfmaq_laneq_f32::<$l>(*cq, vq, pi);
                    }
                }
            }};
        }
        key!(0);
        key!(1);
        key!(2);
        key!(3);
    };
    let whole = chunk - chunk % 4;
    for j in (0..whole).step_by(4) {
        let p: [float32x4_t; RN] =
            std::array::from_fn(|i| vld1q_f32(probs.add(i * NEON_KEY_CHUNK + j)));
        step(&mut c, j, &p);
    }
    for j in whole..chunk {
        let vrow = v0.add(j * dv);
        let vj: [float32x4_t; NV] = std::array::from_fn(|q| vld1q_f32(vrow.add(4 * q)));
        for (i, ci) in c.iter_mut().enumerate() {
            let p = *probs.add(i * NEON_KEY_CHUNK + j);
            for (cq, &vq) in ci.iter_mut().zip(&vj) {
                *cq = vfmaq_n_f32(*cq, vq, p);
            }
        }
    }
    for (i, ci) in c.iter().enumerate() {
        for (q, &cq) in ci.iter().enumerate() {
            vst1q_f32(acc.add(i * dv + 4 * q), cq);
        }
    }
}

/// Calls `$f::<RN>` (or `$f::<RN, NV>`) for run-time counts, so that every register block has a
/// constant size and its accumulators stay in registers.
macro_rules! with_rows {
    ($rn:expr, $f:ident::<_ $(, $nv:literal)?>($($arg:expr),*)) => {
        match $rn {
            8 => $f::<8 $(, $nv)?>($($arg),*),
            7 => $f::<7 $(, $nv)?>($($arg),*),
            6 => $f::<6 $(, $nv)?>($($arg),*),
            5 => $f::<5 $(, $nv)?>($($arg),*),
            4 => $f::<4 $(, $nv)?>($($arg),*),
            3 => $f::<3 $(, $nv)?>($($arg),*),
            2 => $f::<2 $(, $nv)?>($($arg),*),
            _ => $f::<1 $(, $nv)?>($($arg),*),
        }
    };
}

/// One row's chunk of scores (`vectors` x 4, -inf past the keys) -> softmax numerators in
/// place, against the running maximum and sum, the row's context so far rescaled when the
/// maximum grows. Not inlined: alone, its 16 constants and temporaries fit in registers (inlined
/// into the block they were spilled, 36 instructions per 4 exponentials).
#[inline(never)]
unsafe fn softmax_chunk(
    srow: *mut f32,
    vectors: usize,
    row_max: &mut f32,
    row_sum: &mut f32,
    acc_row: *mut f32,
    dv: usize,
) {
    let mut vmax = vdupq_n_f32(f32::NEG_INFINITY);
    for q in 0..vectors {
        vmax = vmaxq_f32(vmax, vld1q_f32(srow.add(4 * q)));
    }
    let max = vmaxvq_f32(vmax).max(*row_max);
    if max > *row_max {
        let correction = max_rescale(*row_max, max);
        *row_sum *= correction;
        for c in 0..dv {
            *acc_row.add(c) *= correction;
        }
        *row_max = max;
    }
    // e^(s - max) as 2^((s - max) log2 e): the query-lane block's exponential, as accurate as
    // a natural one (3e-7) and half its instructions.
    let k = Exp2Constants::new();
    let (vm, log2_e) = (vdupq_n_f32(max), vdupq_n_f32(std::f32::consts::LOG2_E));
    let mut vsum = vdupq_n_f32(0.0);
    for q in 0..vectors {
        let t = vmulq_f32(vsubq_f32(vld1q_f32(srow.add(4 * q)), vm), log2_e);
        let p = exp2_nonpositive4(t, &k);
        vst1q_f32(srow.add(4 * q), p);
        vsum = vaddq_f32(vsum, p);
    }
    *row_sum += vaddvq_f32(vsum);
}

/// One block of up to `NEON_ROWS` query rows. `dv` must be a multiple of 4 ([`takes`]).
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn block_neon(
    shape: &AttentionShape,
    scale: f32,
    a: &[f32],
    b: &[f32],
    v: &[f32],
    out: *mut f32,
    rows: std::ops::Range<usize>,
    scores_buf: &mut [f32],
    acc: &mut [f32],
    queries: &mut [f32],
) {
    let AttentionShape { dk, m, dv, .. } = *shape;
    debug_assert!(takes(shape));
    let count = rows.len();
    start_block(a, shape, scale, rows.clone(), queries, acc);
    let (bp, vp, sp, ap, qp) =
        (b.as_ptr(), v.as_ptr(), scores_buf.as_mut_ptr(), acc.as_mut_ptr(), queries.as_ptr());
    let mut row_max = [f32::NEG_INFINITY; NEON_ROWS];
    let mut row_sum = [0f32; NEON_ROWS];
    let mut j0 = 0;
    while j0 < m {
        let chunk = (m - j0).min(NEON_KEY_CHUNK);
        for jv in (0..chunk).step_by(16) {
            for r0 in (0..count).step_by(NEON_RB) {
                let rn = (count - r0).min(NEON_RB);
                with_rows!(
                    rn,
                    scores::<_>(
                        dk,
                        m,
                        qp.add(r0 * dk),
                        bp.add(j0 + jv),
                        chunk - jv,
                        sp.add(r0 * NEON_KEY_CHUNK + jv)
                    )
                );
            }
        }
        // Online softmax: the new maximum, what was accumulated rescaled to it, the chunk
        // exponentiated (the -inf past its end gives 0).
        let vectors = chunk.div_ceil(4);
        for i in 0..count {
            let (max, sum) = (&mut row_max[i], &mut row_sum[i]);
            softmax_chunk(sp.add(i * NEON_KEY_CHUNK), vectors, max, sum, ap.add(i * dv), dv);
        }
        // Up to 8 columns (position attention's V): blocks of 8 rows, 16 accumulators again.
        let rb = if dv <= 8 { 2 * NEON_RB } else { NEON_RB };
        for r0 in (0..count).step_by(rb) {
            let rn = (count - r0).min(rb);
            let mut c0 = 0;
            while c0 < dv {
                let (probs, vs, accs) =
                    (sp.add(r0 * NEON_KEY_CHUNK), vp.add(j0 * dv + c0), ap.add(r0 * dv + c0));
                match (dv - c0) / 4 {
                    1 => with_rows!(rn, context::<_, 1>(chunk, dv, probs, vs, accs)),
                    2 => with_rows!(rn, context::<_, 2>(chunk, dv, probs, vs, accs)),
                    3 => with_rows!(rn, context::<_, 3>(chunk, dv, probs, vs, accs)),
                    _ => with_rows!(rn, context::<_, 4>(chunk, dv, probs, vs, accs)),
                }
                c0 += 16;
            }
        }
        j0 += chunk;
    }
    finish_block(out, acc, &row_sum, rows, dv);
}

/// Query rows per query-lane block: one per lane.
pub(crate) const QUERY_LANE_ROWS: usize = 4;

/// The shapes of the query-lane block: dk 1..=4, V of up to 8 columns or of 12 or 16 (whole
/// vectors: 16 accumulators of the 32 registers; the tiny model's level-2 position attention
/// has 16).
pub(crate) fn takes_query_lanes(shape: &AttentionShape) -> bool {
    crate::attention::takes_query_lanes(shape, 16) && (shape.dv <= 8 || shape.dv % 4 == 0)
}

/// The constants of `exp2_nonpositive4`, hidden from the optimiser as in `ExpConstants`.
pub(crate) struct Exp2Constants {
    flush: float32x4_t,
    poly: [float32x4_t; 6],
}

impl Exp2Constants {
    #[inline(always)]
    pub(crate) unsafe fn new() -> Self {
        let c = |x: f32| opaque(vdupq_n_f32(x));
        Exp2Constants { flush: c(EXP2_FLUSH), poly: EXP2_POLY.map(c) }
    }
}

/// 2^t for t <= 1/2 on 4 lanes, the split and polynomial of the AVX2 query-lane block: n =
/// round(t), 2^(t - n) in Estrin's order, 2^n into the exponent bits; 0 below `EXP2_FLUSH`
/// (and for a NaN). No clamp: lanes whose 2^n is not a normal float are below the flush bound.
#[inline(always)]
pub(crate) unsafe fn exp2_nonpositive4(t: float32x4_t, k: &Exp2Constants) -> float32x4_t {
    let n = vrndnq_f32(t);
    let r = vsubq_f32(t, n);
    let r2 = vmulq_f32(r, r);
    let low = vfmaq_f32(k.poly[0], k.poly[1], r);
    let mid = vfmaq_f32(k.poly[2], k.poly[3], r);
    let high = vfmaq_f32(k.poly[4], k.poly[5], r);
    let p = vfmaq_f32(low, vfmaq_f32(mid, high, r2), r2);
    let e = vaddq_s32(vreinterpretq_s32_f32(p), vshlq_n_s32::<23>(vcvtnq_s32_f32(t)));
    vreinterpretq_f32_u32(vandq_u32(vreinterpretq_u32_s32(e), vcgeq_f32(t, k.flush)))
}

/// The 4 rows' scores against key j: sum_k q[k] b[k][j], the same rounding in both passes.
#[inline(always)]
unsafe fn lane_scores<const DK: usize>(
    q: &[float32x4_t; DK],
    b: *const f32,
    m: usize,
    j: usize,
) -> float32x4_t {
    let mut s = vmulq_n_f32(q[0], *b.add(j));
    for (k, &qk) in q.iter().enumerate().skip(1) {
        s = vfmaq_n_f32(s, qk, *b.add(k * m + j));
    }
    s
}

/// One block of up to 4 query rows, row i in lane i, against all m keys: the AVX2 query-lane
/// block on 4 lanes (the rows' maximum first, for dk 1 from K's extremes; then per key its
/// scores, exponentials, sum and DV context accumulators, by-lane `fmla` against V's row).
/// Scores minus the maximum in two roundings (product, difference), so never above 0.
#[inline(always)]
unsafe fn query_lane_block<const DK: usize, const DV: usize>(
    shape: &AttentionShape,
    scale: f32,
    a: &[f32],
    b: &[f32],
    v: &[f32],
    out: *mut f32,
    rows: std::ops::Range<usize>,
) {
    let m = shape.m;
    let lanes = query_lanes::<QUERY_LANE_ROWS>(a, DK, scale, rows.clone());
    let q: [float32x4_t; DK] = std::array::from_fn(|k| vld1q_f32(lanes[k].as_ptr()));
    let (bp, vp) = (b.as_ptr(), v.as_ptr());
    let max = if DK == 1 {
        let (mut hi, mut lo) = (vdupq_n_f32(f32::NEG_INFINITY), vdupq_n_f32(f32::INFINITY));
        let whole = m - m % 4;
        for j in (0..whole).step_by(4) {
            let x = vld1q_f32(bp.add(j));
            (hi, lo) = (vmaxq_f32(hi, x), vminq_f32(lo, x));
        }
        let (mut hi, mut lo) = (vmaxvq_f32(hi), vminvq_f32(lo));
        for &x in &b[whole..m] {
            (hi, lo) = (hi.max(x), lo.min(x));
        }
        vmaxq_f32(vmulq_n_f32(q[0], hi), vmulq_n_f32(q[0], lo))
    } else {
        let mut max = vdupq_n_f32(f32::NEG_INFINITY);
        for j in 0..m {
            max = vmaxq_f32(max, lane_scores::<DK>(&q, bp, m, j));
        }
        max
    };
    let consts = Exp2Constants::new();
    let mut sum = vdupq_n_f32(0.0);
    let mut acc = [vdupq_n_f32(0.0); DV];
    // One key's probabilities into the sum and the context: V's row in whole vectors, each
    // column by-lane `fmla`.
    let context = |sum: &mut float32x4_t, acc: &mut [float32x4_t; DV], e, j: usize| {
        *sum = vaddq_f32(*sum, e);
        let vrow = vp.add(j * DV);
        for g in 0..DV / 4 {
            let vg = vld1q_f32(vrow.add(4 * g));
            acc[4 * g] = vfmaq_laneq_f32::<0>(acc[4 * g], e, vg);
            acc[4 * g + 1] = vfmaq_laneq_f32::<1>(acc[4 * g + 1], e, vg);
            acc[4 * g + 2] = vfmaq_laneq_f32::<2>(acc[4 * g + 2], e, vg);
            acc[4 * g + 3] = vfmaq_laneq_f32::<3>(acc[4 * g + 3], e, vg);
        }
        for (d, c) in acc.iter_mut().enumerate().skip(DV / 4 * 4) {
            *c = vfmaq_n_f32(*c, e, *vrow.add(d));
        }
    };
    // Four keys per step: K's values for them in one register per key dimension, each key's
    // scores by-lane (the same products as `lane_scores`).
    let whole = m - m % 4;
    for j in (0..whole).step_by(4) {
        let bk: [float32x4_t; DK] = std::array::from_fn(|k| vld1q_f32(bp.add(k * m + j)));
        macro_rules! key {
            ($l:literal) => {{
                let mut s = vmulq_laneq_f32::<$l>(q[0], bk[0]);
                for (&qk, &bk) in q.iter().zip(&bk).skip(1) {
                    s = vfmaq_laneq_f32::<$l>(s, qk, bk);
                }
                let e = exp2_nonpositive4(vsubq_f32(s, max), &consts);
                context(&mut sum, &mut acc, e, j + $l);
            }};
        }
        key!(0);
        key!(1);
        key!(2);
        key!(3);
    }
    for j in whole..m {
        let e = exp2_nonpositive4(vsubq_f32(lane_scores::<DK>(&q, bp, m, j), max), &consts);
        context(&mut sum, &mut acc, e, j);
    }
    let norm = vdivq_f32(vdupq_n_f32(1.0), sum);
    let mut context = [[0f32; QUERY_LANE_ROWS]; DV];
    for (c, lane) in acc.iter().zip(context.iter_mut()) {
        vst1q_f32(lane.as_mut_ptr(), vmulq_f32(*c, norm));
    }
    write_lane_rows(&context, rows, out);
}

/// The query-lane block for a shape `takes_query_lanes` accepts, DK and DV as constants.
///
/// # Safety
/// `out` holds the batch's [n][dv] output, rows `rows` of which (at most `QUERY_LANE_ROWS`)
/// belong to this block only.
pub(crate) unsafe fn block_query_lanes_neon(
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
        [1, 2, 3, 4, 5, 6, 7, 8, 12] else 16
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp2_is_accurate_on_its_domain() {
        let k = unsafe { Exp2Constants::new() };
        let exp2 = |t: f32| unsafe { vgetq_lane_f32::<0>(exp2_nonpositive4(vdupq_n_f32(t), &k)) };
        let mut worst = 0f64;
        for i in 0..=400_000 {
            let t = EXP2_FLUSH * i as f32 / 400_000.0;
            let want = (t as f64).exp2();
            worst = worst.max((exp2(t) as f64 - want).abs() / want);
        }
        assert!(worst < 3e-7, "worst relative error {worst}");
        assert_eq!(exp2(0.0), 1.0);
        assert_eq!(exp2(EXP2_FLUSH - 0.5), 0.0);
        assert_eq!(exp2(f32::NAN), 0.0);
        for t in [-126.5, -127.0, -150.0, -200.0, -1e6, -1e30, f32::NEG_INFINITY] {
            assert_eq!(exp2(t), 0.0, "2^{t}");
        }
    }
}
