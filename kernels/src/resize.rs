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
    pub isa: Isa,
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
        Ok(Bilinear {
            channels,
            input,
            output,
            rows: taps(input.0, output.0, mode),
            doubled: doubling(input.1, &col_lo, &col_hi, &col_w),
            col_lo,
            col_hi,
            col_w,
            isa,
        })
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
        let ((ih, iw), (oh, ow)) = (self.input, self.output);
        let mut out = vec![0f32; self.channels * oh * ow];
        let mut vertical = vec![0f32; iw];
        for (c, o) in out.chunks_exact_mut(oh * ow).enumerate() {
            rows::<false>(self, &x[c * ih * iw..(c + 1) * ih * iw], 0..oh, &mut vertical, o);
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
}
