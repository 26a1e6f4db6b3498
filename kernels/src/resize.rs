//! Bilinear resize of NCHW planes (ONNX `Resize`, mode linear), separable: each output row is
//! a blend of two input rows (contiguous, vectorises) followed by a horizontal blend with
//! precomputed taps.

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
                CoordinateMode::HalfPixel => ((o as f32 + 0.5) * input as f32 / output as f32 - 0.5).max(0.0),
                CoordinateMode::AlignCorners if output > 1 => o as f32 * (input - 1) as f32 / (output - 1) as f32,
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
}

/// One input row blended horizontally to the output width.
#[inline(always)]
fn blend_columns(row: &[f32], lo: &[u32], hi: &[u32], w: &[f32], out: &mut [f32]) {
    for (((d, &l), &h), &w) in out.iter_mut().zip(lo).zip(hi).zip(w) {
        let (a, b) = (row[l as usize], row[h as usize]);
        *d = a + w * (b - a);
    }
}

/// One plane: each input row that an output row needs is blended horizontally once (half the
/// gathers of blending each output row for a 2x up-sample), then output rows are vertical
/// blends of two such rows, contiguous.
#[inline(always)]
fn plane(k: &Bilinear, x: &[f32], out: &mut [f32], cache: &mut [Vec<f32>; 2], cached: &mut [usize; 2]) {
    let ((_, iw), (_, ow)) = (k.input, k.output);
    *cached = [usize::MAX; 2];
    for (oy, &(y0, y1, wy)) in k.rows.iter().enumerate() {
        for y in [y0, y1] {
            if !cached.contains(&y) {
                // Replace the cached row that this output row does not use.
                let slot = if cached[0] == y0 || cached[0] == y1 { 1 } else { 0 };
                blend_columns(&x[y * iw..(y + 1) * iw], &k.col_lo, &k.col_hi, &k.col_w, &mut cache[slot]);
                cached[slot] = y;
            }
        }
        let a = &cache[if cached[0] == y0 { 0 } else { 1 }];
        let b = &cache[if cached[0] == y1 { 0 } else { 1 }];
        for ((d, &a), &b) in out[oy * ow..(oy + 1) * ow].iter_mut().zip(a).zip(b) {
            *d = a + wy * (b - a);
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn plane_avx512(k: &Bilinear, x: &[f32], out: &mut [f32], cache: &mut [Vec<f32>; 2], cached: &mut [usize; 2]) {
    plane(k, x, out, cache, cached)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn plane_avx2(k: &Bilinear, x: &[f32], out: &mut [f32], cache: &mut [Vec<f32>; 2], cached: &mut [usize; 2]) {
    plane(k, x, out, cache, cached)
}

impl Bilinear {
    /// `input` and `output` are (height, width).
    pub fn new(channels: usize, input: (usize, usize), output: (usize, usize), mode: CoordinateMode) -> Result<Self> {
        if channels == 0 || input.0 == 0 || input.1 == 0 || output.0 == 0 || output.1 == 0 {
            return err(format!("resize of {channels} planes {input:?} -> {output:?}: empty"));
        }
        if input.1 > u32::MAX as usize {
            return err(format!("resize: input width {} too large", input.1));
        }
        let cols = taps(input.1, output.1, mode);
        Ok(Bilinear {
            channels,
            input,
            output,
            rows: taps(input.0, output.0, mode),
            col_lo: cols.iter().map(|c| c.0 as u32).collect(),
            col_hi: cols.iter().map(|c| c.1 as u32).collect(),
            col_w: cols.iter().map(|c| c.2).collect(),
        })
    }

    pub fn run(&self, x: &[f32], out: &mut [f32], threads: usize) -> Result<()> {
        let ((ih, iw), (oh, ow)) = (self.input, self.output);
        if x.len() != self.channels * ih * iw || out.len() != self.channels * oh * ow {
            return err(format!("resize {}x{ih}x{iw} -> {oh}x{ow}: got {} in, {} out", self.channels, x.len(), out.len()));
        }
        let dst = SharedMut(out.as_mut_ptr());
        #[cfg(target_arch = "x86_64")]
        let (avx512, avx2) = (
            std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("fma"),
            std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma"),
        );
        parallel::for_each(self.channels, threads, |c| {
            let src = &x[c * ih * iw..(c + 1) * ih * iw];
            // SAFETY: plane c of the output is written by this task only.
            let o = unsafe { std::slice::from_raw_parts_mut(dst.ptr().add(c * oh * ow), oh * ow) };
            let mut cache = [vec![0f32; ow], vec![0f32; ow]];
            let mut cached = [usize::MAX; 2];
            #[cfg(target_arch = "x86_64")]
            {
                // SAFETY: features detected above.
                if avx512 {
                    return unsafe { plane_avx512(self, src, o, &mut cache, &mut cached) };
                }
                if avx2 {
                    return unsafe { plane_avx2(self, src, o, &mut cache, &mut cached) };
                }
            }
            plane(self, src, o, &mut cache, &mut cached);
        });
        Ok(())
    }
}
