//! AVX-512 VNNI primitives: the register-blocked `vpdpbusd` accumulation, the fused
//! dequantising epilogue and activation quantization. Callers check the ISA first.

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
                let a = _mm512_set1_epi32(std::ptr::read_unaligned(rows[m].add(row_off) as *const i32));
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

/// 16 floats -> 16 u8 codes held in i32 lanes (ONNX QuantizeLinear rounding: half to even).
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn quantize_lanes(x: __m512, inv: __m512, divisor: __m512, zp: __m512i, use_div: bool) -> __m512i {
    let f = if use_div { _mm512_div_ps(x, divisor) } else { _mm512_mul_ps(x, inv) };
    // Clamp in float first so that huge values and NaN cannot wrap in the conversion.
    let f = _mm512_min_ps(_mm512_max_ps(f, _mm512_set1_ps(-1024.0)), _mm512_set1_ps(1024.0));
    let i = _mm512_add_epi32(_mm512_cvtps_epi32(f), zp);
    _mm512_min_epi32(_mm512_max_epi32(i, _mm512_setzero_si512()), _mm512_set1_epi32(255))
}

#[target_feature(enable = "avx512f,avx512bw")]
pub unsafe fn quantize_slice(q: &ActivationQuant, src: &[f32], dst: &mut [u8]) {
    let n = src.len().min(dst.len());
    let div = _mm512_set1_ps(q.scale);
    let zp = _mm512_set1_epi32(q.zero_point);
    let mut i = 0;
    while i < n {
        let left = n - i;
        let mask: u16 = if left >= LANES { 0xffff } else { (1u32 << left) as u16 - 1 };
        let x = _mm512_maskz_loadu_ps(mask, src.as_ptr().add(i));
        let codes = quantize_lanes(x, div, div, zp, true);
        _mm_mask_storeu_epi8(dst.as_mut_ptr().add(i) as *mut _, mask, _mm512_cvtepi32_epi8(codes));
        i += LANES;
    }
}

/// Quantizes up to 4 channel rows of `len` pixels and writes them interleaved (4 bytes per
/// pixel, channel c at byte c) to `dst`. Missing channels (`None`) get the zero code.
#[target_feature(enable = "avx512f,avx512bw")]
pub unsafe fn quantize_interleave4(q: &ActivationQuant, rows: [Option<*const f32>; 4], len: usize, dst: *mut u8) {
    let div = _mm512_set1_ps(q.scale);
    let zp = _mm512_set1_epi32(q.zero_point);
    let zero_code = _mm512_set1_epi32(q.zero() as i32);
    let mut i = 0;
    while i < len {
        let left = len - i;
        let mask: u16 = if left >= LANES { 0xffff } else { (1u32 << left) as u16 - 1 };
        let mut word = _mm512_setzero_si512();
        for (c, row) in rows.iter().enumerate() {
            let codes = match row {
                Some(p) => quantize_lanes(_mm512_maskz_loadu_ps(mask, p.add(i)), div, div, zp, true),
                None => zero_code,
            };
            word = _mm512_or_si512(word, _mm512_sllv_epi32(codes, _mm512_set1_epi32(8 * c as i32)));
        }
        _mm512_mask_storeu_epi32(dst.add(4 * i) as *mut _, mask, word);
        i += LANES;
    }
}
