//! AVX2 primitives for CPUs without AVX-512: the register-blocked u8 x s8 accumulation on
//! 256-bit registers, the fused dequantising epilogue, the stores and activation quantization.
//!
//! The dot step is AVX-VNNI `vpdpbusd` (VEX, ymm) when `VNNI` is true, otherwise an exact
//! emulation: the bytes of each 4-byte group are split into even and odd 16-bit lanes (zero-
//! or sign-extended), and two `vpmaddwd` give `b0*a0 + b2*a2` and `b1*a1 + b3*a3` per 32-bit
//! lane, exactly (at most 2 x 255 x 128 in magnitude). `vpmaddubsw` saturates its i16 pair sums
//! for 8-bit weights, so it is used only for weights within +-32, where it cannot
//! (`accumulate_byte_pairs`: `calibrate --weight-bits 6`).
//!
//! Without VNNI the family does better still by widening once instead of splitting at every
//! step: the activations are quantized straight to 16-bit codes, two channels (or two k) per
//! 32-bit word, and the weights are 16-bit too (the convolution's, packed so) or sign-extended
//! from bytes as they are loaded (the matrix product's), so each step is one `vpmaddwd` and one `vpaddd` per 16 multiply-adds with no
//! splitting and no spilled halves (`accumulate_words`). The products are the same integers;
//! only the operand layout differs from the byte families'.
//!
//! The generic functions here carry no `target_feature` and are `#[inline(always)]`: they are
//! compiled into the callers' two entry points, one built with `avx2,fma,avxvnni`, the other
//! with `avx2,fma` only, so the emulation can never pick up a VNNI instruction from LLVM.

/// The matrix-product epilogue: GELU (`crate::gelu::gelu8`) and the residual in the 8-lane epilogue, both dot steps.
pub(crate) const MATMUL_EPILOGUE: crate::isa::Epilogue =
    crate::isa::Epilogue { gelu: true, residual: true };

pub(crate) mod attention;
mod conv;
pub(crate) mod float_conv;
mod linear;

use std::arch::x86_64::*;

use crate::quantize::ActivationQuant;

/// i32 lanes per register.
pub const LANES: usize = 8;

/// The even and odd bytes of every 16-bit lane, zero-extended (u8 operand).
#[inline(always)]
unsafe fn split_unsigned(x: __m256i) -> [__m256i; 2] {
    [_mm256_and_si256(x, _mm256_set1_epi16(0x00ff)), _mm256_srli_epi16::<8>(x)]
}

/// The even and odd bytes of every 16-bit lane, sign-extended (s8 operand).
#[inline(always)]
unsafe fn split_signed(x: __m256i) -> [__m256i; 2] {
    [_mm256_srai_epi16::<8>(_mm256_slli_epi16::<8>(x)), _mm256_srai_epi16::<8>(x)]
}

/// `acc[m][v] += dot4(row m, panel vector v)` over every k-group, as `avx512::accumulate`
/// with 8-lane vectors: the NV panel vectors of k-group (g, t) start at
/// `panel + g * group_stride + taps[t]`, 32 bytes apart; row m's 4 bytes of k-group i are at
/// `rows[m] + i * row_step`. `PANEL_UNSIGNED` says which operand holds the u8 activations.
#[inline(always)]
pub unsafe fn accumulate<
    const MR: usize,
    const NV: usize,
    const PANEL_UNSIGNED: bool,
    const VNNI: bool,
>(
    groups: usize,
    group_stride: usize,
    taps: &[usize],
    panel: *const u8,
    rows: &[*const u8; MR],
    row_step: usize,
) -> [[__m256i; NV]; MR] {
    let mut acc = [[_mm256_setzero_si256(); NV]; MR];
    let mut row_off = 0usize;
    for g in 0..groups {
        let gbase = panel.add(g * group_stride);
        for &t in taps {
            let p = gbase.add(t);
            if VNNI {
                let mut b = [_mm256_setzero_si256(); NV];
                for (v, bv) in b.iter_mut().enumerate() {
                    *bv = _mm256_loadu_si256(p.add(32 * v) as *const _);
                }
                for m in 0..MR {
                    let a = _mm256_set1_epi32(std::ptr::read_unaligned(
                        rows[m].add(row_off) as *const i32
                    ));
                    for v in 0..NV {
                        acc[m][v] = if PANEL_UNSIGNED {
                            _mm256_dpbusd_avx_epi32(acc[m][v], b[v], a)
                        } else {
                            _mm256_dpbusd_avx_epi32(acc[m][v], a, b[v])
                        };
                    }
                }
            } else {
                let mut b = [[_mm256_setzero_si256(); 2]; NV];
                for (v, bv) in b.iter_mut().enumerate() {
                    let x = _mm256_loadu_si256(p.add(32 * v) as *const _);
                    *bv = if PANEL_UNSIGNED { split_unsigned(x) } else { split_signed(x) };
                }
                for m in 0..MR {
                    let a = _mm256_set1_epi32(std::ptr::read_unaligned(
                        rows[m].add(row_off) as *const i32
                    ));
                    let [even, odd] =
                        if PANEL_UNSIGNED { split_signed(a) } else { split_unsigned(a) };
                    for v in 0..NV {
                        let sum = _mm256_add_epi32(
                            _mm256_madd_epi16(b[v][0], even),
                            _mm256_madd_epi16(b[v][1], odd),
                        );
                        acc[m][v] = _mm256_add_epi32(acc[m][v], sum);
                    }
                }
            }
            row_off += row_step;
        }
    }
    acc
}

/// `acc[m][v] += a . b` over every k-group for operands of two 16-bit values per 32-bit word
/// (the widened layout of the module comment): the NV panel vectors of k-group (g, t) start at
/// `panel + g * group_stride + taps[t]`; row m's word of k-group i is at `rows[m] + i *
/// row_step`. One `vpmaddwd` gives the two products of each word exactly (at most 2 x 255 x 128
/// in magnitude).
///
/// With `WEIGHT_PANEL` the panel holds the weights (the matrix product), kept as bytes in
/// memory (half the footprint of 16-bit values) and sign-extended as they are loaded (16 bytes
/// per vector of 8 words, `vpmovsxbw`: measured as fast as 16-bit weights). Otherwise the rows
/// hold them (the convolution), as 16-bit pairs: widening a broadcast byte pair on every step
/// measured 1.3-1.5x slower there. The activations are 16-bit codes either way.
#[inline(always)]
pub unsafe fn accumulate_words<const MR: usize, const NV: usize, const WEIGHT_PANEL: bool>(
    groups: usize,
    group_stride: usize,
    taps: &[usize],
    panel: *const u8,
    rows: &[*const u8; MR],
    row_step: usize,
) -> [[__m256i; NV]; MR] {
    let zero = [[_mm256_setzero_si256(); NV]; MR];
    accumulate_words_onto::<MR, NV, WEIGHT_PANEL>(
        zero,
        groups,
        group_stride,
        taps,
        panel,
        rows,
        row_step,
    )
}

/// `accumulate_words` added to the partial sums `acc` (a reduction taken in chunks).
#[inline(always)]
pub unsafe fn accumulate_words_onto<const MR: usize, const NV: usize, const WEIGHT_PANEL: bool>(
    mut acc: [[__m256i; NV]; MR],
    groups: usize,
    group_stride: usize,
    taps: &[usize],
    panel: *const u8,
    rows: &[*const u8; MR],
    row_step: usize,
) -> [[__m256i; NV]; MR] {
    // Taps outside, groups inside: the inner loop is two pointers moving by constant strides.
    let weight_stride = taps.len() * row_step;
    for (ti, &t) in taps.iter().enumerate() {
        let mut p = panel.add(t);
        let mut w = ti * row_step;
        for _ in 0..groups {
            let b: [__m256i; NV] = std::array::from_fn(|v| {
                if WEIGHT_PANEL {
                    _mm256_cvtepi8_epi16(_mm_loadu_si128(p.add(16 * v) as *const _))
                } else {
                    _mm256_loadu_si256(p.add(32 * v) as *const _)
                }
            });
            for m in 0..MR {
                let a = _mm256_set1_epi32(std::ptr::read_unaligned(rows[m].add(w) as *const i32));
                for v in 0..NV {
                    acc[m][v] = _mm256_add_epi32(acc[m][v], _mm256_madd_epi16(b[v], a));
                }
            }
            p = p.add(group_stride);
            w += weight_stride;
        }
    }
    acc
}

/// `acc[m][v] += dot4(panel vector v, row m)` over the k-groups at the panel byte offsets
/// `kgroups` (row m's 4 bytes of k-group i at `rows[m] + i * row_step`; `PANEL_UNSIGNED` says
/// which operand holds the u8 activations) for weights within
/// +-`crate::conv::AVX2_BYTE_STEP_MAX_WEIGHT`, in the byte layout of the VNNI path: `vpmaddubsw` multiplies the u8
/// panel by the s8 weights and sums byte pairs into i16 lanes, the lanes of two k-groups are
/// added in i16 (at most 32640: no saturation, so exact), and one `vpmaddwd` with ones widens
/// them into the i32 sums. Three multiplier instructions per 64 multiply-adds, where the words
/// step needs four (`probe peak`).
#[inline(always)]
pub unsafe fn accumulate_byte_pairs_onto<
    const MR: usize,
    const NV: usize,
    const PANEL_UNSIGNED: bool,
>(
    mut acc: [[__m256i; NV]; MR],
    kgroups: &[usize],
    panel: *const u8,
    rows: &[*const u8; MR],
    row_step: usize,
) -> [[__m256i; NV]; MR] {
    let ones = _mm256_set1_epi16(1);
    let broadcast = |m: usize, w: usize| {
        _mm256_set1_epi32(std::ptr::read_unaligned(rows[m].add(w) as *const i32))
    };
    // `vpmaddubsw` takes the u8 operand first.
    let product = |panel: __m256i, row: __m256i| {
        if PANEL_UNSIGNED {
            _mm256_maddubs_epi16(panel, row)
        } else {
            _mm256_maddubs_epi16(row, panel)
        }
    };
    let pairs = kgroups.chunks_exact(2);
    let rest = pairs.remainder();
    let mut w = 0usize;
    for pair in pairs {
        let (p0, p1) = (panel.add(pair[0]), panel.add(pair[1]));
        let b0: [__m256i; NV] =
            std::array::from_fn(|v| _mm256_loadu_si256(p0.add(32 * v) as *const _));
        let b1: [__m256i; NV] =
            std::array::from_fn(|v| _mm256_loadu_si256(p1.add(32 * v) as *const _));
        for (m, acc_row) in acc.iter_mut().enumerate() {
            let (a0, a1) = (broadcast(m, w), broadcast(m, w + row_step));
            for v in 0..NV {
                let s = _mm256_add_epi16(product(b0[v], a0), product(b1[v], a1));
                acc_row[v] = _mm256_add_epi32(acc_row[v], _mm256_madd_epi16(s, ones));
            }
        }
        w += 2 * row_step;
    }
    if let [last] = rest {
        let p = panel.add(*last);
        let b: [__m256i; NV] =
            std::array::from_fn(|v| _mm256_loadu_si256(p.add(32 * v) as *const _));
        for (m, acc_row) in acc.iter_mut().enumerate() {
            let a = broadcast(m, w);
            for v in 0..NV {
                let s = product(b[v], a);
                acc_row[v] = _mm256_add_epi32(acc_row[v], _mm256_madd_epi16(s, ones));
            }
        }
    }
    acc
}

/// `(acc - correction) * scale + bias` as f32, one fused multiply-add like the reference.
#[inline(always)]
pub unsafe fn dequantize(acc: __m256i, correction: __m256i, scale: __m256, bias: __m256) -> __m256 {
    _mm256_fmadd_ps(_mm256_cvtepi32_ps(_mm256_sub_epi32(acc, correction)), scale, bias)
}

/// All-ones in the first `n` (<= 8) i32 lanes: the mask operand of `vmaskmov`.
#[inline(always)]
unsafe fn prefix_mask(n: usize) -> __m256i {
    _mm256_cmpgt_epi32(_mm256_set1_epi32(n as i32), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7))
}

/// Stores the lanes selected by `mask` contiguously at `dst`: one store for all lanes, a masked
/// store for a prefix, lane by lane when the tile spans padding columns (no compress store).
#[inline(always)]
pub unsafe fn store_selected(dst: *mut f32, mask: u16, v: __m256) {
    if mask == 0xff {
        _mm256_storeu_ps(dst, v);
    } else if mask & (mask + 1) == 0 {
        _mm256_maskstore_ps(dst, prefix_mask(mask.count_ones() as usize), v);
    } else {
        let mut lanes = [0f32; LANES];
        _mm256_storeu_ps(lanes.as_mut_ptr(), v);
        let mut at = dst;
        for (j, &y) in lanes.iter().enumerate() {
            if mask & (1 << j) != 0 {
                *at = y;
                at = at.add(1);
            }
        }
    }
}

/// Stores the first `n` (<= 8) lanes at `dst`.
#[inline(always)]
pub unsafe fn store_prefix(dst: *mut f32, n: usize, v: __m256) {
    if n >= LANES {
        _mm256_storeu_ps(dst, v);
    } else {
        _mm256_maskstore_ps(dst, prefix_mask(n), v);
    }
}

/// Up to 8 floats from `src` (`n` of them; the others read as 0 and do not fault).
#[inline(always)]
pub unsafe fn load_prefix(src: *const f32, n: usize) -> __m256 {
    if n >= LANES {
        _mm256_loadu_ps(src)
    } else {
        _mm256_maskload_ps(src, prefix_mask(n))
    }
}

/// 8 floats -> 8 codes in `floor..=ceiling` held in i32 lanes (ONNX QuantizeLinear: x / scale,
/// rounded half to even by `vcvtps2dq` under the default rounding mode), by the corrected
/// product of `avx512::quantize_lanes`.
#[inline(always)]
unsafe fn quantize_lanes(
    x: __m256,
    inv: __m256,
    scale: __m256,
    zp: __m256i,
    (floor, ceiling): (__m256i, __m256i),
) -> __m256i {
    // Clamp in float first so that huge values and NaN (max picks the bound) cannot wrap; the
    // bound is past every code range (16-bit codes included).
    let (lo, hi) = (_mm256_set1_ps(-131072.0), _mm256_set1_ps(131072.0));
    let y = _mm256_min_ps(_mm256_max_ps(_mm256_mul_ps(x, inv), lo), hi);
    let residual = _mm256_fnmadd_ps(y, scale, x);
    let f = _mm256_min_ps(_mm256_max_ps(_mm256_fmadd_ps(residual, inv, y), lo), hi);
    let i = _mm256_add_epi32(_mm256_cvtps_epi32(f), zp);
    _mm256_min_epi32(_mm256_max_epi32(i, floor), ceiling)
}

/// The clamp bounds of `q`'s codes, broadcast.
#[inline(always)]
unsafe fn bounds(q: &ActivationQuant) -> (__m256i, __m256i) {
    (_mm256_set1_epi32(q.floor), _mm256_set1_epi32(q.ceiling))
}

#[target_feature(enable = "avx2,fma")]
pub unsafe fn quantize_slice(q: &ActivationQuant, src: &[f32], dst: &mut [u8]) {
    let n = src.len().min(dst.len());
    let (inv, scale) = (_mm256_set1_ps(q.reciprocal()), _mm256_set1_ps(q.scale));
    let (zp, floor) = (_mm256_set1_epi32(q.zero_point), bounds(q));
    let mut i = 0;
    while i < n {
        let left = (n - i).min(LANES);
        let codes = quantize_lanes(load_prefix(src.as_ptr().add(i), left), inv, scale, zp, floor);
        // i32 -> u16 -> u8 (no saturation happens: the codes are in 0..=255); the two
        // 128-bit halves are joined before the last pack.
        let words = _mm256_permute4x64_epi64::<0b1000>(_mm256_packus_epi32(codes, codes));
        let bytes = _mm_packus_epi16(_mm256_castsi256_si128(words), _mm256_castsi256_si128(words));
        if left == LANES {
            _mm_storel_epi64(dst.as_mut_ptr().add(i) as *mut _, bytes);
        } else {
            let mut tail = [0u8; 16];
            _mm_storeu_si128(tail.as_mut_ptr() as *mut _, bytes);
            dst[i..i + left].copy_from_slice(&tail[..left]);
        }
        i += LANES;
    }
}

/// Quantizes `src` into 16-bit codes (0..=255, zero-extended) at `dst`, `src.len()` of them:
/// the widened operand of `accumulate_words`.
#[target_feature(enable = "avx2,fma")]
pub unsafe fn quantize_slice_words(q: &ActivationQuant, src: &[f32], dst: *mut u16) {
    let n = src.len();
    let (inv, scale) = (_mm256_set1_ps(q.reciprocal()), _mm256_set1_ps(q.scale));
    let (zp, floor) = (_mm256_set1_epi32(q.zero_point), bounds(q));
    let mut i = 0;
    while i < n {
        let left = (n - i).min(LANES);
        let codes = quantize_lanes(load_prefix(src.as_ptr().add(i), left), inv, scale, zp, floor);
        // i32 -> u16 (no saturation: the codes are in 0..=255), the two halves joined.
        let words = _mm256_permute4x64_epi64::<0b1000>(_mm256_packus_epi32(codes, codes));
        let words = _mm256_castsi256_si128(words);
        if left == LANES {
            _mm_storeu_si128(dst.add(i) as *mut _, words);
        } else {
            let mut tail = [0u16; LANES];
            _mm_storeu_si128(tail.as_mut_ptr() as *mut _, words);
            std::ptr::copy_nonoverlapping(tail.as_ptr(), dst.add(i), left);
        }
        i += LANES;
    }
}

/// Quantizes 2 channel rows of `len` pixels into 16-bit codes (8-bit codes zero-extended, or
/// signed 16-bit ones) and writes them interleaved, one 32-bit word per pixel (channel c in half
/// c), to `dst`. A missing channel (`None`) gets the zero code.
#[target_feature(enable = "avx2,fma")]
pub unsafe fn quantize_interleave2_words(
    q: &ActivationQuant,
    rows: [Option<*const f32>; 2],
    len: usize,
    dst: *mut u8,
) {
    let (inv, scale) = (_mm256_set1_ps(q.reciprocal()), _mm256_set1_ps(q.scale));
    let (zp, floor) = (_mm256_set1_epi32(q.zero_point), bounds(q));
    let zero_code = _mm256_set1_epi32(q.zero_code());
    let low_half = _mm256_set1_epi32(0xffff);
    let mut i = 0;
    while i < len {
        let left = (len - i).min(LANES);
        let [c0, c1] = rows.map(|row| match row {
            Some(p) => quantize_lanes(load_prefix(p.add(i), left), inv, scale, zp, floor),
            None => zero_code,
        });
        // A negative 16-bit code fills its lane's upper half with sign bits: masked off.
        let word = _mm256_or_si256(_mm256_and_si256(c0, low_half), _mm256_slli_epi32::<16>(c1));
        store_prefix(dst.add(4 * i) as *mut f32, left, _mm256_castsi256_ps(word));
        i += LANES;
    }
}

/// Quantizes up to 4 channel rows of `len` pixels and writes them interleaved, 4 bytes per
/// pixel (channel c at byte c), to `dst`. Missing channels (`None`) get the zero code.
#[target_feature(enable = "avx2,fma")]
pub unsafe fn quantize_interleave4(
    q: &ActivationQuant,
    rows: [Option<*const f32>; 4],
    len: usize,
    dst: *mut u8,
) {
    let (inv, scale) = (_mm256_set1_ps(q.reciprocal()), _mm256_set1_ps(q.scale));
    let (zp, floor) = (_mm256_set1_epi32(q.zero_point), bounds(q));
    let zero_code = _mm256_set1_epi32(q.zero() as i32);
    let mut i = 0;
    while i < len {
        let left = (len - i).min(LANES);
        let mut word = _mm256_setzero_si256();
        for (c, row) in rows.iter().enumerate() {
            let codes = match row {
                Some(p) => quantize_lanes(load_prefix(p.add(i), left), inv, scale, zp, floor),
                None => zero_code,
            };
            word = _mm256_or_si256(word, _mm256_sllv_epi32(codes, _mm256_set1_epi32(8 * c as i32)));
        }
        let out = dst.add(4 * i) as *mut f32;
        store_prefix(out, left, _mm256_castsi256_ps(word));
        i += LANES;
    }
}
