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
    cols: Vec<(usize, usize, f32)>,
}

impl Bilinear {
    /// `input` and `output` are (height, width).
    pub fn new(channels: usize, input: (usize, usize), output: (usize, usize), mode: CoordinateMode) -> Result<Self> {
        if channels == 0 || input.0 == 0 || input.1 == 0 || output.0 == 0 || output.1 == 0 {
            return err(format!("resize of {channels} planes {input:?} -> {output:?}: empty"));
        }
        Ok(Bilinear { channels, input, output, rows: taps(input.0, output.0, mode), cols: taps(input.1, output.1, mode) })
    }

    pub fn run(&self, x: &[f32], out: &mut [f32], threads: usize) -> Result<()> {
        let ((ih, iw), (oh, ow)) = (self.input, self.output);
        if x.len() != self.channels * ih * iw || out.len() != self.channels * oh * ow {
            return err(format!("resize {}x{ih}x{iw} -> {oh}x{ow}: got {} in, {} out", self.channels, x.len(), out.len()));
        }
        let dst = SharedMut(out.as_mut_ptr());
        parallel::for_each(self.channels, threads, |c| {
            let plane = &x[c * ih * iw..(c + 1) * ih * iw];
            let mut row = vec![0f32; iw];
            for (oy, &(y0, y1, wy)) in self.rows.iter().enumerate() {
                let (r0, r1) = (&plane[y0 * iw..(y0 + 1) * iw], &plane[y1 * iw..(y1 + 1) * iw]);
                for ((d, &a), &b) in row.iter_mut().zip(r0).zip(r1) {
                    *d = a + wy * (b - a);
                }
                // SAFETY: plane c of the output is written by this task only.
                let o = unsafe { std::slice::from_raw_parts_mut(dst.ptr().add((c * oh + oy) * ow), ow) };
                for (d, &(x0, x1, wx)) in o.iter_mut().zip(&self.cols) {
                    let (a, b) = (row[x0], row[x1]);
                    *d = a + wx * (b - a);
                }
            }
        });
        Ok(())
    }
}
