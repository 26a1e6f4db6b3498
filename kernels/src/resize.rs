//! Bilinear resize of NCHW planes (ONNX `Resize`, mode linear), separable: each output row is
//! a blend of two input rows (contiguous, vectorises) followed by a horizontal blend with
//! precomputed taps.

use crate::isa::{Isa, Width};
use crate::parallel::{self, SharedMut};
use crate::{err, Result};

/// Where output coordinates map in the input (ONNX `coordinate_transformation_mode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CoordinateMode {
    /// (x + 0.5) / scale - 0.5, clamped: PyTorch `align_corners=False`.
    HalfPixel,
    /// x * (in - 1) / (out - 1): PyTorch `align_corners=True`.
    AlignCorners,
}

/// (low index, high index, weight of high) for every output coordinate.
fn taps(input: usize, output: usize, mode: CoordinateMode) -> Vec<(usize, usize, f32)> {
    (0..output)
        .map(|o| {
            let x = match mode {
                CoordinateMode::HalfPixel => {
                    ((o as f32 + 0.5) * input as f32 / output as f32 - 0.5).max(0.0)
                }
                CoordinateMode::AlignCorners if output > 1 => {
                    o as f32 * (input - 1) as f32 / (output - 1) as f32
                }
                CoordinateMode::AlignCorners => 0.0,
            };
            let lo = (x.floor() as usize).min(input - 1);
            let hi = (lo + 1).min(input - 1);
            (lo, hi, (x - lo as f32).clamp(0.0, 1.0))
        })
        .collect()
}

#[derive(Debug, Clone)]
pub struct Bilinear {
    pub channels: usize,
    pub input: (usize, usize),
    pub output: (usize, usize),
    rows: Vec<(usize, usize, f32)>,
    /// Column taps as separate arrays, so the horizontal blend vectorises with gathers.
    col_lo: Vec<u32>,
    col_hi: Vec<u32>,
    col_w: Vec<f32>,
    /// `Some((w_even, w_odd))` when the columns double (ow = 2 iw, as every upsampling in
    /// MonoFormer's decoder does): inside the row, output 2i blends inputs i-1 and i by w_even
    /// and 2i+1 blends i and i+1 by w_odd, a pattern that vectorises where the gather does not.
    doubled: Option<(f32, f32)>,
    /// The column blend as in-register table lookups, where the family has them and the taps
    /// allow (every other resize: align_corners upsampling, shrinking by up to ~2).
    windows: Option<Windows>,
    pub isa: Isa,
}

/// Input columns per window: one 8-float load (two NEON registers, one AVX2 register).
const WINDOW: usize = 8;

/// The output columns in runs of `lanes` whose taps all fall in the `WINDOW` input columns
/// from the run's `base`: a run is then one window load and two lookups in registers (NEON
/// `tbl`, AVX2 `vpermps`) instead of 2 x `lanes` indexed loads. The same floats as the taps:
/// the lookups only move values, and the blend is the scalar one, lane for lane.
#[derive(Debug, Clone)]
struct Windows {
    base: Vec<u32>,
    /// Per output column, where its low and high taps are in its run's window: lane indices
    /// (AVX2) or the 4 byte indices of the lane (NEON `tbl`).
    lo: Vec<u32>,
    hi: Vec<u32>,
}

impl Windows {
    /// Lanes per run on `isa`, where it has the lookups the windows need.
    fn lanes(isa: Isa) -> Option<usize> {
        match isa.width() {
            #[cfg(target_arch = "x86_64")]
            Width::Avx2 => Some(8),
            #[cfg(target_arch = "aarch64")]
            Width::Baseline if isa != Isa::Portable => Some(4),
            _ => None,
        }
    }

    fn new(iw: usize, lo: &[u32], hi: &[u32], isa: Isa) -> Option<Windows> {
        let lanes = Self::lanes(isa)?;
        if iw < WINDOW {
            return None;
        }
        let index = |r: u32| if lanes == 4 { 0x0302_0100 + r * 0x0404_0404 } else { r };
        let runs = lo.len() / lanes;
        let mut w = Windows { base: Vec::with_capacity(runs), lo: Vec::new(), hi: Vec::new() };
        for run in 0..runs {
            let cols = run * lanes..(run + 1) * lanes;
            // Clamped so that the window stays inside the row.
            let base = (*lo[cols.clone()].iter().min()?).min((iw - WINDOW) as u32);
            for c in cols {
                let (l, h) = (lo[c] - base, hi[c].checked_sub(base)?);
                if l as usize >= WINDOW || h as usize >= WINDOW {
                    return None;
                }
                w.lo.push(index(l));
                w.hi.push(index(h));
            }
            w.base.push(base);
        }
        Some(w)
    }

    /// The column blend of one row (`vertical`: iw floats; `out`: ow).
    ///
    /// # Safety
    /// Built for this family (`Windows::lanes`) and this row's width.
    #[inline(always)]
    unsafe fn blend(&self, k: &Bilinear, vertical: &[f32], out: &mut [f32]) {
        assert!(vertical.len() >= k.input.1 && out.len() >= k.output.1);
        #[cfg(target_arch = "x86_64")]
        let done = self.blend_avx2(vertical, &k.col_w, out);
        #[cfg(target_arch = "aarch64")]
        let done = self.blend_neon(vertical, &k.col_w, out);
        #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
        let done = 0;
        for j in done..k.output.1 {
            let (a, b) = (vertical[k.col_lo[j] as usize], vertical[k.col_hi[j] as usize]);
            out[j] = a + k.col_w[j] * (b - a);
        }
    }

    /// The whole runs; returns the columns done.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn blend_avx2(&self, vertical: &[f32], w: &[f32], out: &mut [f32]) -> usize {
        use std::arch::x86_64::*;
        let v = vertical.as_ptr();
        for (run, &base) in self.base.iter().enumerate() {
            let c = 8 * run;
            let window = _mm256_loadu_ps(v.add(base as usize));
            let lo = _mm256_loadu_si256(self.lo.as_ptr().add(c) as *const __m256i);
            let hi = _mm256_loadu_si256(self.hi.as_ptr().add(c) as *const __m256i);
            let a = _mm256_permutevar8x32_ps(window, lo);
            let b = _mm256_permutevar8x32_ps(window, hi);
            let y = _mm256_add_ps(
                a,
                _mm256_mul_ps(_mm256_loadu_ps(w.as_ptr().add(c)), _mm256_sub_ps(b, a)),
            );
            _mm256_storeu_ps(out.as_mut_ptr().add(c), y);
        }
        8 * self.base.len()
    }

    #[cfg(target_arch = "aarch64")]
    #[target_feature(enable = "neon")]
    unsafe fn blend_neon(&self, vertical: &[f32], w: &[f32], out: &mut [f32]) -> usize {
        use std::arch::aarch64::*;
        let v = vertical.as_ptr();
        for (run, &base) in self.base.iter().enumerate() {
            let c = 4 * run;
            let window = vld1q_u8_x2(v.add(base as usize) as *const u8);
            let lo = vld1q_u8(self.lo.as_ptr().add(c) as *const u8);
            let hi = vld1q_u8(self.hi.as_ptr().add(c) as *const u8);
            let a = vreinterpretq_f32_u8(vqtbl2q_u8(window, lo));
            let b = vreinterpretq_f32_u8(vqtbl2q_u8(window, hi));
            let y = vaddq_f32(a, vmulq_f32(vld1q_f32(w.as_ptr().add(c)), vsubq_f32(b, a)));
            vst1q_f32(out.as_mut_ptr().add(c), y);
        }
        4 * self.base.len()
    }
}

/// The doubling pattern of `Bilinear::doubled`, read off the column taps themselves (so the
/// fast path computes exactly what the taps say), or None.
fn doubling(iw: usize, lo: &[u32], hi: &[u32], w: &[f32]) -> Option<(f32, f32)> {
    if iw < 3 || lo.len() != 2 * iw {
        return None;
    }
    let (we, wo) = (w[2], w[3]);
    (1..iw - 1)
        .all(|i| {
            let (e, o) = (2 * i, 2 * i + 1);
            (lo[e], hi[e], w[e]) == ((i - 1) as u32, i as u32, we)
                && (lo[o], hi[o], w[o]) == (i as u32, (i + 1) as u32, wo)
        })
        .then_some((we, wo))
}

/// The column blend of a doubling resize: the interior pairs from three shifted views of the
/// row (contiguous loads, interleaved stores), the four edge columns from their taps.
#[inline(always)]
fn blend_doubled(k: &Bilinear, vertical: &[f32], out: &mut [f32], we: f32, wo: f32) {
    let iw = k.input.1;
    let (a, b, c) = (&vertical[..iw - 2], &vertical[1..iw - 1], &vertical[2..iw]);
    for (((o, &a), &b), &c) in out[2..2 * iw - 2].chunks_exact_mut(2).zip(a).zip(b).zip(c) {
        o[0] = a + we * (b - a);
        o[1] = b + wo * (c - b);
    }
    for j in [0, 1, 2 * iw - 2, 2 * iw - 1] {
        let (a, b) = (vertical[k.col_lo[j] as usize], vertical[k.col_hi[j] as usize]);
        out[j] = a + k.col_w[j] * (b - a);
    }
}

/// Output row `oy` of one plane: the two input rows it reads blended vertically (contiguous,
/// vectorises), then the blend taken across at the output columns' taps. Vertical first costs
/// one gathered blend per output row and keeps no state between rows, so a convolution can
/// produce its resized input one row at a time (`QConv2d::with_input_resize`).
#[inline(always)]
fn row<const GATHER: bool>(
    k: &Bilinear,
    x: &[f32],
    oy: usize,
    vertical: &mut [f32],
    out: &mut [f32],
) {
    let iw = k.input.1;
    let (y0, y1, wy) = k.rows[oy];
    let (a, b) = (&x[y0 * iw..(y0 + 1) * iw], &x[y1 * iw..(y1 + 1) * iw]);
    for ((v, &a), &b) in vertical[..iw].iter_mut().zip(a).zip(b) {
        *v = a + wy * (b - a);
    }
    if let Some((we, wo)) = k.doubled {
        return blend_doubled(k, vertical, out, we, wo);
    }
    if let Some(windows) = &k.windows {
        // SAFETY: built only for this family and width (`Bilinear::new`).
        return unsafe { windows.blend(k, vertical, out) };
    }
    #[cfg(target_arch = "x86_64")]
    if GATHER {
        // SAFETY: GATHER is set only in the AVX-512 family (checked at construction); every tap indexes the row
        // (`taps` clamps to iw - 1).
        return unsafe { blend_columns_avx512(k, vertical, out) };
    }
    for (((d, &l), &h), &w) in out.iter_mut().zip(&k.col_lo).zip(&k.col_hi).zip(&k.col_w) {
        let (a, b) = (vertical[l as usize], vertical[h as usize]);
        *d = a + w * (b - a);
    }
}

/// 16 output columns per step with two gathers (the indexed loads above stay scalar: the
/// compiler keeps their bounds checks). Same operations in the same order as the scalar loop,
/// no FMA, so both give the same floats.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn blend_columns_avx512(k: &Bilinear, vertical: &[f32], out: &mut [f32]) {
    use std::arch::x86_64::*;
    let n = out.len().min(k.col_w.len());
    let v = vertical.as_ptr();
    let mut i = 0;
    while i + 16 <= n {
        let lo = _mm512_loadu_si512(k.col_lo.as_ptr().add(i) as *const _);
        let hi = _mm512_loadu_si512(k.col_hi.as_ptr().add(i) as *const _);
        let (a, b) = (
            _mm512_i32gather_ps::<4>(lo, v as *const _),
            _mm512_i32gather_ps::<4>(hi, v as *const _),
        );
        let w = _mm512_loadu_ps(k.col_w.as_ptr().add(i));
        _mm512_storeu_ps(
            out.as_mut_ptr().add(i),
            _mm512_add_ps(a, _mm512_mul_ps(w, _mm512_sub_ps(b, a))),
        );
        i += 16;
    }
    for j in i..n {
        let (a, b) = (vertical[k.col_lo[j] as usize], vertical[k.col_hi[j] as usize]);
        out[j] = a + k.col_w[j] * (b - a);
    }
}

#[inline(always)]
fn rows<const GATHER: bool>(
    k: &Bilinear,
    x: &[f32],
    oys: std::ops::Range<usize>,
    vertical: &mut [f32],
    out: &mut [f32],
) {
    let ow = k.output.1;
    for (oy, dst) in oys.zip(out.chunks_exact_mut(ow)) {
        row::<GATHER>(k, x, oy, vertical, dst);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn rows_avx512(
    k: &Bilinear,
    x: &[f32],
    oys: std::ops::Range<usize>,
    vertical: &mut [f32],
    out: &mut [f32],
) {
    rows::<true>(k, x, oys, vertical, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn rows_avx2(
    k: &Bilinear,
    x: &[f32],
    oys: std::ops::Range<usize>,
    vertical: &mut [f32],
    out: &mut [f32],
) {
    rows::<false>(k, x, oys, vertical, out)
}

impl Bilinear {
    /// `input` and `output` are (height, width).
    pub fn new(
        channels: usize,
        input: (usize, usize),
        output: (usize, usize),
        mode: CoordinateMode,
        isa: Isa,
    ) -> Result<Self> {
        isa.check()?;
        if channels == 0 || input.0 == 0 || input.1 == 0 || output.0 == 0 || output.1 == 0 {
            return err(format!("resize of {channels} planes {input:?} -> {output:?}: empty"));
        }
        if input.1 > u32::MAX as usize {
            return err(format!("resize: input width {} too large", input.1));
        }
        let cols = taps(input.1, output.1, mode);
        let col_lo: Vec<u32> = cols.iter().map(|c| c.0 as u32).collect();
        let col_hi: Vec<u32> = cols.iter().map(|c| c.1 as u32).collect();
        let col_w: Vec<f32> = cols.iter().map(|c| c.2).collect();
        let doubled = doubling(input.1, &col_lo, &col_hi, &col_w);
        let windows = match doubled {
            Some(_) => None,
            None => Windows::new(input.1, &col_lo, &col_hi, isa),
        };
        Ok(Bilinear {
            channels,
            input,
            output,
            rows: taps(input.0, output.0, mode),
            doubled,
            windows,
            col_lo,
            col_hi,
            col_w,
            isa,
        })
    }

    /// The kernel's name, with the column blend it takes.
    pub fn name(&self) -> &'static str {
        match (&self.doubled, &self.windows) {
            (Some(_), _) => "separable_bilinear_f32_doubling",
            (None, Some(_)) => "separable_bilinear_f32_windows",
            (None, None) => "separable_bilinear_f32",
        }
    }

    pub fn run(&self, x: &[f32], out: &mut [f32], threads: usize) -> Result<()> {
        let ((ih, iw), (oh, ow)) = (self.input, self.output);
        if x.len() != self.channels * ih * iw || out.len() != self.channels * oh * ow {
            return err(format!(
                "resize {}x{ih}x{iw} -> {oh}x{ow}: got {} in, {} out",
                self.channels,
                x.len(),
                out.len()
            ));
        }
        let dst = SharedMut(out.as_mut_ptr());
        parallel::for_each(self.channels, threads, |c| {
            // SAFETY: plane c of the output is written by this task only.
            let o = unsafe { std::slice::from_raw_parts_mut(dst.ptr().add(c * oh * ow), oh * ow) };
            let mut vertical = vec![0f32; iw];
            self.rows_of_plane(&x[c * ih * iw..(c + 1) * ih * iw], 0..oh, &mut vertical, o);
        });
        Ok(())
    }

    /// The whole resize on the scalar path, into a new buffer (for reference paths).
    pub fn reference(&self, x: &[f32]) -> Vec<f32> {
        let scalar = Bilinear { windows: None, ..self.clone() };
        let ((ih, iw), (oh, ow)) = (self.input, self.output);
        let mut out = vec![0f32; self.channels * oh * ow];
        let mut vertical = vec![0f32; iw];
        for (c, o) in out.chunks_exact_mut(oh * ow).enumerate() {
            rows::<false>(&scalar, &x[c * ih * iw..(c + 1) * ih * iw], 0..oh, &mut vertical, o);
        }
        out
    }

    /// Output rows `oys` of one plane `x` (ih x iw) into `out` (one row of `ow` after another);
    /// `vertical` holds `iw` floats of scratch.
    pub fn rows_of_plane(
        &self,
        x: &[f32],
        oys: std::ops::Range<usize>,
        vertical: &mut [f32],
        out: &mut [f32],
    ) {
        assert!(
            oys.end <= self.output.0
                && x.len() >= self.input.0 * self.input.1
                && vertical.len() >= self.input.1
        );
        assert!(out.len() >= oys.len() * self.output.1);
        match self.isa.width() {
            // SAFETY (both): the family was checked at construction.
            #[cfg(target_arch = "x86_64")]
            Width::Avx512 => unsafe { rows_avx512(self, x, oys, vertical, out) },
            #[cfg(target_arch = "x86_64")]
            Width::Avx2 => unsafe { rows_avx2(self, x, oys, vertical, out) },
            Width::Baseline => rows::<false>(self, x, oys, vertical, out),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The doubling path gives the gather's results to the bit, and is taken exactly where the
    /// columns double.
    #[test]
    fn doubling_columns_match_the_taps_bit_for_bit() {
        for (iw, mode, doubles) in [
            (3, CoordinateMode::HalfPixel, true),
            (4, CoordinateMode::HalfPixel, true),
            (17, CoordinateMode::HalfPixel, true),
            (160, CoordinateMode::HalfPixel, true),
            (2, CoordinateMode::HalfPixel, false),
            (17, CoordinateMode::AlignCorners, false),
        ] {
            let (c, ih) = (2, 5);
            let fast = Bilinear::new(c, (ih, iw), (2 * ih, 2 * iw), mode, Isa::Portable).unwrap();
            assert_eq!(fast.doubled.is_some(), doubles, "width {iw} {mode:?}");
            let gather = Bilinear { doubled: None, ..fast.clone() };
            let x: Vec<f32> =
                (0..c * ih * iw).map(|i| ((i * 7919) % 101) as f32 * 0.37 - 9.0).collect();
            let (mut a, mut b) = (vec![0f32; c * 4 * ih * iw], vec![0f32; c * 4 * ih * iw]);
            fast.run(&x, &mut a, 1).unwrap();
            gather.run(&x, &mut b, 1).unwrap();
            assert!(a.iter().zip(&b).all(|(p, q)| p.to_bits() == q.to_bits()), "width {iw}");
        }
    }

    /// The windowed column blend gives the taps' results to the bit, on every family of this
    /// CPU, and is taken for MonoFormer's align_corners upsamplings where the family has it.
    #[test]
    fn windowed_columns_match_the_taps_bit_for_bit() {
        use CoordinateMode::*;
        let cases = [
            ((5, 40), (10, 80), AlignCorners),
            ((6, 160), (12, 320), AlignCorners),
            ((3, 17), (7, 43), AlignCorners),
            ((3, 9), (3, 9), AlignCorners),
            ((4, 64), (4, 37), HalfPixel),
            ((4, 64), (4, 31), AlignCorners),
            ((2, 30), (2, 101), HalfPixel),
            ((2, 64), (2, 9), HalfPixel),
        ];
        for isa in Isa::supported() {
            for (input, output, mode) in cases {
                let c = 2;
                let fast = Bilinear::new(c, input, output, mode, isa).unwrap();
                if mode == AlignCorners && output.1 == 2 * input.1 {
                    assert_eq!(
                        fast.windows.is_some(),
                        Windows::lanes(isa).is_some(),
                        "{isa} {input:?} -> {output:?}"
                    );
                }
                let scalar = Bilinear { windows: None, ..fast.clone() };
                let n = c * input.0 * input.1;
                let x: Vec<f32> = (0..n).map(|i| ((i * 7919) % 103) as f32 * 0.31 - 11.0).collect();
                let len = c * output.0 * output.1;
                let (mut a, mut b) = (vec![0f32; len], vec![0f32; len]);
                fast.run(&x, &mut a, 2).unwrap();
                scalar.run(&x, &mut b, 1).unwrap();
                let same = a.iter().zip(&b).all(|(p, q)| p.to_bits() == q.to_bits());
                assert!(same, "{isa} {input:?} -> {output:?} {mode:?}");
            }
        }
    }
}
