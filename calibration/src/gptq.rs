//! Weight rounding by the layer's output error (GPTQ: Frantar et al., "GPTQ: Accurate
//! Post-Training Quantization for Generative Pre-trained Transformers", ICLR 2023, after
//! Optimal Brain Quantization). Rounding each weight to its nearest code minimises the weights'
//! own error; what the network sees is the error of the layer's outputs on real inputs,
//! `(W - W_q) x`. With `H = E[x x^T]` over the calibration frames' input patches, the weights
//! of a channel are rounded one input column at a time and the error of each rounding is spread
//! over the columns not yet rounded through the Cholesky factor of `H^-1`, so later columns
//! absorb it where the inputs are correlated. Same codes, same scales, same kernels: nothing
//! changes at run time.
//!
//! Columns go in order of decreasing `H` diagonal (the paper's "act order": the inputs with the
//! most energy are rounded first, while every other column can still absorb their error), and
//! `H` gets 1% of its mean diagonal added (the paper's damping) so that it is invertible when
//! some inputs are always zero (ReLU) or collinear. A layer whose rounded output error comes out
//! above round-to-nearest's on the same `H` keeps round-to-nearest.

use rayon::prelude::*;
use tract_onnx::pb::ModelProto;

use crate::plan::Target;
use crate::qdq::{f32_values, quantize_weight_bits, weight_levels, RoundedWeights};
use crate::{Error, Result};

/// The fewest input patches (conv) or rows (matrix product) one frame adds to a layer's `H`: an
/// even spread over the frame's positions.
pub const SAMPLES_PER_FRAME: usize = 1024;

/// Samples per input dimension a layer's `H` is built from where the frames have them (each
/// frame takes its share, at least `SAMPLES_PER_FRAME`), and the fewest with which GPTQ runs
/// at all: with fewer samples than inputs `H` is singular and the rounding fits the
/// calibration frames instead of the layer (output errors near zero on them, worse elsewhere).
pub const SAMPLES_PER_DIM: usize = 16;
pub const MIN_SAMPLES_PER_DIM: u64 = 8;

/// The largest input dimension (channels x kernel taps) whose `H` is measured: its `H` is
/// `dim^2` f64 (42 MB at this bound) and its factorisations `dim^3`. Larger layers keep
/// round-to-nearest (the manifest says which).
pub const MAX_DIM: usize = 2304;

/// The input geometry of a convolution (NCHW, one group), for building its patches.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvGeometry {
    pub channels: usize,
    pub kernel: [usize; 2],
    pub strides: [usize; 2],
    pub dilations: [usize; 2],
    /// Top, left (the bottom and right pads only decide the output size).
    pub pads_begin: [usize; 2],
    pub pads_end: [usize; 2],
}

impl ConvGeometry {
    pub fn dim(&self) -> usize {
        self.channels * self.kernel[0] * self.kernel[1]
    }

    fn output_size(&self, input: [usize; 2]) -> Option<[usize; 2]> {
        let mut out = [0; 2];
        for a in 0..2 {
            let span = self.dilations[a] * (self.kernel[a] - 1) + 1;
            let padded = input[a] + self.pads_begin[a] + self.pads_end[a];
            out[a] = padded.checked_sub(span)? / self.strides[a] + 1;
        }
        Some(out)
    }
}

/// What a layer's input looks like, for turning a tapped tensor into samples of `x`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InputLayout {
    Conv(ConvGeometry),
    /// A matrix product `x [.., k] x W [k, n]`: each row of `k` values is one sample.
    Rows {
        k: usize,
    },
}

impl InputLayout {
    pub fn dim(&self) -> usize {
        match self {
            InputLayout::Conv(g) => g.dim(),
            InputLayout::Rows { k } => *k,
        }
    }
}

/// `H = sum x x^T` over the samples seen (upper triangle, row-major), and their count.
#[derive(Debug, Clone)]
pub struct Gram {
    layout: InputLayout,
    dim: usize,
    /// Samples to take from each frame (at most), and the frames there will be.
    per_frame: usize,
    frames: usize,
    /// Empty until the first fold: a layer the frames cannot give enough samples never
    /// allocates it.
    upper: Vec<f64>,
    samples: u64,
}

/// Samples are folded in blocks of this many: `H[i][j] += x_i . x_j` over a block is a dot
/// product of contiguous f32s (vectorised), added to the f64 sum once per block.
const BLOCK: usize = 64;

impl Gram {
    /// An empty `H` for a layer whose inputs will come from `frames` frames.
    pub fn new(layout: InputLayout, frames: usize) -> Result<Self> {
        let dim = layout.dim();
        if dim == 0 || dim > MAX_DIM {
            return Err(Error::Invalid(format!(
                "gptq: input dimension {dim} is outside 1..={MAX_DIM}"
            )));
        }
        let per_frame = (SAMPLES_PER_DIM * dim).div_ceil(frames.max(1)).max(SAMPLES_PER_FRAME);
        Ok(Gram { layout, dim, per_frame, frames, upper: vec![], samples: 0 })
    }

    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// True, with the samples counted and nothing folded, when the frames cannot give this
    /// layer enough samples (`available` per frame): GPTQ would not run on it anyway.
    fn starved(&mut self, available: usize) -> bool {
        let take = available.min(self.per_frame) as u64;
        if take * (self.frames as u64) < MIN_SAMPLES_PER_DIM * self.dim as u64 {
            self.samples += take;
            return true;
        }
        if self.upper.is_empty() {
            self.upper = vec![0.0; self.dim * self.dim];
        }
        false
    }

    /// Folds one tapped input tensor in (`shape` as tract gives it); `frame` staggers which
    /// positions are sampled from frame to frame.
    pub fn update(
        &mut self,
        name: &str,
        shape: &[usize],
        values: &[f32],
        frame: usize,
    ) -> Result<()> {
        let bad = |what: String| Error::Invalid(format!("gptq: input {name}: {what}"));
        if shape.iter().product::<usize>() != values.len() {
            return Err(bad(format!("{} values for shape {shape:?}", values.len())));
        }
        // Feature-major block: column b of feature i at `block[i * BLOCK + b]`.
        let mut block = vec![0f32; self.dim * BLOCK];
        let mut filled = 0;
        match self.layout {
            InputLayout::Rows { k } => {
                if shape.last() != Some(&k) {
                    return Err(bad(format!("shape {shape:?} does not end in {k}")));
                }
                let rows = values.len() / k;
                if self.starved(rows) {
                    return Ok(());
                }
                for r in spread(rows, self.per_frame, frame) {
                    for (i, &v) in values[r * k..(r + 1) * k].iter().enumerate() {
                        block[i * BLOCK + filled] = v;
                    }
                    filled += 1;
                    if filled == BLOCK {
                        self.fold(&block, filled);
                        filled = 0;
                    }
                }
            }
            InputLayout::Conv(g) => {
                let &[1, c, h, w] = shape else {
                    return Err(bad(format!("shape {shape:?} is not [1, C, H, W]")));
                };
                if c != g.channels {
                    return Err(bad(format!("{c} channels, the weight has {}", g.channels)));
                }
                let [oh, ow] =
                    g.output_size([h, w]).ok_or_else(|| bad("smaller than the kernel".into()))?;
                if self.starved(oh * ow) {
                    return Ok(());
                }
                let [kh, kw] = g.kernel;
                for p in spread(oh * ow, self.per_frame, frame) {
                    let (oy, ox) = (p / ow, p % ow);
                    for ch in 0..c {
                        let plane = &values[ch * h * w..(ch + 1) * h * w];
                        for ky in 0..kh {
                            let iy = (oy * g.strides[0] + ky * g.dilations[0])
                                .checked_sub(g.pads_begin[0])
                                .filter(|&y| y < h);
                            for kx in 0..kw {
                                let ix = (ox * g.strides[1] + kx * g.dilations[1])
                                    .checked_sub(g.pads_begin[1])
                                    .filter(|&x| x < w);
                                let v = match (iy, ix) {
                                    (Some(y), Some(x)) => plane[y * w + x],
                                    _ => 0.0,
                                };
                                block[((ch * kh + ky) * kw + kx) * BLOCK + filled] = v;
                            }
                        }
                    }
                    filled += 1;
                    if filled == BLOCK {
                        self.fold(&block, filled);
                        filled = 0;
                    }
                }
            }
        }
        if filled > 0 {
            for f in block.chunks_exact_mut(BLOCK) {
                f[filled..].fill(0.0);
            }
            self.fold(&block, filled);
        }
        Ok(())
    }

    fn fold(&mut self, block: &[f32], count: usize) {
        let d = self.dim;
        for i in 0..d {
            let xi = &block[i * BLOCK..(i + 1) * BLOCK];
            if xi.iter().all(|&v| v == 0.0) {
                continue;
            }
            let row = &mut self.upper[i * d..(i + 1) * d];
            for (j, h) in row.iter_mut().enumerate().skip(i) {
                *h += dot(xi, &block[j * BLOCK..(j + 1) * BLOCK]) as f64;
            }
        }
        self.samples += count as u64;
    }

    /// The full symmetric `H / samples`.
    fn mean(&self) -> Vec<f64> {
        let d = self.dim;
        let n = self.samples.max(1) as f64;
        let mut h = vec![0.0; d * d];
        if self.upper.is_empty() {
            return h;
        }
        for i in 0..d {
            for j in i..d {
                let v = self.upper[i * d + j] / n;
                h[i * d + j] = v;
                h[j * d + i] = v;
            }
        }
        h
    }
}

/// Dot product of two BLOCK-long slices: 32 lanes of partial sums, so that it vectorises and
/// no single sum chain waits on the adder.
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 32];
    for (x, y) in a.chunks_exact(32).zip(b.chunks_exact(32)) {
        for l in 0..32 {
            acc[l] += x[l] * y[l];
        }
    }
    acc.iter().sum()
}

/// Dot product of f64 slices of one length, in 8 lanes of partial sums (vectorised).
fn dot64(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0f64; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f64 = ca.remainder().iter().zip(cb.remainder()).map(|(x, y)| x * y).sum();
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    acc.iter().sum::<f64>() + tail
}

/// Up to `count` indices spread evenly over `0..n`, offset by `frame`.
fn spread(n: usize, count: usize, frame: usize) -> impl Iterator<Item = usize> {
    let take = n.min(count);
    let step = n.checked_div(take).unwrap_or(1);
    let offset = if step > 1 { (frame * 7919) % step } else { 0 };
    (0..take).map(move |k| k * step + offset)
}

/// The outcome for one layer: codes in the weight's own layout, and the output error of the
/// rounding against round-to-nearest's (`trace((W - W_q) H (W - W_q)^T)`, on the frames' `H`).
#[derive(Debug, Clone)]
pub struct Rounded {
    pub codes: Vec<i32>,
    pub output_error: f64,
    pub nearest_output_error: f64,
    /// `trace(W H W^T)`: the energy of the layer's float outputs on the same frames.
    pub output_energy: f64,
    /// False when round-to-nearest came out better and was kept.
    pub gptq: bool,
}

impl Rounded {
    /// Round-to-nearest kept: its codes, with its output error and the layer's output energy.
    fn nearest(codes: Vec<i32>, output_error: f64, output_energy: f64) -> Self {
        Rounded {
            codes,
            output_error,
            nearest_output_error: output_error,
            output_energy,
            gptq: false,
        }
    }
}

/// Rounds `weights` (`rows` output channels x `dim` inputs, row-major, one scale per row) to
/// codes within +-`levels`, by the layer's output error on `gram`.
pub fn round(
    weights: &[f32],
    rows: usize,
    scales: &[f32],
    levels: f32,
    gram: &Gram,
) -> Result<Rounded> {
    let d = gram.dim;
    if weights.len() != rows * d || scales.len() != rows {
        return Err(Error::Invalid(format!(
            "gptq: {} weights and {} scales for {rows} x {d}",
            weights.len(),
            scales.len()
        )));
    }
    let nearest: Vec<i32> =
        (0..rows * d).map(|i| code(weights[i] as f64, scales[i / d] as f64, levels)).collect();
    if gram.samples < MIN_SAMPLES_PER_DIM * d as u64 || gram.upper.is_empty() {
        // Too few samples for an `H` worth fitting (no output error is measured).
        return Ok(Rounded::nearest(nearest, 0.0, 0.0));
    }
    let h = gram.mean();
    let output_energy = output_error(weights, &vec![0; rows * d], scales, &h, d);
    let nearest_output_error = output_error(weights, &nearest, scales, &h, d);

    // Act order: the inputs with the largest second moment first.
    let mut order: Vec<usize> = (0..d).collect();
    order.sort_by(|&a, &b| h[b * d + b].total_cmp(&h[a * d + a]));
    let mut hp = vec![0.0; d * d];
    for (i, &oi) in order.iter().enumerate() {
        for (j, &oj) in order.iter().enumerate() {
            hp[i * d + j] = h[oi * d + oj];
        }
    }
    let mean_diag = (0..d).map(|i| hp[i * d + i]).sum::<f64>() / d as f64;
    if !mean_diag.is_finite() || mean_diag <= 0.0 {
        return Ok(Rounded::nearest(nearest, nearest_output_error, output_energy));
    }
    for i in 0..d {
        if hp[i * d + i] == 0.0 {
            hp[i * d + i] = mean_diag;
        }
        hp[i * d + i] += 0.01 * mean_diag;
    }
    let Some(u) = inverse_upper_factor(hp, d) else {
        return Ok(Rounded::nearest(nearest, nearest_output_error, output_energy));
    };

    let mut codes = vec![0i32; rows * d];
    let mut row = vec![0f64; d];
    for r in 0..rows {
        let s = scales[r] as f64;
        for (i, &oi) in order.iter().enumerate() {
            row[i] = weights[r * d + oi] as f64;
        }
        for i in 0..d {
            let q = code(row[i], s, levels);
            codes[r * d + order[i]] = q;
            let err = (row[i] - q as f64 * s) / u[i * d + i];
            let ui = &u[i * d..(i + 1) * d];
            for j in i + 1..d {
                row[j] -= err * ui[j];
            }
        }
    }
    let error = output_error(weights, &codes, scales, &h, d);
    Ok(if error <= nearest_output_error {
        Rounded { codes, output_error: error, nearest_output_error, output_energy, gptq: true }
    } else {
        Rounded::nearest(nearest, nearest_output_error, output_energy)
    })
}

fn code(v: f64, scale: f64, levels: f32) -> i32 {
    (v / scale).round().clamp(-levels as f64, levels as f64) as i32
}

/// `sum_r (w_r - q_r s_r)^T H (w_r - q_r s_r)`.
fn output_error(weights: &[f32], codes: &[i32], scales: &[f32], h: &[f64], d: usize) -> f64 {
    let rows = scales.len();
    let mut total = 0.0;
    let mut e = vec![0f64; d];
    for r in 0..rows {
        for i in 0..d {
            e[i] = weights[r * d + i] as f64 - codes[r * d + i] as f64 * scales[r] as f64;
        }
        for i in 0..d {
            if e[i] == 0.0 {
                continue;
            }
            let hi = &h[i * d..(i + 1) * d];
            total += e[i] * dot64(hi, &e);
        }
    }
    total
}

/// Lower Cholesky factor of the symmetric positive definite `a` (d x d, row-major), in place;
/// None when `a` is not positive definite.
fn cholesky(mut a: Vec<f64>, d: usize) -> Option<Vec<f64>> {
    for j in 0..d {
        let (done, rest) = a.split_at_mut(j * d);
        let rj = &mut rest[..d];
        // Row j: l_jk = (a_jk - sum_{m<k} l_jm l_km) / l_kk for k < j, then the diagonal.
        for k in 0..j {
            let rk = &done[k * d..k * d + d];
            let s = dot64(&rj[..k], &rk[..k]);
            rj[k] = (rj[k] - s) / rk[k];
        }
        let s: f64 = rj[..j].iter().map(|x| x * x).sum();
        let diag = rj[j] - s;
        if !diag.is_finite() || diag <= 0.0 {
            return None;
        }
        rj[j] = diag.sqrt();
        rj[j + 1..].fill(0.0);
    }
    Some(a)
}

/// The upper factor `U` of `H^-1 = U^T U` (row-major), which GPTQ's column updates read; None
/// when `h` is not positive definite.
fn inverse_upper_factor(h: Vec<f64>, d: usize) -> Option<Vec<f64>> {
    let l = cholesky(h, d)?;
    // Linv = L^-1 (lower), column by column of the identity, kept transposed (row c = column c).
    let mut linv_t = vec![0f64; d * d];
    for c in 0..d {
        let x = &mut linv_t[c * d..(c + 1) * d];
        for i in c..d {
            let li = &l[i * d..(i + 1) * d];
            let s = dot64(&li[c..i], &x[c..i]);
            let rhs = if i == c { 1.0 } else { 0.0 };
            x[i] = (rhs - s) / li[i];
        }
    }
    // H^-1 = Linv^T Linv: entry (i, j) = sum_k Linv[k][i] Linv[k][j] = column i . column j.
    let mut hinv = vec![0f64; d * d];
    for i in 0..d {
        for j in i..d {
            let start = j; // Linv[k][i] is zero for k < i, and [k][j] for k < j.
            let ci = &linv_t[i * d..(i + 1) * d];
            let cj = &linv_t[j * d..(j + 1) * d];
            let v = dot64(&ci[start..], &cj[start..]);
            hinv[i * d + j] = v;
            hinv[j * d + i] = v;
        }
    }
    // H^-1 = M M^T with M lower; U = M^T.
    let m = cholesky(hinv, d)?;
    let mut u = vec![0f64; d * d];
    for i in 0..d {
        for j in 0..=i {
            u[j * d + i] = m[i * d + j];
        }
    }
    Some(u)
}

/// The input layout of `target`'s product, or why its weights keep round-to-nearest.
pub fn layout_of(model: &ModelProto, target: &Target) -> std::result::Result<InputLayout, String> {
    let g = model.graph.as_ref().ok_or("no graph")?;
    let node = g.node.iter().find(|n| n.name == target.node).ok_or("node not found")?;
    let weight =
        g.initializer.iter().find(|i| i.name == target.weight).ok_or("weight not found")?;
    let dims: Vec<usize> = weight.dims.iter().map(|&d| d.max(0) as usize).collect();
    let ints = |name: &str| {
        node.attribute.iter().find(|a| a.name == name).map(|a| a.ints.clone()).unwrap_or_default()
    };
    let layout = match (target.op.as_str(), &dims[..]) {
        ("MatMul", &[k, _]) if target.weight_axis == 1 => InputLayout::Rows { k },
        ("Conv", &[_, c, kh, kw]) if target.weight_axis == 0 => {
            let group = node.attribute.iter().find(|a| a.name == "group").map(|a| a.i);
            if group.unwrap_or(1) != 1 {
                return Err("grouped convolution".into());
            }
            let auto_pad = node.attribute.iter().find(|a| a.name == "auto_pad");
            if auto_pad.is_some_and(|a| !a.s.is_empty() && a.s != b"NOTSET") {
                return Err("auto_pad".into());
            }
            let pair = |v: Vec<i64>, default: usize| -> std::result::Result<[usize; 2], String> {
                match v[..] {
                    [] => Ok([default; 2]),
                    [a, b] if a >= 0 && b >= 0 => Ok([a as usize, b as usize]),
                    _ => Err(format!("attribute values {v:?}")),
                }
            };
            let pads = ints("pads");
            let (pads_begin, pads_end) = match pads[..] {
                [] => ([0; 2], [0; 2]),
                [t, l, b, r] if pads.iter().all(|&p| p >= 0) => {
                    ([t as usize, l as usize], [b as usize, r as usize])
                }
                _ => return Err(format!("pads {pads:?}")),
            };
            let geometry = ConvGeometry {
                channels: c,
                kernel: [kh, kw],
                strides: pair(ints("strides"), 1)?,
                dilations: pair(ints("dilations"), 1)?,
                pads_begin,
                pads_end,
            };
            if geometry.strides.contains(&0) || geometry.dilations.contains(&0) || kh * kw == 0 {
                return Err("a zero stride, dilation or kernel".into());
            }
            InputLayout::Conv(geometry)
        }
        _ => return Err(format!("{} weight of shape {dims:?}", target.op)),
    };
    if layout.dim() > MAX_DIM {
        return Err(format!("input dimension {} above {MAX_DIM}", layout.dim()));
    }
    Ok(layout)
}

/// The weights of `dims` (Conv [O, C, kh, kw] on axis 0, MatMul [K, N] on axis 1) as
/// `rows` x `dim` row-major, one row per output channel.
fn to_rows(values: &[f32], dims: &[i64], axis: usize) -> (Vec<f32>, usize) {
    if axis == 0 {
        return (values.to_vec(), dims[0] as usize);
    }
    let (k, n) = (dims[0] as usize, dims[1] as usize);
    let mut rows = vec![0f32; values.len()];
    for i in 0..k {
        for j in 0..n {
            rows[j * k + i] = values[i * n + j];
        }
    }
    (rows, n)
}

fn from_rows(codes: &[i32], dims: &[i64], axis: usize) -> Vec<i8> {
    if axis == 0 {
        return codes.iter().map(|&c| c as i8).collect();
    }
    let (k, n) = (dims[0] as usize, dims[1] as usize);
    let mut out = vec![0i8; codes.len()];
    for i in 0..k {
        for j in 0..n {
            out[i * n + j] = codes[j * k + i] as i8;
        }
    }
    out
}

/// One weight's codes by (weight, bits), its (codes, scales), and its manifest entry.
type RoundedLayer = ((String, u8), (Vec<i8>, Vec<f32>), LayerRounding);

/// One layer's rounding, for the manifest.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct LayerRounding {
    pub node: String,
    pub weight_bits: u8,
    /// "gptq", or "nearest" with why.
    pub rounding: String,
    /// The layer's output error on the calibration frames relative to round-to-nearest's
    /// (`trace((W - W_q) H (W - W_q)^T)`; 1 where nearest was kept).
    pub output_error_vs_nearest: f64,
    /// The rounded layer's output error against the energy of its float outputs on the
    /// calibration frames (0 where no `H` was measured).
    #[serde(default)]
    pub relative_output_error: f64,
}

/// The Gram matrices of a plan's layers, shared between the layers that read one activation
/// the same way.
pub struct Grams {
    /// (activation, layout, H).
    grams: Vec<(String, InputLayout, Gram)>,
    /// Per target of the plan: its Gram's index, or why it has none.
    of_target: Vec<std::result::Result<usize, String>>,
}

impl Grams {
    /// Grams for every target with 6- or 8-bit weights whose layout is known.
    pub fn new(model: &ModelProto, targets: &[Target], frames: usize) -> Result<Self> {
        let mut grams: Vec<(String, InputLayout, Gram)> = vec![];
        let mut of_target = vec![];
        for t in targets {
            if t.weight_bits > 8 {
                of_target.push(Err(format!("{}-bit weights", t.weight_bits)));
                continue;
            }
            match layout_of(model, t) {
                Ok(layout) => {
                    let i = match grams
                        .iter()
                        .position(|(a, l, _)| *a == t.activation && *l == layout)
                    {
                        Some(i) => i,
                        None => {
                            grams.push((t.activation.clone(), layout, Gram::new(layout, frames)?));
                            grams.len() - 1
                        }
                    };
                    of_target.push(Ok(i));
                }
                Err(why) => of_target.push(Err(why)),
            }
        }
        Ok(Grams { grams, of_target })
    }

    /// Bytes the Gram matrices hold.
    pub fn bytes(&self) -> usize {
        self.grams.iter().map(|(_, _, g)| g.upper.len() * 8).sum()
    }

    /// Folds one frame's tapped tensors in: `tensor(name)` gives an activation's shape and values.
    pub fn update<'a>(
        &mut self,
        frame: usize,
        tensor: impl Fn(&str) -> Option<&'a (Vec<usize>, Vec<f32>)> + Sync,
        threads: usize,
    ) -> Result<()> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads.max(1))
            .build()
            .map_err(|e| Error::Invalid(format!("gptq: thread pool: {e}")))?;
        pool.install(|| {
            self.grams.par_iter_mut().try_for_each(|(name, _, gram)| {
                let (shape, values) = tensor(name)
                    .ok_or_else(|| Error::Invalid(format!("gptq: tap {name} missing")))?;
                gram.update(name, shape, values, frame)
            })
        })
    }

    /// Codes and scales by output error for each target that has a Gram, keyed by (weight, bits);
    /// and per target, how it was rounded. `scales` gives a weight's per-channel scales as
    /// round-to-nearest would use them.
    pub fn round(
        &self,
        model: &ModelProto,
        targets: &[Target],
        bits: impl Fn(&Target) -> Vec<u8>,
        threads: usize,
    ) -> Result<(RoundedWeights, Vec<LayerRounding>)> {
        let g = model.graph.as_ref().ok_or_else(|| Error::Invalid("model has no graph".into()))?;
        let mut jobs = vec![];
        let mut report = vec![];
        for (t, gram) in targets.iter().zip(&self.of_target) {
            for b in bits(t) {
                match gram {
                    Ok(i) => jobs.push((t, b, *i)),
                    Err(why) => report.push(LayerRounding {
                        node: t.node.clone(),
                        weight_bits: b,
                        rounding: format!("nearest: {why}"),
                        output_error_vs_nearest: 1.0,
                        relative_output_error: 0.0,
                    }),
                }
            }
        }
        // One job per (weight, bits): layers sharing a weight share its codes.
        let mut seen = std::collections::HashSet::new();
        jobs.retain(|(t, b, _)| seen.insert((t.weight.clone(), *b)));
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads.max(1))
            .build()
            .map_err(|e| Error::Invalid(format!("gptq: thread pool: {e}")))?;
        let results: Vec<Result<RoundedLayer>> = pool
            .install(|| {
                jobs.par_iter()
                    .map(|&(t, b, i)| {
                        let w =
                            g.initializer.iter().find(|w| w.name == t.weight).ok_or_else(|| {
                                Error::Invalid(format!("weight {} is not an initializer", t.weight))
                            })?;
                        let values = f32_values(w)?;
                        let (_, scales) = quantize_weight_bits(&values, &w.dims, t.weight_axis, b);
                        let (rows_of, rows) = to_rows(&values, &w.dims, t.weight_axis);
                        let gram = &self.grams[i].2;
                        let out = round(&rows_of, rows, &scales, weight_levels(b), gram)?;
                        let layer = LayerRounding {
                            node: t.node.clone(),
                            weight_bits: b,
                            rounding: if out.gptq {
                                "gptq".into()
                            } else if gram.samples < MIN_SAMPLES_PER_DIM * gram.dim as u64 {
                                format!(
                                    "nearest: {} input samples for {} inputs (GPTQ needs {MIN_SAMPLES_PER_DIM} per input)",
                                    gram.samples, gram.dim
                                )
                            } else {
                                "nearest: its output error was lower".into()
                            },
                            output_error_vs_nearest: if out.nearest_output_error > 0.0 {
                                out.output_error / out.nearest_output_error
                            } else {
                                1.0
                            },
                            relative_output_error: if out.output_energy > 0.0 {
                                out.output_error / out.output_energy
                            } else {
                                0.0
                            },
                        };
                        let codes = from_rows(&out.codes, &w.dims, t.weight_axis);
                        Ok(((t.weight.clone(), b), (codes, scales), layer))
                    })
                    .collect()
            });
        let mut rounded = RoundedWeights::new();
        for r in results {
            let (key, value, layer) = r?;
            rounded.insert(key, value);
            report.push(layer);
        }
        Ok((rounded, report))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn rows_gram(k: usize, x: &[f32]) -> Gram {
        // As many frames to come as make these rows enough for GPTQ.
        let mut g = Gram::new(InputLayout::Rows { k }, 100).unwrap();
        g.update("x", &[x.len() / k, k], x, 0).unwrap();
        g
    }

    #[test]
    fn the_gram_matrix_is_the_inputs_second_moment() {
        // Rows of 3 with fewer rows than the sample bound: every row is taken.
        let x = [1.0f32, 2.0, 0.0, -1.0, 0.5, 3.0];
        let g = rows_gram(3, &x);
        let h = g.mean();
        for i in 0..3 {
            for j in 0..3 {
                let want = (x[i] * x[j] + x[3 + i] * x[3 + j]) as f64 / 2.0;
                assert!((h[i * 3 + j] - want).abs() < 1e-12, "({i}, {j})");
            }
        }
    }

    #[test]
    fn conv_patches_follow_the_weight_layout_with_zero_padding() {
        // 1 channel 2x2 input, 3x3 kernel, pads 1: four output positions, the centre tap of each
        // its own pixel, the corner taps mostly padding.
        let geometry = ConvGeometry {
            channels: 1,
            kernel: [3, 3],
            strides: [1, 1],
            dilations: [1, 1],
            pads_begin: [1, 1],
            pads_end: [1, 1],
        };
        let mut g = Gram::new(InputLayout::Conv(geometry), 100).unwrap();
        g.update("x", &[1, 1, 2, 2], &[1.0, 2.0, 3.0, 4.0], 0).unwrap();
        assert_eq!(g.samples(), 4);
        let h = g.mean();
        // Centre tap (4): mean of squares. Tap 0 (up-left) sees pixel 1 only at output (1, 1).
        assert!((h[4 * 9 + 4] - 30.0 / 4.0).abs() < 1e-12);
        assert!((h[0] - 1.0 / 4.0).abs() < 1e-12);
        // Up-left x centre: only output (1, 1), 1 x 4.
        assert!((h[4] - 4.0 / 4.0).abs() < 1e-12);
        // A layer whose frames cannot reach 8 samples per input folds nothing and keeps nearest.
        let mut few = Gram::new(InputLayout::Conv(geometry), 2).unwrap();
        few.update("x", &[1, 1, 2, 2], &[1.0, 2.0, 3.0, 4.0], 0).unwrap();
        assert!(few.upper.is_empty() && few.samples() == 4);
        let out = round(&[0.3; 9], 1, &[0.1], 8.0, &few).unwrap();
        assert!(!out.gptq && out.codes == vec![3; 9]);
        // A tensor of the wrong channel count is an error naming it.
        let err = g.update("x7", &[1, 2, 2, 2], &[0.0; 8], 1).unwrap_err().to_string();
        assert!(err.contains("x7") && err.contains("2 channels"), "{err}");
    }

    #[test]
    fn the_inverse_factor_inverts() {
        let d = 5;
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let x: Vec<f32> = (0..d * 40).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let mut h = rows_gram(d, &x).mean();
        for i in 0..d {
            h[i * d + i] += 0.1;
        }
        let u = inverse_upper_factor(h.clone(), d).unwrap();
        // (U^T U) H = I.
        for i in 0..d {
            for j in 0..d {
                let mut v = 0.0;
                for k in 0..d {
                    let utu: f64 = (0..d).map(|m| u[m * d + i] * u[m * d + k]).sum();
                    v += utu * h[k * d + j];
                }
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((v - want).abs() < 1e-9, "({i}, {j}): {v}");
            }
        }
        assert!(cholesky(vec![1.0, 2.0, 2.0, 1.0], 2).is_none(), "indefinite");
    }

    #[test]
    fn rounding_by_output_error_beats_nearest_on_correlated_inputs() {
        // Inputs with strongly correlated features (as neighbouring pixels are): GPTQ moves the
        // rounding error to where the outputs do not see it.
        let (d, rows, n) = (24, 6, 600);
        let mut rng = rand::rngs::StdRng::seed_from_u64(11);
        let mut x = vec![0f32; n * d];
        for s in 0..n {
            let base: f32 = rng.gen_range(-1.0..1.0);
            for i in 0..d {
                x[s * d + i] = base + 0.3 * rng.gen_range(-1.0f32..1.0);
            }
        }
        let g = rows_gram(d, &x);
        let w: Vec<f32> = (0..rows * d).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let levels = 8.0;
        let scales: Vec<f32> = (0..rows)
            .map(|r| w[r * d..(r + 1) * d].iter().fold(0f32, |m, v| m.max(v.abs())) / levels)
            .collect();
        let out = round(&w, rows, &scales, levels, &g).unwrap();
        assert!(out.gptq);
        assert!(out.codes.iter().all(|c| c.abs() <= levels as i32));
        assert!(
            out.output_error < 0.5 * out.nearest_output_error,
            "{} vs {}",
            out.output_error,
            out.nearest_output_error
        );
        // The reported errors are the real ones.
        let h = g.mean();
        assert!((output_error(&w, &out.codes, &scales, &h, d) - out.output_error).abs() < 1e-9);
        // Bad lengths are an error, not a panic.
        assert!(round(&w[1..], rows, &scales, levels, &g).is_err());
    }

    #[test]
    fn dimensions_beyond_the_bound_are_refused() {
        assert!(Gram::new(InputLayout::Rows { k: MAX_DIM + 1 }, 4).is_err());
        assert!(Gram::new(InputLayout::Rows { k: 0 }, 4).is_err());
    }
}
