//! AVX-512 VNNI primitives: the register-blocked `vpdpbusd` accumulation, the fused
//! dequantising epilogue and activation quantization. Callers check the ISA first.

/// The matrix-product epilogue: GELU (`crate::gelu::gelu16`) and the residual in the 16-lane epilogue.
pub(crate) const MATMUL_EPILOGUE: crate::isa::Epilogue =
    crate::isa::Epilogue { gelu: true, residual: true };

pub(crate) mod attention;
mod conv;
mod linear;

use std::arch::x86_64::*;

use crate::quantize::ActivationQuant;

/// i32 lanes per register.
pub const LANES: usize = 16;

/// `acc[m][v] += dot4(row m, panel vector v)` over every k-group.
///
/// k-groups are enumerated as (group g, tap t): the panel operand of (g, t) starts at
/// `panel + g * group_stride + taps[t]`, its NV vectors 64 bytes apart (16 lanes x 4 bytes);
/// the row operand of k-group i for row m is the 4 bytes at `rows[m] + i * row_step`.
/// `PANEL_UNSIGNED` says which operand holds the u8 activations.
#[inline]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
pub unsafe fn accumulate<const MR: usize, const NV: usize, const PANEL_UNSIGNED: bool>(
    groups: usize,
    group_stride: usize,
    taps: &[usize],
    panel: *const u8,
    rows: &[*const u8; MR],
    row_step: usize,
) -> [[__m512i; NV]; MR] {
    let mut acc = [[_mm512_setzero_si512(); NV]; MR];
    let mut row_off = 0usize;
    for g in 0..groups {
        let gbase = panel.add(g * group_stride);
        for &t in taps {
            let p = gbase.add(t);
            let mut b = [_mm512_setzero_si512(); NV];
            for (v, bv) in b.iter_mut().enumerate() {
                *bv = _mm512_loadu_si512(p.add(64 * v) as *const _);
            }
            for m in 0..MR {
                let a =
                    _mm512_set1_epi32(std::ptr::read_unaligned(rows[m].add(row_off) as *const i32));
                for v in 0..NV {
                    acc[m][v] = if PANEL_UNSIGNED {
                        _mm512_dpbusd_epi32(acc[m][v], b[v], a)
                    } else {
                        _mm512_dpbusd_epi32(acc[m][v], a, b[v])
                    };
                }
            }
            row_off += row_step;
        }
    }
    acc
}

/// `(acc - correction) * scale + bias` as f32.
#[inline]
#[target_feature(enable = "avx512f")]
pub unsafe fn dequantize(acc: __m512i, correction: __m512i, scale: __m512, bias: __m512) -> __m512 {
    _mm512_fmadd_ps(_mm512_cvtepi32_ps(_mm512_sub_epi32(acc, correction)), scale, bias)
}

/// Stores the lanes selected by `mask` contiguously at `dst` (a masked store when the mask is
/// a prefix, a compaction when the tile spans padding columns).
#[inline]
#[target_feature(enable = "avx512f")]
pub unsafe fn store_selected(dst: *mut f32, mask: u16, v: __m512) {
    if mask == 0xffff {
        _mm512_storeu_ps(dst, v);
    } else {
        _mm512_mask_compressstoreu_ps(dst as *mut _, mask, v);
    }
}

/// 16 floats -> 16 u8 codes held in i32 lanes (ONNX QuantizeLinear: x / scale rounded half to
/// even). The quotient is `x * (1 / scale)` plus one correction step with the exact residual,
/// which gives the correctly rounded x / scale (Markstein) at the cost of three FMA-port ops:
/// `vdivps` was 40% of the quantization's time.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn quantize_lanes(
    x: __m512,
    inv: __m512,
    scale: __m512,
    zp: __m512i,
    floor: __m512i,
) -> __m512i {
    // Clamp in float first so that huge values and NaN (max picks the bound) cannot wrap in
    // the conversion, and so that the residual stays finite.
    let (lo, hi) = (_mm512_set1_ps(-1024.0), _mm512_set1_ps(1024.0));
    let y = _mm512_min_ps(_mm512_max_ps(_mm512_mul_ps(x, inv), lo), hi);
    let residual = _mm512_fnmadd_ps(y, scale, x);
    let f = _mm512_min_ps(_mm512_max_ps(_mm512_fmadd_ps(residual, inv, y), lo), hi);
    let i = _mm512_add_epi32(_mm512_cvtps_epi32(f), zp);
    _mm512_min_epi32(_mm512_max_epi32(i, floor), _mm512_set1_epi32(255))
}

#[target_feature(enable = "avx512f,avx512bw")]
pub unsafe fn quantize_slice(q: &ActivationQuant, src: &[f32], dst: &mut [u8]) {
    let n = src.len().min(dst.len());
    let (inv, scale) = (_mm512_set1_ps(q.reciprocal()), _mm512_set1_ps(q.scale));
    let (zp, floor) = (_mm512_set1_epi32(q.zero_point), _mm512_set1_epi32(q.floor));
    let mut i = 0;
    while i + LANES <= n {
        let codes = quantize_lanes(_mm512_loadu_ps(src.as_ptr().add(i)), inv, scale, zp, floor);
        // A plain 16-byte store: the masked byte store needs AVX-512VL and, without it enabled
        // here, was an out-of-line call per vector.
        _mm_storeu_si128(dst.as_mut_ptr().add(i) as *mut _, _mm512_cvtepi32_epi8(codes));
        i += LANES;
    }
    if i < n {
        let mask = (1u32 << (n - i)) as u16 - 1;
        let codes =
            quantize_lanes(_mm512_maskz_loadu_ps(mask, src.as_ptr().add(i)), inv, scale, zp, floor);
        _mm512_mask_cvtepi32_storeu_epi8(dst.as_mut_ptr().add(i) as *mut _, mask, codes);
    }
}

/// Quantizes up to 4 channel rows of `len` pixels and writes them interleaved (4 bytes per
/// pixel, channel c at byte c) to `dst`, pixel i at word `i * pixel_words`. Missing channels
/// (`None`) get the zero code.
#[target_feature(enable = "avx512f,avx512bw")]
pub unsafe fn quantize_interleave4(
    q: &ActivationQuant,
    rows: [Option<*const f32>; 4],
    len: usize,
    dst: *mut u8,
    pixel_words: usize,
) {
    let scatter = _mm512_mullo_epi32(
        _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15),
        _mm512_set1_epi32(pixel_words as i32),
    );
    let mut i = 0;
    while i < len {
        let left = len - i;
        let mask: u16 = if left >= LANES { 0xffff } else { (1u32 << left) as u16 - 1 };
        let word = quantize_word(q, &rows, i, mask);
        if pixel_words == 1 {
            _mm512_mask_storeu_epi32(dst.add(4 * i) as *mut _, mask, word);
        } else {
            _mm512_mask_i32scatter_epi32::<4>(
                dst.add(4 * i * pixel_words) as *mut _,
                mask,
                scatter,
                word,
            );
        }
        i += LANES;
    }
}

/// Pixels i..i+16 (lanes in `mask`) of up to 4 channel rows as 16 words, channel c at byte c.
#[inline]
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn quantize_word(
    q: &ActivationQuant,
    rows: &[Option<*const f32>; 4],
    i: usize,
    mask: u16,
) -> __m512i {
    let (inv, scale) = (_mm512_set1_ps(q.reciprocal()), _mm512_set1_ps(q.scale));
    let (zp, floor) = (_mm512_set1_epi32(q.zero_point), _mm512_set1_epi32(q.floor));
    let mut word = _mm512_setzero_si512();
    for (c, row) in rows.iter().enumerate() {
        let codes = match row {
            Some(p) => quantize_lanes(_mm512_maskz_loadu_ps(mask, p.add(i)), inv, scale, zp, floor),
            None => _mm512_set1_epi32(q.zero() as i32),
        };
        word = _mm512_or_si512(word, _mm512_sllv_epi32(codes, _mm512_set1_epi32(8 * c as i32)));
    }
    word
}

/// Quantizes 16 channel groups (64 channel rows, `None` for missing channels) of `len` pixels
/// into pixel-major runs: pixel i's 64 bytes (group g at bytes 4g..4g+4) at `dst + 64 i`.
/// 16 words of 16 pixels are transposed in registers, so every store is one whole line.
/// The 64 rows are 64 read streams, more than the hardware prefetchers follow: each row is
/// prefetched `PREFETCH` floats ahead (a 128 -> 32 3x3 conv at 640x192 spent 57% of its time
/// here, reading at 4.5 GB/s).
#[target_feature(enable = "avx512f,avx512bw")]
pub unsafe fn quantize_pixel_major16(
    q: &ActivationQuant,
    groups: &[[Option<*const f32>; 4]; 16],
    len: usize,
    dst: *mut u8,
) {
    const PREFETCH: usize = 128;
    let mut i = 0;
    while i < len {
        if i + PREFETCH < len {
            for rows in groups {
                for p in rows.iter().flatten() {
                    _mm_prefetch::<_MM_HINT_T0>(p.add(i + PREFETCH) as *const i8);
                }
            }
        }
        let left = len - i;
        let mask: u16 = if left >= LANES { 0xffff } else { (1u32 << left) as u16 - 1 };
        let mut words = [_mm512_setzero_ps(); 16];
        for (w, rows) in words.iter_mut().zip(groups) {
            *w = _mm512_castsi512_ps(quantize_word(q, rows, i, mask));
        }
        transpose16(&mut words);
        for (p, w) in words.iter().enumerate().take(left.min(LANES)) {
            _mm512_storeu_ps(dst.add(64 * (i + p)) as *mut f32, *w);
        }
        i += LANES;
    }
}

/// Transposes a 16 x 16 block of f32 held as 16 rows.
#[inline]
#[target_feature(enable = "avx512f")]
pub unsafe fn transpose16(r: &mut [__m512; 16]) {
    // Interleave 32-bit pairs, then 64-bit pairs: s[4k + m], 128-bit lane L, holds column
    // 4L + m of rows 4k..4k+3.
    let mut t = [_mm512_setzero_ps(); 16];
    for k in 0..8 {
        t[2 * k] = _mm512_unpacklo_ps(r[2 * k], r[2 * k + 1]);
        t[2 * k + 1] = _mm512_unpackhi_ps(r[2 * k], r[2 * k + 1]);
    }
    let pd = _mm512_castps_pd;
    let ps = _mm512_castpd_ps;
    let mut s = [_mm512_setzero_ps(); 16];
    for k in 0..4 {
        s[4 * k] = ps(_mm512_unpacklo_pd(pd(t[4 * k]), pd(t[4 * k + 2])));
        s[4 * k + 1] = ps(_mm512_unpackhi_pd(pd(t[4 * k]), pd(t[4 * k + 2])));
        s[4 * k + 2] = ps(_mm512_unpacklo_pd(pd(t[4 * k + 1]), pd(t[4 * k + 3])));
        s[4 * k + 3] = ps(_mm512_unpackhi_pd(pd(t[4 * k + 1]), pd(t[4 * k + 3])));
    }
    // Gather the four 128-bit lanes of each column.
    for m in 0..4 {
        let u0 = _mm512_shuffle_f32x4::<0x44>(s[m], s[4 + m]);
        let u1 = _mm512_shuffle_f32x4::<0xEE>(s[m], s[4 + m]);
        let v0 = _mm512_shuffle_f32x4::<0x44>(s[8 + m], s[12 + m]);
        let v1 = _mm512_shuffle_f32x4::<0xEE>(s[8 + m], s[12 + m]);
        r[m] = _mm512_shuffle_f32x4::<0x88>(u0, v0);
        r[4 + m] = _mm512_shuffle_f32x4::<0xDD>(u0, v0);
        r[8 + m] = _mm512_shuffle_f32x4::<0x88>(u1, v1);
        r[12 + m] = _mm512_shuffle_f32x4::<0xDD>(u1, v1);
    }
}
