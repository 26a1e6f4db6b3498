//! Normalisations in f32, each one pass for the statistics and one for the output, with the
//! affine (and ReLU) applied while writing:
//! - group norm over [C / G channels x H x W] per group, per-channel scale and shift (GroupNorm,
//!   exported as Reshape -> InstanceNormalization -> Reshape -> Mul -> Add [-> Relu]);
//! - layer norm over the last axis (LayerNormalization);
//! - the gated channel transformation (GCT) of MonoFormer's fusion blocks, one pass for the
//!   per-channel sums of squares and one for the gated output (exported as 15 nodes, one of
//!   which writes the whole tensor squared).
//!
//! tract runs the exported group norm as four ops and six passes over a tensor that does not fit
//! in L2 (8 MB at the hybrid's 1/4 scale); here one group (61 KB there) is read from memory once
//! for its mean, then from cache for its variance and output.

use crate::isa::{Isa, Width};
use crate::parallel::{self, SharedMut};
use crate::{err, Result};

/// Sum of `x` in 16 independent lanes (a single accumulator is a serial chain the compiler
/// must not reorder, which would keep the loop scalar).
#[cfg(not(target_arch = "aarch64"))]
#[inline(always)]
fn sum(x: &[f32]) -> f32 {
    let mut lanes = [0f32; 16];
    let mut chunks = x.chunks_exact(16);
    for c in &mut chunks {
        for (l, &v) in lanes.iter_mut().zip(c) {
            *l += v;
        }
    }
    chunks.remainder().iter().sum::<f32>() + lanes.iter().sum::<f32>()
}

/// The same 16 lanes as four NEON registers, summed in the same order (bit-identical): LLVM
/// left the plain loop scalar on aarch64 (16 `fadd s` per 16 values).
#[cfg(target_arch = "aarch64")]
#[inline(always)]
fn sum(x: &[f32]) -> f32 {
    use std::arch::aarch64::*;
    let mut chunks = x.chunks_exact(16);
    // SAFETY: NEON is baseline on aarch64; each chunk has 16 values.
    unsafe {
        let mut acc = [vdupq_n_f32(0.0); 4];
        for c in &mut chunks {
            for (j, a) in acc.iter_mut().enumerate() {
                *a = vaddq_f32(*a, vld1q_f32(c.as_ptr().add(4 * j)));
            }
        }
        let mut lanes = [0f32; 16];
        for (j, a) in acc.iter().enumerate() {
            vst1q_f32(lanes.as_mut_ptr().add(4 * j), *a);
        }
        chunks.remainder().iter().sum::<f32>() + lanes.iter().sum::<f32>()
    }
}

/// Sum of (x - mean)^2 in 16 lanes: the two-pass variance, exact enough where E[x^2] - E[x]^2
/// would cancel (activations with a large mean).
#[inline(always)]
fn squared_deviations(x: &[f32], mean: f32) -> f32 {
    let mut lanes = [0f32; 16];
    let mut chunks = x.chunks_exact(16);
    for c in &mut chunks {
        for (l, &v) in lanes.iter_mut().zip(c) {
            *l += (v - mean) * (v - mean);
        }
    }
    chunks.remainder().iter().map(|&v| (v - mean) * (v - mean)).sum::<f32>()
        + lanes.iter().sum::<f32>()
}

/// (mean, 1 / sqrt(var + eps)) of `x`.
#[inline(always)]
fn moments(x: &[f32], eps: f32) -> (f32, f32) {
    let n = x.len().max(1) as f32;
    let mean = sum(x) / n;
    (mean, 1.0 / (squared_deviations(x, mean) / n + eps).sqrt())
}

/// y = (x - mean) * a + b [+ r], then max(y, 0) when `relu` (subtracting first: folding the
/// mean into b would cancel catastrophically in a group of near-constant values).
#[inline(always)]
fn affine(x: &[f32], r: Option<&[f32]>, y: &mut [f32], mean: f32, a: f32, b: f32, relu: bool) {
    match (r, relu) {
        (None, false) => y.iter_mut().zip(x).for_each(|(o, &v)| *o = (v - mean) * a + b),
        (None, true) => y.iter_mut().zip(x).for_each(|(o, &v)| *o = ((v - mean) * a + b).max(0.0)),
        (Some(r), false) => {
            y.iter_mut().zip(x).zip(r).for_each(|((o, &v), &r)| *o = (v - mean) * a + b + r)
        }
        (Some(r), true) => y
            .iter_mut()
            .zip(x)
            .zip(r)
            .for_each(|((o, &v), &r)| *o = ((v - mean) * a + b + r).max(0.0)),
    }
}

/// The parameters of one group norm: `x` is [batch][channels][spatial].
#[derive(Debug, Clone, PartialEq)]
pub struct GroupNorm {
    pub batch: usize,
    pub channels: usize,
    pub spatial: usize,
    pub groups: usize,
    pub epsilon: f32,
    /// Per-channel scale and shift (`channels` values each).
    pub gamma: Vec<f32>,
    pub beta: Vec<f32>,
    /// max(0, y) last: after the residual when there is one (a ResNet block's
    /// relu(norm3(conv3) + shortcut)).
    pub relu: bool,
    pub isa: Isa,
}

#[inline(always)]
fn group_norm_group(
    p: &GroupNorm,
    x: &[f32],
    r: Option<&[f32]>,
    y: &mut [f32],
    first_channel: usize,
) {
    let (mean, inv) = moments(x, p.epsilon);
    for (c, (xc, yc)) in x.chunks_exact(p.spatial).zip(y.chunks_exact_mut(p.spatial)).enumerate() {
        let rc = r.map(|r| &r[c * p.spatial..(c + 1) * p.spatial]);
        affine(
            xc,
            rc,
            yc,
            mean,
            inv * p.gamma[first_channel + c],
            p.beta[first_channel + c],
            p.relu,
        );
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn group_norm_group_avx512(
    p: &GroupNorm,
    x: &[f32],
    r: Option<&[f32]>,
    y: &mut [f32],
    first_channel: usize,
) {
    group_norm_group(p, x, r, y, first_channel)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn group_norm_group_avx2(
    p: &GroupNorm,
    x: &[f32],
    r: Option<&[f32]>,
    y: &mut [f32],
    first_channel: usize,
) {
    group_norm_group(p, x, r, y, first_channel)
}

impl GroupNorm {
    fn check(&self) -> Result<()> {
        if self.groups == 0 || !self.channels.is_multiple_of(self.groups) {
            return err(format!(
                "group norm: {} channels do not split into {} groups",
                self.channels, self.groups
            ));
        }
        if self.gamma.len() != self.channels || self.beta.len() != self.channels {
            return err(format!(
                "group norm: {} scales and {} shifts for {} channels",
                self.gamma.len(),
                self.beta.len(),
                self.channels
            ));
        }
        if self.epsilon.is_nan() || self.epsilon < 0.0 {
            return err(format!("group norm: epsilon {} is not >= 0", self.epsilon));
        }
        Ok(())
    }

    #[allow(clippy::too_many_arguments)]
    pub fn new(
        batch: usize,
        channels: usize,
        spatial: usize,
        groups: usize,
        epsilon: f32,
        gamma: Vec<f32>,
        beta: Vec<f32>,
        relu: bool,
        isa: Isa,
    ) -> Result<Self> {
        isa.check()?;
        let p = GroupNorm { batch, channels, spatial, groups, epsilon, gamma, beta, relu, isa };
        p.check()?;
        Ok(p)
    }

    /// Runs on `x` into `y` (both [batch][channels][spatial]); groups spread over `threads`.
    pub fn run(&self, x: &[f32], y: &mut [f32], threads: usize) -> Result<()> {
        self.run_with_residual(x, None, y, threads)
    }

    /// As `run`, adding `residual` (same shape) after the affine and before the ReLU.
    pub fn run_with_residual(
        &self,
        x: &[f32],
        residual: Option<&[f32]>,
        y: &mut [f32],
        threads: usize,
    ) -> Result<()> {
        let len = self.batch * self.channels * self.spatial;
        if x.len() != len || y.len() != len || residual.is_some_and(|r| r.len() != len) {
            return err(format!(
                "group norm: input has {} values, output {}, residual {:?}, expected {len}",
                x.len(),
                y.len(),
                residual.map(|r| r.len())
            ));
        }
        let per_group = self.channels / self.groups;
        let group_len = per_group * self.spatial;
        let dst = SharedMut(y.as_mut_ptr());
        let w = self.isa.width();
        parallel::for_each(self.batch * self.groups, threads, |item| {
            let at = item * group_len;
            let first_channel = (item % self.groups) * per_group;
            let xs = &x[at..at + group_len];
            let rs = residual.map(|r| &r[at..at + group_len]);
            // SAFETY: each item writes its own group.
            let ys = unsafe { std::slice::from_raw_parts_mut(dst.ptr().add(at), group_len) };
            match w {
                // SAFETY: the family was checked at construction.
                #[cfg(target_arch = "x86_64")]
                Width::Avx512 => unsafe {
                    group_norm_group_avx512(self, xs, rs, ys, first_channel)
                },
                #[cfg(target_arch = "x86_64")]
                Width::Avx2 => unsafe { group_norm_group_avx2(self, xs, rs, ys, first_channel) },
                Width::Baseline => group_norm_group(self, xs, rs, ys, first_channel),
            }
        });
        Ok(())
    }
}

/// Layer norm over the last axis of a [rows][cols] tensor, with per-column scale and shift.
#[derive(Debug, Clone, PartialEq)]
pub struct LayerNorm {
    pub cols: usize,
    pub epsilon: f32,
    pub gamma: Vec<f32>,
    pub beta: Vec<f32>,
    pub isa: Isa,
}

#[inline(always)]
fn layer_norm_rows(p: &LayerNorm, x: &[f32], y: &mut [f32]) {
    for (xr, yr) in x.chunks_exact(p.cols).zip(y.chunks_exact_mut(p.cols)) {
        let (mean, inv) = moments(xr, p.epsilon);
        for (((o, &v), &g), &b) in yr.iter_mut().zip(xr).zip(&p.gamma).zip(&p.beta) {
            *o = (v - mean) * inv * g + b;
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn layer_norm_rows_avx512(p: &LayerNorm, x: &[f32], y: &mut [f32]) {
    layer_norm_rows(p, x, y)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn layer_norm_rows_avx2(p: &LayerNorm, x: &[f32], y: &mut [f32]) {
    layer_norm_rows(p, x, y)
}

/// Rows per task: enough work to be worth a task, few enough to balance two threads.
const ROWS_PER_TASK: usize = 16;

impl LayerNorm {
    pub fn new(
        cols: usize,
        epsilon: f32,
        gamma: Vec<f32>,
        beta: Vec<f32>,
        isa: Isa,
    ) -> Result<Self> {
        isa.check()?;
        if cols == 0 || gamma.len() != cols || beta.len() != cols {
            return err(format!(
                "layer norm: {} scales and {} shifts for {cols} columns",
                gamma.len(),
                beta.len()
            ));
        }
        if epsilon.is_nan() || epsilon < 0.0 {
            return err(format!("layer norm: epsilon {epsilon} is not >= 0"));
        }
        Ok(LayerNorm { cols, epsilon, gamma, beta, isa })
    }

    /// Normalises whole rows of `x` into `y` on the calling thread (the rows an int8 product
    /// quantizes right after; the same arithmetic as `run`).
    pub fn normalize_rows(&self, x: &[f32], y: &mut [f32]) {
        match self.isa.width() {
            // SAFETY: the family was checked at construction.
            #[cfg(target_arch = "x86_64")]
            Width::Avx512 => unsafe { layer_norm_rows_avx512(self, x, y) },
            #[cfg(target_arch = "x86_64")]
            Width::Avx2 => unsafe { layer_norm_rows_avx2(self, x, y) },
            Width::Baseline => layer_norm_rows(self, x, y),
        }
    }

    /// Runs on `x` into `y` (both a whole number of rows of `cols`).
    pub fn run(&self, x: &[f32], y: &mut [f32], threads: usize) -> Result<()> {
        if x.len() != y.len() || !x.len().is_multiple_of(self.cols) {
            return err(format!(
                "layer norm: input has {} values, output {}, rows of {}",
                x.len(),
                y.len(),
                self.cols
            ));
        }
        let rows = x.len() / self.cols;
        let tasks = rows.div_ceil(ROWS_PER_TASK);
        let dst = SharedMut(y.as_mut_ptr());
        parallel::for_each(tasks, threads, |t| {
            let r = t * ROWS_PER_TASK..((t + 1) * ROWS_PER_TASK).min(rows);
            let xs = &x[r.start * self.cols..r.end * self.cols];
            // SAFETY: each task writes its own rows.
            let ys = unsafe {
                std::slice::from_raw_parts_mut(
                    dst.ptr().add(r.start * self.cols),
                    r.len() * self.cols,
                )
            };
            self.normalize_rows(xs, ys);
        });
        Ok(())
    }
}

/// Gated channel transformation on [batch][channels][spatial], as MonoFormer exports it:
/// e_c = alpha_c sqrt(sum_hw x^2 + eps), n_c = gamma_c / sqrt(mean_c e^2 + eps_mean),
/// y = x (1 + tanh(e_c n_c + beta_c)).
#[derive(Debug, Clone, PartialEq)]
pub struct Gct {
    pub batch: usize,
    pub channels: usize,
    pub spatial: usize,
    pub epsilon: f32,
    pub epsilon_mean: f32,
    pub alpha: Vec<f32>,
    pub gamma: Vec<f32>,
    pub beta: Vec<f32>,
    pub isa: Isa,
}

/// Sum of x^2 in 16 lanes (see `sum`).
#[inline(always)]
fn sum_of_squares(x: &[f32]) -> f32 {
    let mut lanes = [0f32; 16];
    let mut chunks = x.chunks_exact(16);
    for c in &mut chunks {
        for (l, &v) in lanes.iter_mut().zip(c) {
            *l += v * v;
        }
    }
    chunks.remainder().iter().map(|&v| v * v).sum::<f32>() + lanes.iter().sum::<f32>()
}

#[inline(always)]
fn scale_plane(x: &[f32], gate: f32, y: &mut [f32]) {
    y.iter_mut().zip(x).for_each(|(o, &v)| *o = v * gate);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn sum_of_squares_avx512(x: &[f32]) -> f32 {
    sum_of_squares(x)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn scale_plane_avx512(x: &[f32], gate: f32, y: &mut [f32]) {
    scale_plane(x, gate, y)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn sum_of_squares_avx2(x: &[f32]) -> f32 {
    sum_of_squares(x)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn scale_plane_avx2(x: &[f32], gate: f32, y: &mut [f32]) {
    scale_plane(x, gate, y)
}

/// `sum_of_squares` at the family's width.
fn plane_sum_of_squares(w: Width, x: &[f32]) -> f32 {
    match w {
        // SAFETY (both): the family was checked at construction.
        #[cfg(target_arch = "x86_64")]
        Width::Avx512 => unsafe { sum_of_squares_avx512(x) },
        #[cfg(target_arch = "x86_64")]
        Width::Avx2 => unsafe { sum_of_squares_avx2(x) },
        Width::Baseline => sum_of_squares(x),
    }
}

/// `scale_plane` at the family's width.
fn plane_scaled(w: Width, x: &[f32], gate: f32, y: &mut [f32]) {
    match w {
        // SAFETY (both): the family was checked at construction.
        #[cfg(target_arch = "x86_64")]
        Width::Avx512 => unsafe { scale_plane_avx512(x, gate, y) },
        #[cfg(target_arch = "x86_64")]
        Width::Avx2 => unsafe { scale_plane_avx2(x, gate, y) },
        Width::Baseline => scale_plane(x, gate, y),
    }
}

impl Gct {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        batch: usize,
        channels: usize,
        spatial: usize,
        epsilon: f32,
        epsilon_mean: f32,
        alpha: Vec<f32>,
        gamma: Vec<f32>,
        beta: Vec<f32>,
        isa: Isa,
    ) -> Result<Self> {
        isa.check()?;
        if channels == 0 || [alpha.len(), gamma.len(), beta.len()] != [channels; 3] {
            return err(format!(
                "gct: {} / {} / {} parameters for {channels} channels",
                alpha.len(),
                gamma.len(),
                beta.len()
            ));
        }
        if !(epsilon >= 0.0 && epsilon_mean >= 0.0) {
            return err(format!("gct: epsilons {epsilon} and {epsilon_mean} must be >= 0"));
        }
        Ok(Gct { batch, channels, spatial, epsilon, epsilon_mean, alpha, gamma, beta, isa })
    }

    /// Runs on `x` into `y` (both [batch][channels][spatial]); channels spread over `threads`.
    pub fn run(&self, x: &[f32], y: &mut [f32], threads: usize) -> Result<()> {
        let len = self.batch * self.channels * self.spatial;
        if x.len() != len || y.len() != len {
            return err(format!(
                "gct: input has {} values, output {}, expected {len}",
                x.len(),
                y.len()
            ));
        }
        let planes = self.batch * self.channels;
        let w = self.isa.width();
        let plane = |i: usize| &x[i * self.spatial..(i + 1) * self.spatial];
        let mut squares = vec![0f32; planes];
        let sums = SharedMut(squares.as_mut_ptr());
        parallel::for_each(planes, threads, |i| {
            // SAFETY: each plane writes its own sum.
            unsafe { *sums.ptr().add(i) = plane_sum_of_squares(w, plane(i)) };
        });
        // The gates: a few hundred scalars, in the exported order of operations.
        let mut gates = vec![0f32; planes];
        for (sq, gate) in
            squares.chunks_exact(self.channels).zip(gates.chunks_exact_mut(self.channels))
        {
            let embedding: Vec<f32> =
                sq.iter().zip(&self.alpha).map(|(&s, &a)| (s + self.epsilon).sqrt() * a).collect();
            let mean = embedding.iter().map(|e| e * e).sum::<f32>() / self.channels as f32;
            let rms = (mean + self.epsilon_mean).sqrt();
            for (c, g) in gate.iter_mut().enumerate() {
                *g = (embedding[c] * (self.gamma[c] / rms) + self.beta[c]).tanh() + 1.0;
            }
        }
        let dst = SharedMut(y.as_mut_ptr());
        parallel::for_each(planes, threads, |i| {
            // SAFETY: each plane writes its own output plane.
            let out = unsafe {
                std::slice::from_raw_parts_mut(dst.ptr().add(i * self.spatial), self.spatial)
            };
            plane_scaled(w, plane(i), gates[i], out);
        });
        Ok(())
    }
}
