//! The AVX-512 attention block (f32): 32 query rows against the keys in chunks of 128 with an
//! online softmax, and the 16-lane exponential the GELU epilogue shares.

use crate::attention::{max_rescale, start_block, AttentionShape, EXP_FLUSH};

/// Query rows per block of the AVX-512 kernel.
pub(crate) const WIDE_ROWS: usize = 32;
/// Keys per chunk of the AVX-512 kernel: the chunk's scores (32 x 128) stay in L1.
pub(crate) const KEY_CHUNK: usize = 128;

/// e^x for x <= 0 on 16 lanes, the same range reduction and polynomial as `exp_nonpositive`.
#[inline]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn exp16(x: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512 {
    use std::arch::x86_64::*;
    const ROUND: f32 = 12_582_912.0;
    let x = _mm512_max_ps(x, _mm512_set1_ps(-87.0));
    let shifted =
        _mm512_fmadd_ps(x, _mm512_set1_ps(std::f32::consts::LOG2_E), _mm512_set1_ps(ROUND));
    let n = _mm512_sub_ps(shifted, _mm512_set1_ps(ROUND));
    let n_bits =
        _mm512_sub_epi32(_mm512_castps_si512(shifted), _mm512_set1_epi32(ROUND.to_bits() as i32));
    let r = _mm512_fnmadd_ps(
        n,
        _mm512_set1_ps(1.428_606_8e-6),
        _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693_145_75), x),
    );
    let mut p = _mm512_set1_ps(1.0 / 5040.0);
    for c in [1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
    }
    let e = _mm512_castsi512_ps(_mm512_add_epi32(
        _mm512_castps_si512(p),
        _mm512_slli_epi32::<23>(n_bits),
    ));
    _mm512_maskz_mov_ps(_mm512_cmp_ps_mask::<_CMP_GE_OQ>(x, _mm512_set1_ps(EXP_FLUSH)), e)
}

/// The AVX-512 block: 32 query rows against the keys in chunks of 128 with an online softmax
/// (running maximum and sum per row, the context rescaled when the maximum grows), so that the
/// chunk's scores stay in L1 and V is streamed once per 32 rows, not once per 8 rows and
/// 32 columns as a whole-row softmax needs (at 7680 keys, V is 2 MB: it does not stay in L2).
#[allow(clippy::too_many_arguments)] // the portable `block`'s arguments, one per operand
#[target_feature(enable = "avx512f,avx512bw,avx2,fma")]
pub(crate) unsafe fn block_avx512(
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
    let tail = |left: usize| -> u16 {
        if left >= 16 {
            0xffff
        } else {
            ((1u32 << left) - 1) as u16
        }
    };
    let (bp, vp, sp, ap) = (b.as_ptr(), v.as_ptr(), scores.as_mut_ptr(), acc.as_mut_ptr());
    start_block(a, shape, scale, rows.clone(), queries, acc);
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
                    let bk: [__m512; 4] =
                        std::array::from_fn(|q| _mm512_maskz_loadu_ps(masks[q], brow.add(16 * q)));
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
                            let v = _mm512_mask_blend_ps(
                                masks[q],
                                _mm512_set1_ps(f32::NEG_INFINITY),
                                si[q],
                            );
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
                let correction = max_rescale(row_max[i], max);
                row_sum[i] *= correction;
                let arow = ap.add(i * dv);
                let c = _mm512_set1_ps(correction);
                for c0 in (0..dv).step_by(16) {
                    let mask = tail(dv - c0);
                    _mm512_mask_storeu_ps(
                        arow.add(c0),
                        mask,
                        _mm512_mul_ps(c, _mm512_maskz_loadu_ps(mask, arow.add(c0))),
                    );
                }
                row_max[i] = max;
            }
            let vm = _mm512_set1_ps(max);
            let mut vsum = _mm512_setzero_ps();
            for q in 0..vectors {
                let mask = tail(chunk - 16 * q);
                let p = _mm512_maskz_mov_ps(
                    mask,
                    exp16(_mm512_sub_ps(_mm512_loadu_ps(srow.add(16 * q)), vm)),
                );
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
                    let vq: [__m512; 4] =
                        std::array::from_fn(|q| _mm512_maskz_loadu_ps(masks[q], vrow.add(16 * q)));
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
            _mm512_mask_storeu_ps(
                out.add(r * dv + c0),
                mask,
                _mm512_mul_ps(norm, _mm512_maskz_loadu_ps(mask, ap.add(i * dv + c0))),
            );
        }
    }
}
