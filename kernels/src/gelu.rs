//! Exact (erf) GELU, 0.5 x (1 + erf(x / sqrt 2)), applied in the epilogue of a quantized matrix
//! product: a transformer MLP's fc1 output goes straight to fc2's quantization, without a
//! separate pass over the [tokens x 4C] hidden tensor (tract's GeluExact: about 1 ms per block).
//!
//! erf by Abramowitz & Stegun 7.1.26 (|error| <= 1.5e-7): 1 - t (a1 + t (a2 + ... + t a5))
//! e^(-z^2), t = 1 / (1 + p |z|), odd in z.

use crate::parallel::{self, SharedMut};

const P: f32 = 0.327_591_1;
const A: [f32; 5] = [0.254_829_6, -0.284_496_74, 1.421_413_7, -1.453_152, 1.061_405_4];

/// erf(z) in f32, the scalar form of the vector kernels' formula.
pub fn erf(z: f32) -> f32 {
    let a = z.abs();
    let t = 1.0 / (1.0 + P * a);
    let poly = t * (A[0] + t * (A[1] + t * (A[2] + t * (A[3] + t * A[4]))));
    let e = 1.0 - poly * (-a * a).exp();
    if z < 0.0 {
        -e
    } else {
        e
    }
}

pub fn gelu(x: f32) -> f32 {
    0.5 * x * (1.0 + erf(x * std::f32::consts::FRAC_1_SQRT_2))
}

/// GELU on 16 lanes.
///
/// # Safety
/// The CPU must have AVX-512F (the caller's kernel family says so).
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx512f")]
pub unsafe fn gelu16(x: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512 {
    use std::arch::x86_64::*;
    let z = _mm512_mul_ps(x, _mm512_set1_ps(std::f32::consts::FRAC_1_SQRT_2));
    let a = _mm512_abs_ps(z);
    let t = _mm512_div_ps(
        _mm512_set1_ps(1.0),
        _mm512_fmadd_ps(_mm512_set1_ps(P), a, _mm512_set1_ps(1.0)),
    );
    let mut poly = _mm512_set1_ps(A[4]);
    for c in [A[3], A[2], A[1], A[0]] {
        poly = _mm512_fmadd_ps(poly, t, _mm512_set1_ps(c));
    }
    poly = _mm512_mul_ps(poly, t);
    let e =
        crate::avx512::attention::exp16(_mm512_sub_ps(_mm512_setzero_ps(), _mm512_mul_ps(a, a)));
    let erf_abs = _mm512_fnmadd_ps(poly, e, _mm512_set1_ps(1.0));
    // erf(z) has the sign of z: 1 + erf = 1 + erf_abs or 1 - erf_abs.
    let negative = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(z, _mm512_setzero_ps());
    let one_plus = _mm512_mask_sub_ps(
        _mm512_add_ps(_mm512_set1_ps(1.0), erf_abs),
        negative,
        _mm512_set1_ps(1.0),
        erf_abs,
    );
    _mm512_mul_ps(_mm512_mul_ps(_mm512_set1_ps(0.5), x), one_plus)
}

/// GELU on 8 lanes (AVX2 + FMA), the same formula as `gelu16`.
///
/// # Safety
/// The CPU must have AVX2 and FMA (the caller's kernel family says so).
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx2,fma")]
pub unsafe fn gelu8(x: std::arch::x86_64::__m256) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::*;
    let z = _mm256_mul_ps(x, _mm256_set1_ps(std::f32::consts::FRAC_1_SQRT_2));
    let a = _mm256_and_ps(z, _mm256_castsi256_ps(_mm256_set1_epi32(0x7fff_ffff)));
    let t = _mm256_div_ps(
        _mm256_set1_ps(1.0),
        _mm256_fmadd_ps(_mm256_set1_ps(P), a, _mm256_set1_ps(1.0)),
    );
    let mut poly = _mm256_set1_ps(A[4]);
    for c in [A[3], A[2], A[1], A[0]] {
        poly = _mm256_fmadd_ps(poly, t, _mm256_set1_ps(c));
    }
    poly = _mm256_mul_ps(poly, t);
    let e = crate::avx2::attention::exp8(_mm256_sub_ps(_mm256_setzero_ps(), _mm256_mul_ps(a, a)));
    let erf_abs = _mm256_fnmadd_ps(poly, e, _mm256_set1_ps(1.0));
    // erf(z) has the sign of z: 1 + erf = 1 + erf_abs or 1 - erf_abs.
    let negative = _mm256_cmp_ps::<_CMP_LT_OQ>(z, _mm256_setzero_ps());
    let one_plus = _mm256_blendv_ps(
        _mm256_add_ps(_mm256_set1_ps(1.0), erf_abs),
        _mm256_sub_ps(_mm256_set1_ps(1.0), erf_abs),
        negative,
    );
    _mm256_mul_ps(_mm256_mul_ps(_mm256_set1_ps(0.5), x), one_plus)
}

/// The NEON GELU's constants, hidden from the optimiser as the exponential's are
/// (`Exp2Constants`): seen, LLVM rebuilt five of them with `mov`/`movk`/`dup` in every step.
#[cfg(target_arch = "aarch64")]
struct GeluConstants {
    exp2: crate::neon::attention::Exp2Constants,
    log2_e: std::arch::aarch64::float32x4_t,
    one: std::arch::aarch64::float32x4_t,
    half: std::arch::aarch64::float32x4_t,
    inv_sqrt2: std::arch::aarch64::float32x4_t,
    p: std::arch::aarch64::float32x4_t,
    a: [std::arch::aarch64::float32x4_t; 5],
}

#[cfg(target_arch = "aarch64")]
impl GeluConstants {
    #[inline(always)]
    unsafe fn new() -> Self {
        use crate::neon::attention::{opaque, Exp2Constants};
        use std::arch::aarch64::vdupq_n_f32;
        let c = |x: f32| opaque(vdupq_n_f32(x));
        GeluConstants {
            exp2: Exp2Constants::new(),
            log2_e: c(std::f32::consts::LOG2_E),
            one: c(1.0),
            half: c(0.5),
            inv_sqrt2: c(std::f32::consts::FRAC_1_SQRT_2),
            p: c(P),
            a: A.map(c),
        }
    }
}

/// GELU on 4 lanes (NEON), the same formula as `gelu8`, with the NEON attention's exponential
/// (in base 2).
///
/// # Safety
/// NEON is baseline on aarch64.
#[cfg(target_arch = "aarch64")]
#[inline(always)]
unsafe fn gelu4(
    x: std::arch::aarch64::float32x4_t,
    k: &GeluConstants,
) -> std::arch::aarch64::float32x4_t {
    use std::arch::aarch64::*;
    let z = vmulq_f32(x, k.inv_sqrt2);
    let a = vabsq_f32(z);
    let t = vdivq_f32(k.one, vfmaq_f32(k.one, k.p, a));
    let mut poly = k.a[4];
    for &c in k.a[..4].iter().rev() {
        poly = vfmaq_f32(c, poly, t);
    }
    poly = vmulq_f32(poly, t);
    // e^(-a^2) as 2^(-a^2 log2 e), the query-lane attention's exponential.
    let e = crate::neon::attention::exp2_nonpositive4(
        vnegq_f32(vmulq_f32(vmulq_f32(a, a), k.log2_e)),
        &k.exp2,
    );
    // vfmsq_f32(a, b, c) = a - b * c.
    let erf_abs = vfmsq_f32(k.one, poly, e);
    // erf(z) has the sign of z: 1 + erf = 1 + erf_abs or 1 - erf_abs.
    let negative = vcltzq_f32(z);
    let one_plus = vbslq_f32(negative, vsubq_f32(k.one, erf_abs), vaddq_f32(k.one, erf_abs));
    vmulq_f32(vmulq_f32(x, k.half), one_plus)
}

/// GELU over `part` on NEON, 4 lanes at a time (a libm `expf` per element cost ~35
/// instructions per value on the A76, counted under qemu).
#[cfg(target_arch = "aarch64")]
fn gelu_neon(part: &mut [f32]) {
    use std::arch::aarch64::*;
    let whole = part.len() - part.len() % 4;
    let (vectors, rest) = part.split_at_mut(whole);
    // SAFETY: NEON is baseline on aarch64; every access is within `vectors`.
    unsafe {
        let k = GeluConstants::new();
        for chunk in vectors.chunks_exact_mut(4) {
            vst1q_f32(chunk.as_mut_ptr(), gelu4(vld1q_f32(chunk.as_ptr()), &k));
        }
    }
    for v in rest {
        *v = gelu(*v);
    }
}

/// GELU over `y` in place, spread over `threads` (the families without a fused epilogue):
/// NEON's vector form for the NEON families, the scalar reference for `portable`.
pub fn gelu_in_place(y: &mut [f32], threads: usize, isa: crate::Isa) {
    const CHUNK: usize = 1 << 14;
    let len = y.len();
    let dst = SharedMut(y.as_mut_ptr());
    parallel::for_each(len.div_ceil(CHUNK), threads, |c| {
        let range = c * CHUNK..((c + 1) * CHUNK).min(len);
        // SAFETY: each chunk is written by one task.
        let part =
            unsafe { std::slice::from_raw_parts_mut(dst.ptr().add(range.start), range.len()) };
        #[cfg(target_arch = "aarch64")]
        if isa != crate::Isa::Portable {
            return gelu_neon(part);
        }
        let _ = isa;
        for v in part {
            *v = gelu(*v);
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_vector_pass_matches_the_scalar_gelu() {
        let x: Vec<f32> = (0..4003).map(|i| (i as f32 - 2001.0) * 0.004 + 0.0013).collect();
        for isa in crate::Isa::supported() {
            let mut y = x.clone();
            gelu_in_place(&mut y, 2, isa);
            for (&v, &g) in x.iter().zip(&y) {
                let want = gelu(v);
                assert!(
                    (g - want).abs() <= 2e-6 * (1.0 + want.abs()),
                    "{isa}: gelu({v}) {g} vs {want}"
                );
            }
        }
    }

    #[test]
    fn erf_and_gelu_are_accurate() {
        // erf against its Taylor series near 0 and known values further out.
        for (z, e) in [
            (0.0f64, 0.0f64),
            (0.5, 0.520_499_877_813_046_5),
            (1.0, 0.842_700_792_949_714_9),
            (2.0, 0.995_322_265_018_952_7),
            (-1.5, -0.966_105_146_475_310_7),
            (6.0, 1.0),
        ] {
            assert!((erf(z as f32) as f64 - e).abs() < 3e-7, "erf({z}) = {} vs {e}", erf(z as f32));
        }
        assert_eq!(gelu(0.0), 0.0);
        assert!((gelu(1.0) - 0.841_344_8).abs() < 1e-6);
        assert!((gelu(-3.0) - -0.004_049_8).abs() < 1e-6);
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            let xs: Vec<f32> = (0..160).map(|i| (i as f32 - 80.0) * 0.1).collect();
            for chunk in xs.chunks(8) {
                let mut out = [0f32; 8];
                // SAFETY: avx2 and fma detected above.
                unsafe {
                    use std::arch::x86_64::*;
                    _mm256_storeu_ps(out.as_mut_ptr(), gelu8(_mm256_loadu_ps(chunk.as_ptr())));
                }
                for (&x, &g) in chunk.iter().zip(&out) {
                    assert!(
                        (g - gelu(x)).abs() <= 1e-6 * (1.0 + x.abs()),
                        "gelu8({x}) = {g} vs {}",
                        gelu(x)
                    );
                }
            }
        }
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx512f") {
            let xs: Vec<f32> = (0..160).map(|i| (i as f32 - 80.0) * 0.1).collect();
            for chunk in xs.chunks(16) {
                let mut out = [0f32; 16];
                // SAFETY: avx512f detected above.
                unsafe {
                    use std::arch::x86_64::*;
                    _mm512_storeu_ps(out.as_mut_ptr(), gelu16(_mm512_loadu_ps(chunk.as_ptr())));
                }
                for (&x, &g) in chunk.iter().zip(&out) {
                    assert!(
                        (g - gelu(x)).abs() <= 1e-6 * (1.0 + x.abs()),
                        "gelu16({x}) = {g} vs {}",
                        gelu(x)
                    );
                }
            }
        }
    }
}
