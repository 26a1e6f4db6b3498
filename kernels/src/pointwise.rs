//! A 1x1 convolution to a few output channels in f32 (a depth head's last layer: 32 -> 1):
//! a weighted sum of the input planes per output channel, one pass over the input.
//!
//! tract runs it as a matrix product with N = 1 after packing the whole input (15.7 MB at the
//! hybrid's 640x192): 6-7 ms for about 4 M multiply-adds.

use crate::isa::{Isa, Width};
use crate::parallel::{self, SharedMut};
use crate::{err, Result};

/// Output channels up to which this kernel is used (each one is a pass over the chunk's input).
pub const MAX_OUTPUTS: usize = 4;
/// Pixels per task: the chunk's accumulator stays in L1.
const CHUNK: usize = 4096;

#[derive(Debug, Clone, PartialEq)]
pub struct Pointwise {
    pub in_channels: usize,
    pub out_channels: usize,
    /// [out][in].
    pub weights: Vec<f32>,
    pub bias: Vec<f32>,
    pub relu: bool,
    pub isa: Isa,
}

#[inline(always)]
/// # Safety
/// `out` points at the batch item's [out][plane] output; only `pixels` of each plane is written.
unsafe fn chunk(
    k: &Pointwise,
    x: &[f32],
    plane: usize,
    pixels: std::ops::Range<usize>,
    out: *mut f32,
    acc: &mut [f32; CHUNK],
) {
    let n = pixels.len();
    for o in 0..k.out_channels {
        let acc = &mut acc[..n];
        acc.fill(k.bias[o]);
        for c in 0..k.in_channels {
            let w = k.weights[o * k.in_channels + c];
            for (a, &v) in acc.iter_mut().zip(&x[c * plane + pixels.start..c * plane + pixels.end])
            {
                *a += w * v;
            }
        }
        let dst = std::slice::from_raw_parts_mut(out.add(o * plane + pixels.start), n);
        if k.relu {
            dst.iter_mut().zip(acc.iter()).for_each(|(d, &a)| *d = a.max(0.0));
        } else {
            dst.copy_from_slice(acc);
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn chunk_avx512(
    k: &Pointwise,
    x: &[f32],
    plane: usize,
    pixels: std::ops::Range<usize>,
    out: *mut f32,
    acc: &mut [f32; CHUNK],
) {
    chunk(k, x, plane, pixels, out, acc)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn chunk_avx2(
    k: &Pointwise,
    x: &[f32],
    plane: usize,
    pixels: std::ops::Range<usize>,
    out: *mut f32,
    acc: &mut [f32; CHUNK],
) {
    chunk(k, x, plane, pixels, out, acc)
}

impl Pointwise {
    pub fn new(
        in_channels: usize,
        out_channels: usize,
        weights: Vec<f32>,
        bias: Option<Vec<f32>>,
        relu: bool,
        isa: Isa,
    ) -> Result<Self> {
        isa.check()?;
        if in_channels == 0 || out_channels == 0 || out_channels > MAX_OUTPUTS {
            return err(format!("pointwise conv {in_channels} -> {out_channels}: 1 to {MAX_OUTPUTS} outputs from at least one input"));
        }
        if weights.len() != in_channels * out_channels {
            return err(format!(
                "pointwise conv {in_channels} -> {out_channels}: {} weights",
                weights.len()
            ));
        }
        let bias = bias.unwrap_or_else(|| vec![0.0; out_channels]);
        if bias.len() != out_channels {
            return err(format!(
                "pointwise conv {in_channels} -> {out_channels}: {} biases",
                bias.len()
            ));
        }
        Ok(Pointwise { in_channels, out_channels, weights, bias, relu, isa })
    }

    /// `x` is [batch][in][plane], `out` [batch][out][plane].
    pub fn run(
        &self,
        x: &[f32],
        batch: usize,
        plane: usize,
        out: &mut [f32],
        threads: usize,
    ) -> Result<()> {
        if x.len() != batch * self.in_channels * plane
            || out.len() != batch * self.out_channels * plane
        {
            return err(format!(
                "pointwise conv: input has {} values, output {}, for {batch} x {plane} pixels",
                x.len(),
                out.len()
            ));
        }
        let chunks = plane.div_ceil(CHUNK);
        let dst = SharedMut(out.as_mut_ptr());
        let width = self.isa.width();
        parallel::for_each(batch * chunks, threads, |item| {
            let (b, c) = (item / chunks, item % chunks);
            let pixels = c * CHUNK..((c + 1) * CHUNK).min(plane);
            let xb = &x[b * self.in_channels * plane..(b + 1) * self.in_channels * plane];
            // SAFETY: each item writes only its own pixels of its own batch item's planes.
            let ob = unsafe { dst.ptr().add(b * self.out_channels * plane) };
            let mut acc = [0f32; CHUNK];
            // SAFETY (every arm): the family was checked at construction; `ob` is the item's
            // output, of which only `pixels` are written.
            match width {
                #[cfg(target_arch = "x86_64")]
                Width::Avx512 => unsafe { chunk_avx512(self, xb, plane, pixels, ob, &mut acc) },
                #[cfg(target_arch = "x86_64")]
                Width::Avx2 => unsafe { chunk_avx2(self, xb, plane, pixels, ob, &mut acc) },
                Width::Baseline => unsafe { chunk(self, xb, plane, pixels, ob, &mut acc) },
            }
        });
        Ok(())
    }
}
