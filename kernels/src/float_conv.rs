//! A float convolution with stride and dilation 1 (MonoFormer's 3x3 layers: the DPT head, the
//! refinement units, the ResNet stages and the attention modules' inputs), computed directly on
//! the NCHW input.
//!
//! tract runs these as a matrix product over a lazily gathered im2col after a `Pad` op: on Zen 3
//! 1.3-2.9x slower per layer than ONNX Runtime's NCHWc convolutions (BENCHMARKS.md, session 19).
//! Here each register tile is 4 output channels x 24 pixels of one output row, so each tap is
//! 3 vector loads of input, 4 weight broadcasts and 12 FMAs, and the input never leaves NCHW:
//! a task copies the rows it reads, padded, into a band small enough for L2, 16 input channels
//! at a time, so that a tile's inputs (16 channels x 3 rows x 26 floats, 5 KB) and its weights
//! (2.3 KB for 3x3) stay in L1 while it runs, and partial sums go back to the output between
//! chunks. (Chunks of 64 channels, 33 KB per tile, ran 15% slower: L1 is 32 KB.)
//!
//! Results differ from tract's only by summation order (f32 sums in another order).

use crate::conv::Conv2dGeometry;
use crate::isa::{Isa, Width};
use crate::parallel::{self, SharedMut};
use crate::{err, Result};

/// Output channels per register tile (the weights of a tap are broadcast one channel at a time).
pub const CO_BLOCK: usize = 4;
/// Output channels per register tile of the f16 tiles (NEON with FEAT_FP16): one register holds
/// the 8 channels' f16 weights of a tap, broadcast by `fmla` by element.
pub const CO_BLOCK_F16: usize = 8;
/// f32 lanes per AVX2 register: pixels per tile vector.
pub(crate) const LANES: usize = 8;
/// The widest tile, in vectors: 4 x 3 accumulators, 3 input vectors and the broadcast weight
/// take all 16 registers (written in assembly: LLVM spilled an accumulator in the loop).
pub(crate) const MAX_VECTORS: usize = 3;
/// Input channels of one chunk at most (16 and 32 ran alike on Zen 3, 64 15% slower).
const MAX_CHUNK: usize = 16;
/// The bytes a task's band of padded input rows may take (a quarter of Zen 3's L2, leaving room
/// for the weights it streams; 256 and 512 KB ran 1-5% slower).
const BAND_BYTES: usize = 128 * 1024;
/// Output channels per task at most: the weights a task streams (128 x 256 x 9 x 4 B = 1.2 MB for
/// a 256-channel input; 2 threads ran 2-4% faster than with 64, as fast as with 32).
const MAX_GROUP: usize = 128;

thread_local! {
    /// Each thread's band of padded input rows.
    static BAND: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    /// The same as f16 bits, for the f16 tiles.
    #[cfg(target_arch = "aarch64")]
    static BAND_F16: std::cell::RefCell<Vec<u16>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Whether this family has a fast path here (the vector families on x86; elsewhere tract's own
/// convolution is the better one and the portable path is only the tests' oracle).
pub fn accelerated(isa: Isa) -> bool {
    !matches!(isa.width(), Width::Baseline)
}

/// Whether this CPU has the f16 tiles ([`FloatConv::with_f16`]): aarch64 with FEAT_FP16.
pub fn f16_accelerated() -> bool {
    #[cfg(target_arch = "aarch64")]
    {
        std::arch::is_aarch64_feature_detected!("fp16")
    }
    #[cfg(not(target_arch = "aarch64"))]
    {
        false
    }
}

/// One convolution with its weights packed for the tiles.
#[derive(Debug, Clone)]
pub struct FloatConv {
    pub geometry: Conv2dGeometry,
    out_hw: (usize, usize),
    /// [channel block][input channel][tap][CO_BLOCK], zero past the last output channel.
    packed: Vec<f32>,
    bias: Vec<f32>,
    pub relu: bool,
    isa: Isa,
    plan: Plan,
    /// With f16 products ([`FloatConv::with_f16`]): the weights as f16 bits,
    /// [channel block of CO_BLOCK_F16][input channel][tap][CO_BLOCK_F16].
    half: Option<Vec<u16>>,
}

/// How the work is cut: every task is `rows` output rows x `group` output channels and reads
/// its input in chunks of `chunk` channels through a band of `row_len`-float padded rows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Plan {
    chunk: usize,
    rows: usize,
    group: usize,
    /// Floats per padded row: every tile's vector loads stay inside it.
    row_len: usize,
}

impl Plan {
    /// Tasks of whole blocks of `co_block` output channels.
    fn new(geo: &Conv2dGeometry, out_hw: (usize, usize), co_block: usize) -> Plan {
        let (kh, kw) = (geo.kernel[0], geo.kernel[1]);
        let row_len = (out_hw.1.div_ceil(LANES) * LANES + kw - 1).div_ceil(LANES) * LANES;
        let row_bytes = row_len * std::mem::size_of::<f32>();
        let mut chunk = geo.in_channels.min(MAX_CHUNK);
        // Band rows that fit with this chunk; at least the kernel's rows (one output row).
        let band_rows = |chunk: usize| BAND_BYTES / (row_bytes * chunk);
        while chunk > 8 && band_rows(chunk) < kh {
            chunk /= 2;
        }
        // As many rows as fit, spread evenly over the bands (24 rows as 21 + 3 left the threads
        // one big task each at the end).
        let most = (band_rows(chunk).saturating_sub(kh - 1)).clamp(1, out_hw.0);
        let rows = out_hw.0.div_ceil(out_hw.0.div_ceil(most));
        let group = geo.out_channels.div_ceil(co_block).min(MAX_GROUP / co_block) * co_block;
        Plan { chunk, rows, group, row_len }
    }

    fn band_floats(&self, kh: usize) -> usize {
        self.chunk * (self.rows + kh - 1) * self.row_len
    }
}

/// The tile widths (in vectors) that cover `vectors` vectors of a row: 3s, with a remainder of
/// 4 as two 2s and no lone 1 after a 3 (a 1-vector tile has only 4 independent accumulators).
pub(crate) fn row_tiles(vectors: usize) -> impl Iterator<Item = (usize, usize)> {
    let mut at = 0;
    std::iter::from_fn(move || {
        let nv = match vectors - at {
            0 => return None,
            4 => 2,
            n => n.min(MAX_VECTORS),
        };
        at += nv;
        Some((at - nv, nv))
    })
}

/// What one tile call computes: `CO_BLOCK` channels x `nv` vectors at output row `oh`, column
/// `ow`, over `channels` input channels of the band.
pub(crate) struct Tile<'a> {
    /// The band at (chunk channel 0, band row of output row `oh`'s first tap, column `ow`).
    pub band: *const f32,
    pub channel_stride: usize,
    /// Offsets of the taps in the band, in floats (row * row_len + column).
    pub taps: &'a [usize],
    pub channels: usize,
    /// [channel][tap][CO_BLOCK] for this chunk and channel block.
    pub weights: *const f32,
    /// The output at (first channel of the block, oh, ow).
    pub out: *mut f32,
    pub out_plane: usize,
    /// Channels of the block that exist (the others are computed and dropped).
    pub valid_channels: usize,
    /// Pixels of the tile that exist (the last vector may be partial).
    pub valid_pixels: usize,
    /// The first chunk: start from the bias (else from the partial sums in `out`).
    pub bias: Option<&'a [f32; CO_BLOCK]>,
    /// The last chunk with a Relu: store max(0, sum).
    pub relu: bool,
}

impl FloatConv {
    /// `weights` [out][in][kh][kw], `bias` [out]; stride and dilation must be 1.
    pub fn new(
        geometry: Conv2dGeometry,
        weights: &[f32],
        bias: Option<&[f32]>,
        relu: bool,
        isa: Isa,
    ) -> Result<Self> {
        isa.check()?;
        let g = &geometry;
        if g.stride != [1, 1] || g.dilation != [1, 1] {
            return err(format!("float conv {g:?}: stride and dilation must be 1"));
        }
        if g.in_channels == 0 || g.out_channels == 0 {
            return err(format!("float conv {g:?}: no channels"));
        }
        if g.pads[0] >= g.kernel[0]
            || g.pads[2] >= g.kernel[0]
            || g.pads[1] >= g.kernel[1]
            || g.pads[3] >= g.kernel[1]
        {
            return err(format!("float conv {g:?}: a pad as wide as the kernel"));
        }
        let out_hw = g.output()?;
        let taps = g.kernel[0] * g.kernel[1];
        let per_out = g.in_channels * taps;
        if weights.len() != g.out_channels * per_out {
            return err(format!(
                "float conv {} -> {} with a {}x{} kernel: {} weights",
                g.in_channels,
                g.out_channels,
                g.kernel[0],
                g.kernel[1],
                weights.len()
            ));
        }
        let bias = match bias {
            Some(b) if b.len() != g.out_channels => {
                return err(format!(
                    "float conv to {} channels: {} biases",
                    g.out_channels,
                    b.len()
                ))
            }
            Some(b) => b.to_vec(),
            None => vec![0.0; g.out_channels],
        };
        let blocks = g.out_channels.div_ceil(CO_BLOCK);
        let mut packed = vec![0f32; blocks * per_out * CO_BLOCK];
        for o in 0..g.out_channels {
            let (b, lane) = (o / CO_BLOCK, o % CO_BLOCK);
            for k in 0..per_out {
                packed[(b * per_out + k) * CO_BLOCK + lane] = weights[o * per_out + k];
            }
        }
        let plan = Plan::new(g, out_hw, CO_BLOCK);
        Ok(FloatConv { geometry, out_hw, packed, bias, relu, isa, plan, half: None })
    }

    /// The same convolution with its products in f16 (`fmla` on 8 halves: twice the
    /// multiply-adds of f32 per instruction), for f16 plans on aarch64 cores with FEAT_FP16:
    /// the input is rounded to f16 as it is copied into the band, the weights once here, each
    /// chunk of at most 16 input channels summed in f16 and added to the f32 bias or partial sum;
    /// input and output stay f32. An error elsewhere.
    pub fn with_f16(mut self) -> Result<Self> {
        if !f16_accelerated() {
            return err("f16 convolution tiles need an aarch64 core with FEAT_FP16");
        }
        let g = &self.geometry;
        let per_out = g.in_channels * g.kernel[0] * g.kernel[1];
        let blocks = g.out_channels.div_ceil(CO_BLOCK_F16);
        let mut weights = vec![0f32; blocks * per_out * CO_BLOCK_F16];
        for o in 0..g.out_channels {
            let (b, lane) = (o / CO_BLOCK_F16, o % CO_BLOCK_F16);
            let (b4, lane4) = (o / CO_BLOCK, o % CO_BLOCK);
            for k in 0..per_out {
                weights[(b * per_out + k) * CO_BLOCK_F16 + lane] =
                    self.packed[(b4 * per_out + k) * CO_BLOCK + lane4];
            }
        }
        #[cfg_attr(not(target_arch = "aarch64"), allow(unused_mut))]
        let mut half = vec![0u16; weights.len()];
        #[cfg(target_arch = "aarch64")]
        // SAFETY: f16_accelerated checked the CPU (NEON is aarch64's baseline).
        unsafe {
            crate::neon::float_conv_f16::narrow_to_f16(&weights, &mut half)
        };
        self.plan = Plan::new(g, self.out_hw, CO_BLOCK_F16);
        self.half = Some(half);
        self.packed = Vec::new();
        Ok(self)
    }

    /// True when the products run in f16 ([`FloatConv::with_f16`]).
    pub fn is_f16(&self) -> bool {
        self.half.is_some()
    }

    pub fn output_hw(&self) -> (usize, usize) {
        self.out_hw
    }

    /// The kernel's name as profiles show it.
    pub fn kernel_name(&self) -> String {
        let relu = if self.relu { "_relu" } else { "" };
        let [kh, kw] = self.geometry.kernel;
        if self.half.is_some() {
            return format!("neon_f16_conv_{CO_BLOCK_F16}x{}_{kh}x{kw}{relu}", MAX_VECTORS * LANES);
        }
        let family = match self.isa.width() {
            Width::Baseline => "portable",
            #[cfg(target_arch = "x86_64")]
            _ => "fma",
        };
        format!("{family}_f32_conv_{CO_BLOCK}x{}_{kh}x{kw}{relu}", MAX_VECTORS * LANES)
    }

    /// `x` [batch][in][h][w] into `out` [batch][out][oh][ow].
    pub fn run(&self, x: &[f32], batch: usize, out: &mut [f32], threads: usize) -> Result<()> {
        let g = &self.geometry;
        let (oh, ow) = self.out_hw;
        let (in_len, out_len) = (g.in_channels * g.height * g.width, g.out_channels * oh * ow);
        if x.len() != batch * in_len || out.len() != batch * out_len {
            return err(format!(
                "float conv: input has {} values, output {}, for a batch of {batch} {}x{}x{} -> {}x{oh}x{ow}",
                x.len(),
                out.len(),
                g.in_channels,
                g.height,
                g.width,
                g.out_channels
            ));
        }
        let p = self.plan;
        let bands = oh.div_ceil(p.rows);
        let groups = g.out_channels.div_ceil(p.group);
        let dst = SharedMut(out.as_mut_ptr());
        parallel::for_each(batch * bands * groups, threads, |task| {
            let (b, rest) = (task / (bands * groups), task % (bands * groups));
            let (band, group) = (rest / groups, rest % groups);
            let rows = band * p.rows..((band + 1) * p.rows).min(oh);
            let channels = group * p.group..((group + 1) * p.group).min(g.out_channels);
            // SAFETY: each task writes only its own rows of its own channels of its batch item.
            unsafe {
                self.task(
                    &x[b * in_len..(b + 1) * in_len],
                    dst.ptr().add(b * out_len),
                    rows,
                    channels,
                )
            }
        });
        Ok(())
    }

    /// # Safety
    /// `out` is one batch item's output; the task writes `rows` x `channels` of it.
    unsafe fn task(
        &self,
        x: &[f32],
        out: *mut f32,
        rows: std::ops::Range<usize>,
        channels: std::ops::Range<usize>,
    ) {
        let floats = self.plan.band_floats(self.geometry.kernel[0]);
        #[cfg(target_arch = "aarch64")]
        if let Some(half) = &self.half {
            return BAND_F16.with_borrow_mut(|band| {
                band.clear();
                band.resize(floats, 0);
                self.task_f16(x, out, rows, channels, band, half)
            });
        }
        // Zeroed once per task: the pads are never written, and a short last chunk reads only
        // its channels. The buffer is the thread's own (a fresh 256 KB allocation per task is
        // an mmap and its page faults).
        BAND.with_borrow_mut(|band| {
            band.clear();
            band.resize(floats, 0.0);
            self.task_in(x, out, rows, channels, band)
        })
    }

    /// # Safety
    /// As `task`; `band` holds `band_floats` zeros.
    unsafe fn task_in(
        &self,
        x: &[f32],
        out: *mut f32,
        rows: std::ops::Range<usize>,
        channels: std::ops::Range<usize>,
        band: &mut [f32],
    ) {
        let g = &self.geometry;
        let p = &self.plan;
        let (kh, kw) = (g.kernel[0], g.kernel[1]);
        let (oh_total, ow_total) = self.out_hw;
        let band_rows = rows.len() + kh - 1;
        let channel_stride = band_rows * p.row_len;
        let taps: Vec<usize> = (0..kh)
            .flat_map(|i| (0..kw).map(move |j| (i, j)))
            .map(|(i, j)| i * p.row_len + j)
            .collect();
        let per_out = g.in_channels * taps.len();
        let vectors = ow_total.div_ceil(LANES);
        // (band row, first pixel) of every output vector of the task, row by row.
        #[cfg(target_arch = "x86_64")]
        let all: Vec<(usize, usize)> =
            (0..rows.len()).flat_map(|r| (0..vectors).map(move |v| (r, v * LANES))).collect();
        for c0 in (0..g.in_channels).step_by(p.chunk) {
            let cs = p.chunk.min(g.in_channels - c0);
            self.fill_band(x, band, c0..c0 + cs, rows.start, band_rows, |src, dst| {
                dst.copy_from_slice(src)
            });
            let first = c0 == 0;
            let last = c0 + cs == g.in_channels;
            for block in (channels.start / CO_BLOCK)..channels.end.div_ceil(CO_BLOCK) {
                let co = block * CO_BLOCK;
                let valid_channels = CO_BLOCK.min(g.out_channels - co);
                let mut bias = [0f32; CO_BLOCK];
                bias[..valid_channels].copy_from_slice(&self.bias[co..co + valid_channels]);
                let weights =
                    self.packed.as_ptr().add((block * per_out + c0 * taps.len()) * CO_BLOCK);
                let tile_at = |r: usize, ow: usize, nv: usize| Tile {
                    band: band.as_ptr().add(r * p.row_len + ow),
                    channel_stride,
                    taps: &taps,
                    channels: cs,
                    weights,
                    out: out.add((co * oh_total + rows.start + r) * ow_total + ow),
                    out_plane: oh_total * ow_total,
                    valid_channels,
                    valid_pixels: (nv * LANES).min(ow_total - ow),
                    bias: first.then_some(&bias),
                    relu: last && self.relu,
                };
                #[cfg(target_arch = "x86_64")]
                if self.spread_tiles() {
                    // Every vector of every row in turn, three at a time across row ends; the
                    // one or two left over as one tile (they end the last row).
                    let mut triples = all.chunks_exact(3);
                    for three in &mut triples {
                        let three: [(usize, usize); 3] = [three[0], three[1], three[2]];
                        let t = tile_at(three[0].0, three[0].1, 1);
                        let s = crate::avx2::float_conv::Spread3 {
                            band: three.map(|(r, ow)| band.as_ptr().add(r * p.row_len + ow)),
                            out: three.map(|(r, ow)| {
                                out.add((co * oh_total + rows.start + r) * ow_total + ow)
                            }),
                            valid: three.map(|(_, ow)| LANES.min(ow_total - ow)),
                        };
                        crate::avx2::float_conv::tile_4x3_k3_spread(&t, &s, p.row_len);
                    }
                    match *triples.remainder() {
                        // The last row's last two vectors.
                        [(r, ow), (r2, _)] if r2 == r => self.run_tile(&tile_at(r, ow, 2), 2),
                        ref rest => {
                            for &(r, ow) in rest {
                                self.run_tile(&tile_at(r, ow, 1), 1);
                            }
                        }
                    }
                    continue;
                }
                for r in 0..rows.len() {
                    for (v0, nv) in row_tiles(vectors) {
                        self.run_tile(&tile_at(r, v0 * LANES, nv), nv);
                    }
                }
            }
        }
    }

    /// Copies input channels `chunk` into the band (by `copy`, which may convert): band row r
    /// of a channel holds input row `first_row + r - pad_top`, its columns after the left pad.
    fn fill_band<T>(
        &self,
        x: &[f32],
        band: &mut [T],
        chunk: std::ops::Range<usize>,
        first_row: usize,
        band_rows: usize,
        copy: impl Fn(&[f32], &mut [T]),
    ) {
        let g = &self.geometry;
        let row_len = self.plan.row_len;
        let channel_stride = band_rows * row_len;
        for (c, channel) in chunk.enumerate() {
            for r in 0..band_rows {
                let Some(ih) = (first_row + r).checked_sub(g.pads[0]) else { continue };
                if ih >= g.height {
                    continue;
                }
                let src = &x[(channel * g.height + ih) * g.width..][..g.width];
                let at = c * channel_stride + r * row_len + g.pads[1];
                copy(src, &mut band[at..at + g.width]);
            }
        }
    }

    /// As `task_in` with the f16 tiles: `band` holds `band_floats` zero halves, `half` the
    /// weights.
    ///
    /// # Safety
    /// As `task`, on a CPU with FEAT_FP16.
    #[cfg(target_arch = "aarch64")]
    unsafe fn task_f16(
        &self,
        x: &[f32],
        out: *mut f32,
        rows: std::ops::Range<usize>,
        channels: std::ops::Range<usize>,
        band: &mut [u16],
        half: &[u16],
    ) {
        use crate::neon::float_conv_f16::{narrow_to_f16, tile_f16, TileF16, LANES_F16};
        let g = &self.geometry;
        let p = &self.plan;
        let (kh, kw) = (g.kernel[0], g.kernel[1]);
        let (oh_total, ow_total) = self.out_hw;
        let band_rows = rows.len() + kh - 1;
        let channel_stride = band_rows * p.row_len;
        let taps: Vec<usize> =
            (0..kh).flat_map(|i| (0..kw).map(move |j| i * p.row_len + j)).collect();
        let per_out = g.in_channels * taps.len();
        let vectors = ow_total.div_ceil(LANES_F16);
        for c0 in (0..g.in_channels).step_by(p.chunk) {
            let cs = p.chunk.min(g.in_channels - c0);
            self.fill_band(x, band, c0..c0 + cs, rows.start, band_rows, |src, dst| {
                narrow_to_f16(src, dst)
            });
            let (first, last) = (c0 == 0, c0 + cs == g.in_channels);
            for block in (channels.start / CO_BLOCK_F16)..channels.end.div_ceil(CO_BLOCK_F16) {
                let co = block * CO_BLOCK_F16;
                let valid_channels = CO_BLOCK_F16.min(g.out_channels - co);
                let mut bias = [0f32; CO_BLOCK_F16];
                bias[..valid_channels].copy_from_slice(&self.bias[co..co + valid_channels]);
                let weights = half.as_ptr().add((block * per_out + c0 * taps.len()) * CO_BLOCK_F16);
                for r in 0..rows.len() {
                    for (v0, nv) in row_tiles(vectors) {
                        let ow = v0 * LANES_F16;
                        let t = TileF16 {
                            band: band.as_ptr().add(r * p.row_len + ow),
                            channel_stride,
                            taps: &taps,
                            channels: cs,
                            weights,
                            out: out.add((co * oh_total + rows.start + r) * ow_total + ow),
                            out_plane: oh_total * ow_total,
                            valid_channels,
                            valid_pixels: (nv * LANES_F16).min(ow_total - ow),
                            bias: first.then_some(&bias),
                            relu: last && self.relu,
                        };
                        match nv {
                            3 => tile_f16::<3>(&t),
                            2 => tile_f16::<2>(&t),
                            _ => tile_f16::<1>(&t),
                        }
                    }
                }
            }
        }
    }

    /// 3x3 kernels on the x86 vector families take every vector of a task's rows in tiles of
    /// three (`tile_4x3_k3_spread`).
    #[cfg(target_arch = "x86_64")]
    fn spread_tiles(&self) -> bool {
        self.geometry.kernel == [3, 3] && !matches!(self.isa.width(), Width::Baseline)
    }

    unsafe fn run_tile(&self, t: &Tile<'_>, nv: usize) {
        match self.isa.width() {
            #[cfg(target_arch = "x86_64")]
            Width::Avx512 | Width::Avx2 => match nv {
                3 => crate::avx2::float_conv::tile_4x3(t),
                2 => crate::avx2::float_conv::tile::<2>(t),
                _ => crate::avx2::float_conv::tile::<1>(t),
            },
            Width::Baseline => tile_scalar(t, nv),
        }
    }
}

/// The portable tile: the same sums in the same order per output, in scalar code.
unsafe fn tile_scalar(t: &Tile<'_>, nv: usize) {
    let px = nv * LANES;
    let mut acc = vec![0f32; CO_BLOCK * px];
    for o in 0..CO_BLOCK {
        for p in 0..px {
            acc[o * px + p] = match t.bias {
                Some(b) => b[o],
                None if o < t.valid_channels && p < t.valid_pixels => {
                    *t.out.add(o * t.out_plane + p)
                }
                None => 0.0,
            };
        }
    }
    for c in 0..t.channels {
        for (k, &tap) in t.taps.iter().enumerate() {
            let row = t.band.add(c * t.channel_stride + tap);
            let w = t.weights.add((c * t.taps.len() + k) * CO_BLOCK);
            for o in 0..CO_BLOCK {
                let wo = *w.add(o);
                for p in 0..px {
                    acc[o * px + p] += wo * *row.add(p);
                }
            }
        }
    }
    for o in 0..t.valid_channels {
        for p in 0..t.valid_pixels {
            let v = acc[o * px + p];
            *t.out.add(o * t.out_plane + p) = if t.relu { v.max(0.0) } else { v };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_are_covered_by_wide_tiles_without_a_lone_vector_after_a_wide_one() {
        for vectors in 1..100 {
            let tiles: Vec<_> = row_tiles(vectors).collect();
            assert_eq!(tiles.iter().map(|t| t.1).sum::<usize>(), vectors);
            let mut at = 0;
            for &(start, nv) in &tiles {
                assert_eq!(start, at);
                at += nv;
            }
            if vectors > 1 {
                assert!(tiles.iter().all(|t| t.1 > 1), "{vectors}: {tiles:?}");
            }
        }
    }

    /// The f16 tiles against the f32 reference on values exact in f16 (weights k/256, inputs
    /// k/64): only the f16 sums of each chunk round (a wrong tap, channel or pixel is off by
    /// the size of the output). Odd widths (partial vectors), channels
    /// past one chunk and not a multiple of 8, asymmetric pads, a 5x5 kernel, Relu.
    #[cfg(target_arch = "aarch64")]
    #[test]
    fn f16_tiles_match_the_f32_reference_within_f16_sums() {
        if !f16_accelerated() {
            eprintln!("skipped: this CPU has no FEAT_FP16");
            return;
        }
        assert!(FloatConv::new(
            Conv2dGeometry {
                in_channels: 1,
                out_channels: 1,
                height: 3,
                width: 3,
                kernel: [3, 3],
                stride: [1, 1],
                dilation: [1, 1],
                pads: [1, 1, 1, 1],
            },
            &[0.0; 9],
            None,
            false,
            Isa::Portable
        )
        .unwrap()
        .with_f16()
        .unwrap()
        .is_f16());
        let mut seed = 7u64;
        let mut next = move |span: i64| {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((seed >> 33) as i64 % (2 * span + 1)) - span
        };
        for (ci, co, h, w, k, pads, relu) in [
            (3, 8, 7, 13, 3, [1, 1, 1, 1], false),
            (20, 12, 9, 29, 3, [1, 1, 1, 1], true),
            (16, 16, 5, 24, 3, [0, 1, 2, 0], false),
            (8, 5, 6, 17, 5, [2, 2, 2, 2], true),
            (40, 9, 4, 50, 3, [1, 1, 1, 1], false),
        ] {
            let geo = Conv2dGeometry {
                in_channels: ci,
                out_channels: co,
                height: h,
                width: w,
                kernel: [k, k],
                stride: [1, 1],
                dilation: [1, 1],
                pads,
            };
            let weights: Vec<f32> = (0..co * ci * k * k).map(|_| next(64) as f32 / 256.0).collect();
            let bias: Vec<f32> = (0..co).map(|_| next(64) as f32 / 64.0).collect();
            let x: Vec<f32> = (0..ci * h * w).map(|_| next(64) as f32 / 64.0).collect();
            let (oh, ow) = geo.output().unwrap();
            let reference =
                FloatConv::new(geo.clone(), &weights, Some(&bias), relu, Isa::Portable).unwrap();
            let half = reference.clone().with_f16().unwrap();
            let (mut want, mut got) = (vec![0f32; co * oh * ow], vec![f32::NAN; co * oh * ow]);
            reference.run(&x, 1, &mut want, 1).unwrap();
            half.run(&x, 1, &mut got, 2).unwrap();
            let range = want.iter().fold(0f32, |m, v| m.max(v.abs()));
            let worst = want.iter().zip(&got).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            let mean =
                want.iter().zip(&got).map(|(a, b)| (a - b).abs()).sum::<f32>() / want.len() as f32;
            eprintln!("{ci} -> {co}, {k}x{k}: worst {worst:.2e}, mean {mean:.2e} of {range:.2}");
            // f16 sums of up to 16 x 25 products round at 2^-11 of their size each step.
            assert!(range > 0.5 && worst <= 1e-2 * range, "{geo:?}: {worst} of {range}");
            assert!(mean <= 1e-3 * range, "{geo:?}: mean {mean} of {range}");
            if relu {
                assert!(got.iter().all(|&v| v >= 0.0));
            }
            assert!(half.kernel_name().starts_with("neon_f16_conv_8x24"), "{}", half.kernel_name());
        }
    }

    #[test]
    fn the_band_fits_its_budget_for_monoformer_rows() {
        for (ci, h, w) in [(128, 192, 640), (256, 96, 320), (1024, 12, 40), (3, 192, 640)] {
            let geo = Conv2dGeometry {
                in_channels: ci,
                out_channels: 32,
                height: h,
                width: w,
                kernel: [3, 3],
                stride: [1, 1],
                dilation: [1, 1],
                pads: [1, 1, 1, 1],
            };
            let plan = Plan::new(&geo, geo.output().unwrap(), CO_BLOCK);
            assert!(plan.band_floats(3) * 4 <= BAND_BYTES, "{plan:?}");
            assert!(plan.row_len >= w + 2 && plan.row_len.is_multiple_of(LANES));
            assert!(plan.chunk >= 1 && plan.chunk <= ci.min(MAX_CHUNK));
        }
    }
}
