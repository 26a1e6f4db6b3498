//! Max pooling of NCHW planes (ONNX `MaxPool`, no dilation, floor rounding): for each output
//! row the input rows under the window are reduced first (contiguous, vectorises), then the
//! columns of that row at the window's taps. Padding never wins: it is left out, not -inf.
//!
//! tract runs the ResNet stem's 3x3 / 2 pool (64 planes of 96 x 320) in 4.4 ms; this is one read
//! of the input and one write of the output.

use crate::isa::{Isa, Width};
use crate::parallel::{self, SharedMut};
use crate::{err, Result};

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MaxPool2d {
    pub planes: usize,
    /// Input (height, width).
    pub input: (usize, usize),
    pub kernel: [usize; 2],
    pub stride: [usize; 2],
    /// top, left, bottom, right.
    pub pads: [usize; 4],
    /// Output (height, width).
    pub output: (usize, usize),
    pub isa: Isa,
}

/// The input indices under window `o` of one axis: [o * stride - pad, + kernel), clipped.
fn window(
    o: usize,
    stride: usize,
    pad: usize,
    kernel: usize,
    len: usize,
) -> std::ops::Range<usize> {
    let start = (o * stride).saturating_sub(pad);
    let end = (o * stride + kernel).saturating_sub(pad).min(len);
    start..end
}

#[inline(always)]
fn plane(p: &MaxPool2d, x: &[f32], y: &mut [f32], rows: &mut [f32]) {
    let ((h, w), (oh, ow)) = (p.input, p.output);
    for oy in 0..oh {
        let ys = window(oy, p.stride[0], p.pads[0], p.kernel[0], h);
        rows.copy_from_slice(&x[ys.start * w..(ys.start + 1) * w]);
        for iy in ys.start + 1..ys.end {
            for (m, &v) in rows.iter_mut().zip(&x[iy * w..(iy + 1) * w]) {
                *m = m.max(v);
            }
        }
        let out_row = &mut y[oy * ow..(oy + 1) * ow];
        let inside = inside_columns(p);
        for ox in (0..inside.start).chain(inside.end..ow) {
            let xs = window(ox, p.stride[1], p.pads[1], p.kernel[1], w);
            out_row[ox] = rows[xs].iter().copied().fold(f32::NEG_INFINITY, f32::max);
        }
        let out_inside = &mut out_row[inside.clone()];
        if out_inside.is_empty() {
            continue;
        }
        let taps = &rows[inside.start * p.stride[1] - p.pads[1]..];
        match (p.kernel[1], p.stride[1]) {
            (3, 2) => columns::<3, 2>(taps, out_inside),
            (2, 2) => columns::<2, 2>(taps, out_inside),
            (3, 1) => columns::<3, 1>(taps, out_inside),
            _ => {
                for (i, out) in out_inside.iter_mut().enumerate() {
                    let b = i * p.stride[1];
                    *out =
                        taps[b..b + p.kernel[1]].iter().copied().fold(f32::NEG_INFINITY, f32::max);
                }
            }
        }
    }
}

/// The output columns whose whole window is inside the row (no padding under it).
fn inside_columns(p: &MaxPool2d) -> std::ops::Range<usize> {
    let (w, ow) = (p.input.1, p.output.1);
    let (k, s, pad) = (p.kernel[1], p.stride[1], p.pads[1]);
    let start = pad.div_ceil(s).min(ow);
    let end = if w + pad >= k { ((w + pad - k) / s + 1).min(ow) } else { 0 };
    start..end.max(start)
}

/// out[i] = max of taps[i * S..i * S + K]: fixed window and stride so that the loop vectorises
/// (the stem's 3 x 3 / 2 pool went column by column, 69 instructions per output on NEON).
#[inline(always)]
fn columns<const K: usize, const S: usize>(taps: &[f32], out: &mut [f32]) {
    assert!(out.is_empty() || (out.len() - 1) * S + K <= taps.len());
    for (i, o) in out.iter_mut().enumerate() {
        // From -inf as the edges fold (a window of NaNs gives -inf on both paths).
        let mut m = f32::NEG_INFINITY;
        for k in 0..K {
            // SAFETY: i * S + k < (out.len() - 1) * S + K <= taps.len(), asserted above.
            m = m.max(unsafe { *taps.get_unchecked(i * S + k) });
        }
        *o = m;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2")]
unsafe fn plane_avx512(p: &MaxPool2d, x: &[f32], y: &mut [f32], rows: &mut [f32]) {
    plane(p, x, y, rows)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn plane_avx2(p: &MaxPool2d, x: &[f32], y: &mut [f32], rows: &mut [f32]) {
    plane(p, x, y, rows)
}

impl MaxPool2d {
    pub fn new(
        planes: usize,
        input: (usize, usize),
        kernel: [usize; 2],
        stride: [usize; 2],
        pads: [usize; 4],
        isa: Isa,
    ) -> Result<Self> {
        isa.check()?;
        let (h, w) = input;
        if planes == 0 || h == 0 || w == 0 || kernel.contains(&0) || stride.contains(&0) {
            return err(format!(
                "max pool of {planes} planes {h}x{w}, kernel {kernel:?}, stride {stride:?}: empty"
            ));
        }
        let (hp, wp) = (h + pads[0] + pads[2], w + pads[1] + pads[3]);
        if hp < kernel[0]
            || wp < kernel[1]
            || pads[0] >= kernel[0]
            || pads[1] >= kernel[1]
            || pads[2] >= kernel[0]
            || pads[3] >= kernel[1]
        {
            return err(format!(
                "max pool: kernel {kernel:?} and pads {pads:?} do not fit a {h}x{w} input"
            ));
        }
        let output = ((hp - kernel[0]) / stride[0] + 1, (wp - kernel[1]) / stride[1] + 1);
        Ok(MaxPool2d { planes, input, kernel, stride, pads, output, isa })
    }

    /// Runs on `x` ([planes][h][w]) into `y` ([planes][oh][ow]); planes spread over `threads`.
    pub fn run(&self, x: &[f32], y: &mut [f32], threads: usize) -> Result<()> {
        let ((h, w), (oh, ow)) = (self.input, self.output);
        if x.len() != self.planes * h * w || y.len() != self.planes * oh * ow {
            return err(format!(
                "max pool {}x{h}x{w} -> {oh}x{ow}: got {} in, {} out",
                self.planes,
                x.len(),
                y.len()
            ));
        }
        let width = self.isa.width();
        let dst = SharedMut(y.as_mut_ptr());
        parallel::for_each(self.planes, threads, |c| {
            // SAFETY: plane c of the output is written by this task only.
            let out =
                unsafe { std::slice::from_raw_parts_mut(dst.ptr().add(c * oh * ow), oh * ow) };
            let src = &x[c * h * w..(c + 1) * h * w];
            let mut rows = vec![0f32; w];
            match width {
                // SAFETY (both): the family was checked at construction.
                #[cfg(target_arch = "x86_64")]
                Width::Avx512 => unsafe { plane_avx512(self, src, out, &mut rows) },
                #[cfg(target_arch = "x86_64")]
                Width::Avx2 => unsafe { plane_avx2(self, src, out, &mut rows) },
                Width::Baseline => plane(self, src, out, &mut rows),
            }
        });
        Ok(())
    }
}
