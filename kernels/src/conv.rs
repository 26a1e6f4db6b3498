//! Quantized 2-D convolution (NCHW, batch 1, group 1): u8 activations x int8 weights.
//!
//! The input is quantized once into a padded, channel-interleaved layout: for every group of 4
//! channels a plane of `Hp x Wp` pixels (the padded input), each pixel 4 bytes (one per channel),
//! padding filled with the zero code. In that layout a 16-pixel run of one tap of one channel
//! group is one 64-byte load, which is exactly the panel operand of `vpdpbusd`.
//!
//! Stride 1 ("direct"): output pixel (y, x) is computed at flat position q = y * Wp + x of the
//! padded grid, and tap (ky, kx) reads q + ky * Wp + kx: a constant offset, so no im2col at all.
//! The Wp - Wo columns per row that fall on padding are computed and dropped by a compressing
//! store. Other strides ("gather"): each tile's panel is packed from 4-byte words first.
//!
//! AMX (`tdpbusd`) takes the activations as the A tile, 16 pixels x 64 bytes, so its blocked
//! input keeps the 16 channel groups of one k-step together per pixel: [k-step][pixel][64 bytes].
//! The direct trick is the same (tap = constant pixel offset) and a tile is one contiguous 1 KB
//! read; C comes out pixel-major and is transposed in the epilogue. Layers narrower than 64
//! input channels stay on AVX-512.
//!
//! AVX2 with AVX-VNNI's `vpdpbusd` on ymm runs the AVX-512 plan on 8-lane vectors: tiles of 24
//! pixels, the same packed weights, each block of 8 output channels in two halves of 4 (16 ymm
//! registers). AVX2 without VNNI works on 16-bit words instead (see `avx2`): the blocked input
//! holds two channels per 4-byte word as 16-bit codes, the weights are packed likewise, blocks
//! are 6 channels and tiles 16 pixels (12 accumulators). Neither has a compressing store:
//! selections that span padding columns are stored lane by lane.
//!
//! The same layout serves NEON's `sdot`: a 16-byte load is 4 pixels x 4 channels, and the packed
//! weights of one k-group (8 channels x 4 bytes) are two registers whose lanes broadcast one
//! channel each. Only the vector width differs (16 lanes vs 4), hence the tile (48 vs 12 pixels).

use crate::aligned::{Aligned64, SharedScratch};
use crate::isa::Isa;
use crate::parallel::{self, SharedMut};
use crate::quantize::ActivationQuant;
use crate::resize::Bilinear;
use crate::{err, Result};

/// Output channels per block of packed weights (all vector kernels but AMX).
pub const MR: usize = 8;
/// Vectors of output pixels per register block (all vector kernels but AMX).
pub const NV: usize = 3;
/// Output pixels per tile of the AVX-512 kernel (16-lane vectors).
pub const TILE: usize = 16 * NV;
/// Tiles per run of the vector kernels' loop over channel blocks (see `tile_block_order`).
#[cfg(target_arch = "x86_64")]
pub(crate) const TILE_RUN: usize = 16;
/// Output pixels (and channels) per block of the AMX kernel: 2 x 2 tiles of 16 x 16.
pub const AMX_TILE: usize = 32;
/// NEON tiles (12 pixels) run in groups of this many per block of output channels, so that the
/// block's weights are reused from L1 across 48 pixels, as in one AVX-512 tile.
#[cfg(target_arch = "aarch64")]
pub(crate) const NEON_TILE_GROUP: usize = 4;
/// Output channels per register block of the AVX2 kernels: a packed block of MR channels runs
/// in halves, since 16 ymm registers hold 4 x NV accumulators and the operands, not 8 x NV.
/// (The emulation spills some of its split halves at 4 rows, yet 2 rows measured no faster.)
#[cfg(target_arch = "x86_64")]
pub(crate) const AVX2_VNNI_ROWS: usize = 4;

/// i32 lanes per vector of the kernel that runs for `isa` (the reference uses the AVX-512 plan).
fn pixel_lanes(isa: Isa) -> usize {
    match isa {
        Isa::NeonDotprod | Isa::Neon => 4,
        Isa::Avx2Vnni | Isa::Avx2 => 8,
        Isa::Amx | Isa::Avx512Vnni | Isa::Portable => 16,
    }
}

/// Input channels per 4-byte word of the blocked input and of the packed weights: four u8 codes,
/// or in the AVX2 family without VNNI two 16-bit codes (widened once, at quantization and
/// packing, instead of at every step; see `avx2`).
fn word_channels(isa: Isa) -> usize {
    if isa == Isa::Avx2 {
        2
    } else {
        4
    }
}

/// The AVX2 kernel on 16-bit words: register blocks of 6 output channels x 2 vectors of 8
/// pixels, 12 accumulators that leave 16 ymm registers room for the two panel vectors, the
/// broadcast and the product (4 x 3 spilled one accumulator per step).
pub(crate) const AVX2_WORDS_BLOCK: usize = 6;
pub(crate) const AVX2_WORDS_NV: usize = 2;

/// Weights within +-this on AVX2 without VNNI take the byte layout of AVX-VNNI with the paired
/// `vpmaddubsw` step (`avx2::accumulate_byte_pairs`): four u8 x s8 products sum to at most
/// 4 x 255 x 32 = 32640, inside the i16 lanes, so the step is exact for them. `calibrate
/// --weight-bits 6` writes such weights.
pub const AVX2_BYTE_STEP_MAX_WEIGHT: u8 = 32;

/// True when every weight code is within +-`AVX2_BYTE_STEP_MAX_WEIGHT`.
pub fn fits_byte_step(weights: &[i8]) -> bool {
    weights.iter().all(|w| w.unsigned_abs() <= AVX2_BYTE_STEP_MAX_WEIGHT)
}

/// Output channels per block of packed weights for `isa`.
fn block_channels(isa: Isa, geo: &Conv2dGeometry) -> usize {
    match isa {
        Isa::Avx2 if avx2_narrow(geo) => AVX2_NARROW_BLOCK,
        Isa::Avx2 => AVX2_WORDS_BLOCK,
        _ => MR,
    }
}

/// AVX2 words kernel, 8, 16, 24 or 32 output channels and several taps: blocks of 8 channels
/// in two parts of 4 rows (8 accumulators each) instead of 6-channel blocks, whose last block
/// wastes a third of its rows at 8 channels. Measured on Zen 3 (`probe conv`, 1 thread): 3x3
/// 16 -> 8 on 96x320 1.31x faster, 32 -> 16 and 32 -> 32 1.05x, 64 channels and more the same
/// or 3% slower, 1x1 layers up to 1.3x slower (each part re-reads the panel).
pub(crate) const AVX2_NARROW_BLOCK: usize = 8;
#[cfg(target_arch = "x86_64")]
pub(crate) const AVX2_NARROW_ROWS: usize = 4;

pub(crate) fn avx2_narrow(geo: &Conv2dGeometry) -> bool {
    let co = geo.out_channels;
    co.is_multiple_of(AVX2_NARROW_BLOCK) && co <= 32 && geo.kernel[0] * geo.kernel[1] > 1
}

/// Vectors of output pixels per tile for `isa` (AMX: its 32-pixel blocks).
fn tile_vectors(isa: Isa) -> usize {
    if isa == Isa::Avx2 {
        AVX2_WORDS_NV
    } else {
        NV
    }
}

/// Output pixels per tile of the kernel that runs for `isa`.
fn tile_pixels(isa: Isa) -> usize {
    match isa {
        Isa::Amx => AMX_TILE,
        _ => pixel_lanes(isa) * tile_vectors(isa),
    }
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Conv2dGeometry {
    pub in_channels: usize,
    pub out_channels: usize,
    /// Input height and width.
    pub height: usize,
    pub width: usize,
    pub kernel: [usize; 2],
    pub stride: [usize; 2],
    pub dilation: [usize; 2],
    /// top, left, bottom, right (ONNX order is top, left, bottom, right too).
    pub pads: [usize; 4],
}

impl Conv2dGeometry {
    pub fn padded(&self) -> (usize, usize) {
        (self.height + self.pads[0] + self.pads[2], self.width + self.pads[1] + self.pads[3])
    }

    /// Output (height, width), or an error when the kernel does not fit.
    pub fn output(&self) -> Result<(usize, usize)> {
        let (hp, wp) = self.padded();
        let span = |k: usize, d: usize| (k - 1) * d + 1;
        if self.kernel.contains(&0) || self.stride.contains(&0) || self.dilation.contains(&0) {
            return err(format!("{self:?}: kernel, stride and dilation must be non-zero"));
        }
        let (eh, ew) =
            (span(self.kernel[0], self.dilation[0]), span(self.kernel[1], self.dilation[1]));
        if hp < eh || wp < ew {
            return err(format!(
                "kernel {}x{} does not fit the padded input {wp}x{hp}",
                self.kernel[1], self.kernel[0]
            ));
        }
        Ok(((hp - eh) / self.stride[0] + 1, (wp - ew) / self.stride[1] + 1))
    }

    pub fn macs(&self) -> u64 {
        let (ho, wo) = self.output().unwrap_or((0, 0));
        (ho * wo * self.out_channels * self.in_channels * self.kernel[0] * self.kernel[1]) as u64
    }
}

#[derive(Debug, Clone)]
pub(crate) enum Panels {
    /// Stride 1: panels are read in place from the padded input.
    Direct,
    /// Other strides: word offset of each output pixel's top-left tap in the padded plane.
    Gather { pixel_base: Vec<u32> },
}

/// One quantized convolution with its weights packed for the kernel.
#[derive(Debug, Clone)]
pub struct QConv2d {
    pub(crate) geo: Conv2dGeometry,
    pub(crate) act: ActivationQuant,
    pub(crate) isa: Isa,
    pub(crate) out_hw: (usize, usize),
    /// [Co][Ci][kh][kw] for the reference path (the portable family); empty for the vector
    /// families.
    pub(crate) weights: Vec<i8>,
    /// [co block][k-group][MR][4]: k-group = (channel group, tap). AMX: [16-channel block][tap]
    /// [k-step][channel group][16 channels][4], one B tile per (block, tap, k-step).
    pub(crate) packed: Aligned64,
    /// zero_point x sum of the channel's weights (zero point in the kernel's code domain): the
    /// zero-point correction.
    pub(crate) corrections: Vec<i32>,
    /// activation scale x weight scale, per output channel.
    pub(crate) scales: Vec<f32>,
    pub(crate) bias: Vec<f32>,
    pub(crate) channel_groups: usize,
    /// Channel groups of the blocked input: `channel_groups`, or for AMX rounded up to whole
    /// k-steps (the extra planes meet zero weights).
    pub(crate) padded_groups: usize,
    /// AMX: channel groups per k-step (4-byte columns of an A tile, rows of a B tile).
    pub(crate) amx_step_groups: usize,
    /// Tap offsets in bytes within a channel-group plane.
    pub(crate) tap_bytes: Vec<usize>,
    pub(crate) plane_words: usize,
    pub(crate) panels: Panels,
    /// Output pixels per tile (NV vectors of the kernel's lanes).
    pub(crate) tile: usize,
    pub(crate) tiles: usize,
    /// Per tile and vector: the lanes stored and the output offset of the first one.
    pub(crate) stores: Vec<(u16, u32)>,
    /// Every k-group (channel group, tap) as a byte offset from a tile's panel, in order: the
    /// blocked input's planes for direct panels, the gathered panel's runs otherwise (NEON).
    #[cfg_attr(not(target_arch = "aarch64"), allow(dead_code))]
    pub(crate) kgroup_bytes: Vec<usize>,
    /// max(0, y) in the epilogue (a fused Relu).
    pub(crate) relu: bool,
    /// No weight code is -128, so two products of signed codes fit one i16 lane: what the `neon`
    /// family's widening products need to pair k-groups (see `neon::widening`).
    pub(crate) pairs_fit_i16: bool,
    /// AVX2 without VNNI, 8-bit activations and weights that `fits_byte_step`: the layer runs
    /// on AVX-VNNI's byte layout (`layout`) with the paired `vpmaddubsw` step.
    pub(crate) byte_step: bool,
    /// Every weight code within +-32 (`fits_byte_step`): the `neon` family's widening products
    /// keep four k-groups per 16-bit lane (see `neon::widening`).
    pub(crate) six_bit_weights: bool,
    /// The blocked input of the last call, reused by the next one.
    pub(crate) blocked: SharedScratch,
    /// A bilinear up-sample that produced the input, done row by row while blocking it (the
    /// up-sampled f32 tensor is never written; `with_input_resize`).
    pub(crate) input_resize: Option<Bilinear>,
}

thread_local! {
    /// Per-thread rows of a resized input on their way into the blocked layout.
    static RESIZED_ROWS: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

impl QConv2d {
    /// `weights` is [Co][Ci][kh][kw] int8 (symmetric: zero point 0); `weight_scales` has one
    /// entry per output channel or one for all.
    pub fn new(
        geo: Conv2dGeometry,
        act: ActivationQuant,
        weights: Vec<i8>,
        weight_scales: &[f32],
        bias: Option<&[f32]>,
        isa: Isa,
    ) -> Result<Self> {
        act.check()?;
        isa.check()?;
        let (ho, wo) = check_geometry(&geo, weights.len())?;
        if act.is_wide() {
            check_wide_sum(&geo, &act)?;
        }
        let isa = family_for(isa, &geo, &act);
        let six_bit_weights = fits_byte_step(&weights);
        let byte_step = isa == Isa::Avx2 && !act.is_wide() && six_bit_weights;
        let layout = if byte_step { Isa::Avx2Vnni } else { isa };
        let co = geo.out_channels;
        let mut scales = expand_scales(weight_scales, co, act.scale, "weight scale")?;
        let mut bias = match bias {
            Some(b) if b.len() == co => b.to_vec(),
            Some(b) => return err(format!("bias has {} values, expected {co}", b.len())),
            None => vec![0.0; co],
        };
        let taps = geo.kernel[0] * geo.kernel[1];
        let per_channel = geo.in_channels * taps;
        let mut corrections: Vec<i32> = weights
            .chunks_exact(per_channel)
            .map(|w| w.iter().map(|&v| v as i32).sum::<i32>() * act.kernel_zero_point(layout))
            .collect();
        let packing = pack_weights(&geo, &weights, layout);
        let pairs_fit_i16 = !weights.contains(&i8::MIN);
        if isa == Isa::Amx {
            // The epilogue loads 16 channels at a time.
            let padded = co.div_ceil(AMX_TILE) * AMX_TILE;
            corrections.resize(padded, 0);
            scales.resize(padded, 0.0);
            bias.resize(padded, 0.0);
        }
        let plan = plan_tiles(&geo, (ho, wo), layout);
        // One copy of the weights stays: packed for a vector family, plain for the reference.
        let (weights, packed) = if isa.is_fast() {
            (Vec::new(), Aligned64::from(&packing.packed[..]))
        } else {
            (weights, Aligned64::default())
        };
        let kgroup_bytes = match plan.panels {
            Panels::Direct => (0..packing.groups)
                .flat_map(|g| plan.tap_bytes.iter().map(move |&t| g * plan.plane_words * 4 + t))
                .collect(),
            Panels::Gather { .. } => {
                (0..packing.groups * plan.tap_bytes.len()).map(|kg| kg * plan.tile * 4).collect()
            }
        };
        Ok(QConv2d {
            out_hw: (ho, wo),
            kgroup_bytes,
            weights,
            packed,
            corrections,
            scales,
            bias,
            channel_groups: packing.groups,
            padded_groups: packing.padded_groups,
            amx_step_groups: packing.amx_step_groups,
            tap_bytes: plan.tap_bytes,
            plane_words: plan.plane_words,
            panels: plan.panels,
            tile: plan.tile,
            tiles: plan.tiles,
            stores: plan.stores,
            geo,
            act,
            isa,
            relu: false,
            pairs_fit_i16,
            byte_step,
            six_bit_weights,
            blocked: SharedScratch::default(),
            input_resize: None,
        })
    }

    /// Applies max(0, x) to the input as it is quantized: a Relu before the convolution (the
    /// codes are clamped at the zero point, which is exact since quantization is monotone).
    pub fn with_input_relu(mut self, relu: bool) -> Self {
        if relu {
            self.act = self.act.after_relu();
        }
        self
    }

    /// Takes the input of `resize` instead of its output: the geometry stays that of the
    /// resized input, and each resized row is made while it is quantized into the blocked
    /// layout. The f32 up-sample (a 63 MB tensor before MonoFormer's last 3x3 conv) is never
    /// written or read back.
    /// The resize runs on this convolution's kernel family.
    pub fn with_input_resize(mut self, mut resize: Bilinear) -> Result<Self> {
        let g = &self.geo;
        if resize.channels != g.in_channels || resize.output != (g.height, g.width) {
            return err(format!(
                "a resize to {} planes of {:?} cannot feed a convolution of {} planes of {}x{}",
                resize.channels, resize.output, g.in_channels, g.height, g.width
            ));
        }
        resize.isa = self.isa;
        self.input_resize = Some(resize);
        Ok(self)
    }

    /// The (height, width) of the input `run` takes: the geometry's, or the resize's input.
    pub fn input_hw(&self) -> (usize, usize) {
        match &self.input_resize {
            Some(r) => r.input,
            None => (self.geo.height, self.geo.width),
        }
    }

    /// Applies max(0, y) in the epilogue: a Relu that followed the convolution.
    pub fn with_relu(mut self, relu: bool) -> Self {
        self.relu = relu;
        self
    }

    pub fn geometry(&self) -> &Conv2dGeometry {
        &self.geo
    }

    pub fn output_hw(&self) -> (usize, usize) {
        self.out_hw
    }

    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// The family whose operand layout the layer uses: its own, or for the AVX2 byte step
    /// AVX-VNNI's (the same blocked input, packing and tiles; only the dot step differs).
    pub(crate) fn layout(&self) -> Isa {
        if self.byte_step {
            Isa::Avx2Vnni
        } else {
            self.isa
        }
    }

    /// A short description of the code path, for `info` and profiles.
    pub fn kernel_name(&self) -> String {
        let path = match self.panels {
            Panels::Direct => "direct",
            Panels::Gather { .. } => "gather",
        };
        let suffix = [
            (self.act.is_wide(), "_a16"),
            (self.relu, "_relu"),
            (self.input_resize.is_some(), "_on_bilinear"),
            (self.act.floor > self.act.lowest(), "_on_relu"),
        ]
        .iter()
        .filter(|(on, _)| *on)
        .map(|(_, s)| *s)
        .collect::<String>();
        match self.isa {
            Isa::Amx => format!("amx_i8_conv_{AMX_TILE}x{AMX_TILE}_{path}{suffix}"),
            Isa::Avx512Vnni => format!("avx512vnni_i8_conv_{MR}x{}_{path}{suffix}", self.tile),
            Isa::Avx2Vnni => format!("avx2vnni_i8_conv_{MR}x{}_{path}{suffix}", self.tile),
            Isa::Avx2 if self.byte_step => {
                format!("avx2_i8_conv_{MR}x{}_bytes_{path}{suffix}", self.tile)
            }
            Isa::Avx2 => format!(
                "avx2_i8_conv_{}x{}_{path}{suffix}",
                block_channels(self.isa, &self.geo),
                self.tile
            ),
            Isa::NeonDotprod => format!("neon_dotprod_i8_conv_{MR}x{}_{path}{suffix}", self.tile),
            Isa::Neon => {
                let run = match (self.six_bit_weights, self.pairs_fit_i16) {
                    (true, _) => "_w6",
                    (false, true) => "",
                    (false, false) => "_unpaired",
                };
                format!("neon_i8_conv_{MR}x{}_{path}{suffix}{run}", self.tile)
            }
            Isa::Portable => format!("portable_i8_conv{suffix}"),
        }
    }

    /// Runs the convolution on a [Ci][H][W] input (H x W: `input_hw`) into a [Co][Ho][Wo] output.
    pub fn run(&self, input: &[f32], output: &mut [f32], threads: usize) -> Result<()> {
        let g = &self.geo;
        let (ho, wo) = self.out_hw;
        let (h, w) = self.input_hw();
        if input.len() != g.in_channels * h * w {
            return err(format!(
                "input has {} values, expected {}x{h}x{w}",
                input.len(),
                g.in_channels
            ));
        }
        if output.len() != g.out_channels * ho * wo {
            return err(format!(
                "output has {} values, expected {}x{ho}x{wo}",
                output.len(),
                g.out_channels
            ));
        }
        if !self.isa.is_fast() {
            self.run_reference(input, output);
            return Ok(());
        }
        let len = self.byte_planes() * self.plane_bytes();
        // Padding is the zero code: bytes, 16-bit words in the widened layout, or a 16-bit
        // code's high and low byte planes.
        let zero = self.act.zero_code() as i16;
        let [lo, hi] = zero.to_le_bytes();
        let patterns = match word_channels(self.layout()) {
            2 => vec![[lo, hi, lo, hi]],
            _ if self.byte_planes() == 2 => vec![[hi; 4], [lo ^ 0x80; 4]],
            _ => vec![[self.act.kernel_zero(self.layout()); 4]],
        };
        self.blocked
            .with(len, &patterns, |reused| self.run_blocked(input, output, threads, reused));
        Ok(())
    }

    /// Bytes of one plane of the blocked input.
    fn plane_bytes(&self) -> usize {
        self.padded_groups * self.plane_words * 4
    }

    /// Planes of the blocked input: on NEON a 16-bit code c = 256 h + l goes in two, its high
    /// bytes h (signed) and then its low bytes l - 128, each multiplied by `sdot` as an 8-bit
    /// code (the sums combine as 256 x high + low; the 128 x weight sum is in the correction,
    /// as for 8-bit codes). One plane otherwise.
    pub(crate) fn byte_planes(&self) -> usize {
        if self.isa.is_neon() && self.act.is_wide() {
            2
        } else {
            1
        }
    }

    fn run_blocked(
        &self,
        input: &[f32],
        output: &mut [f32],
        threads: usize,
        reused: &mut Aligned64,
    ) {
        let blocked = self.blocked_input(input, threads, reused);
        // SAFETY (every arm): the ISA was detected (for AMX, also granted) when the kernel was
        // built, all offsets were sized in `new` for this geometry, and tiles write disjoint
        // output lanes.
        match self.isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Amx => self.split_tiles(output, threads, (4, 1), |t, out| unsafe {
                self.tiles_amx(blocked, t, out)
            }),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512Vnni => self.split_tiles(output, threads, (8, 1), |t, out| unsafe {
                self.tiles_avx512(blocked, t, out)
            }),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2Vnni => self.split_tiles(output, threads, (8, 1), |t, out| unsafe {
                self.tiles_avx2_vnni(blocked, t, out)
            }),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 if self.byte_step => {
                self.split_tiles(output, threads, (8, 1), |t, out| unsafe {
                    self.tiles_avx2_byte_step(blocked, t, out)
                })
            }
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => self.split_tiles(output, threads, (8, TILE_RUN / 2), |t, out| unsafe {
                self.tiles_avx2_emulated(blocked, t, out)
            }),
            #[cfg(target_arch = "aarch64")]
            Isa::NeonDotprod => self.split_tiles(output, threads, (8, 1), |t, out| unsafe {
                self.tiles_neon_dotprod(blocked, t, out)
            }),
            #[cfg(target_arch = "aarch64")]
            Isa::Neon => self.split_tiles(output, threads, (8, 1), |t, out| unsafe {
                self.tiles_neon_widening(blocked, t, out)
            }),
            _ => self.run_reference(input, output),
        }
    }

    /// Runs `tiles(range, output)` over the pool: `per_thread` runs of whole tiles per thread,
    /// enough for the pool to balance uneven tiles, but no fewer than `min_run` tiles per run.
    #[cfg_attr(not(any(target_arch = "x86_64", target_arch = "aarch64")), allow(dead_code))]
    fn split_tiles(
        &self,
        output: &mut [f32],
        threads: usize,
        (per_thread, min_run): (usize, usize),
        tiles: impl Fn(std::ops::Range<usize>, SharedMut) + Sync + Send,
    ) {
        let threads = threads.max(1);
        // Every chunk reads all the weights: at least `min_run` tiles each where the layer
        // has tiles enough (a 3x3 1024 -> 1024 layer on 12x40 pixels has 32: 2 threads x 8
        // chunks of 2 tiles were 1.3x slower than 4 of 8 on Zen 3).
        let by_reuse = (self.tiles / min_run.max(1)).max(threads);
        let chunks = self.tiles.min(threads * per_thread).min(by_reuse);
        let per_chunk = self.tiles.div_ceil(chunks.max(1));
        let out = SharedMut(output.as_mut_ptr());
        parallel::for_each(chunks, threads, |chunk| {
            let first = chunk * per_chunk;
            tiles(first..(first + per_chunk).min(self.tiles), out);
        });
    }

    /// The padded, channel-interleaved input codes (see the module comment) in the kernel's
    /// operand domain, one channel group per task. AMX keeps the groups of one k-step together
    /// per pixel instead: [k-step][padded pixel][group][4], so that 16 consecutive pixels of a
    /// k-step are one contiguous tile.
    ///
    /// The buffer is the op's own, kept between calls: its padding holds the zero code from the
    /// first call on and only the interior is rewritten (no page faults, no fill per call).
    fn blocked_input<'a>(
        &self,
        input: &[f32],
        threads: usize,
        reused: &'a mut Aligned64,
    ) -> &'a [u8] {
        let g = &self.geo;
        debug_assert_eq!(reused.len(), self.byte_planes() * self.plane_bytes());
        let dst = SharedMut(reused.as_mut_ptr());
        // One task per (run of groups, input row): AMX fills the groups of one k-step of a row
        // together, while those pixels' 4 x kc-byte runs are in L1.
        let (pixel_words, run) = if self.isa == Isa::Amx {
            (self.amx_step_groups, self.amx_step_groups)
        } else {
            (1, 1)
        };
        let runs = self.channel_groups.div_ceil(run);
        // Tasks of several rows where there are tasks enough (8 per thread): one call per row
        // was ~100 instructions of dispatch and thread-local lookup per row of 10 to 320 pixels.
        let per_task = (runs * g.height / (8 * threads.max(1))).clamp(1, g.height);
        let chunks = g.height.div_ceil(per_task);
        parallel::for_each(runs * chunks, threads, |task| {
            let (r, chunk) = (task / chunks, task % chunks);
            RESIZED_ROWS.with(|scratch| {
                let scratch = &mut scratch.borrow_mut();
                let ys = chunk * per_task..((chunk + 1) * per_task).min(g.height);
                #[cfg(target_arch = "aarch64")]
                if self.isa.is_neon() && self.input_resize.is_none() {
                    return self.block_rows_neon(input, r, ys, dst);
                }
                #[cfg(target_arch = "x86_64")]
                if self.isa == Isa::Avx2 && self.input_resize.is_none() {
                    return self.block_rows_avx2(input, r, ys, dst);
                }
                for y in ys {
                    self.block_row(input, r, y, run, pixel_words, dst, scratch);
                }
            });
        });
        reused
    }

    /// Rows `ys` of channel group r (runs are single groups on NEON), into the blocked input at
    /// `dst`: one quantization call per group and task, not per row (`RowSpan`).
    #[cfg(target_arch = "aarch64")]
    fn block_rows_neon(
        &self,
        input: &[f32],
        r: usize,
        ys: std::ops::Range<usize>,
        dst: SharedMut<u8>,
    ) {
        use crate::neon::RowSpan;
        let g = &self.geo;
        let (_, wp) = g.padded();
        let plane = g.height * g.width;
        let dst_word = r * self.plane_words + (ys.start + g.pads[0]) * wp + g.pads[1];
        let span = RowSpan { count: ys.len(), src_stride: g.width, dst_stride: 4 * wp };
        // SAFETY: channel ch's rows ys are in the input (ys within the height); group r's rows
        // ys of the padded grid are this task's own words of `dst` (g.width pixels each); NEON is
        // baseline on aarch64.
        unsafe {
            let ptrs: [Option<*const f32>; 4] = std::array::from_fn(|c| {
                let ch = r * 4 + c;
                (ch < g.in_channels).then(|| input.as_ptr().add(ch * plane + ys.start * g.width))
            });
            let out = dst.ptr().add(4 * dst_word);
            if self.act.is_wide() {
                let both = [out, out.add(self.plane_bytes())];
                crate::neon::quantize_interleave4_planes(&self.act, ptrs, g.width, span, both);
            } else {
                crate::neon::quantize_interleave4_signed(&self.act, ptrs, g.width, span, out);
            }
        }
    }

    /// Rows `ys` of channel group r (runs are single groups off AMX) on the AVX2 family, in
    /// both of its layouts, into the blocked input at `dst`: `block_row`'s calls without its
    /// per-row dispatch (~150 instructions a row, as counted on NEON).
    #[cfg(target_arch = "x86_64")]
    fn block_rows_avx2(
        &self,
        input: &[f32],
        r: usize,
        ys: std::ops::Range<usize>,
        dst: SharedMut<u8>,
    ) {
        let g = &self.geo;
        let (_, wp) = g.padded();
        let plane = g.height * g.width;
        let wc = word_channels(self.layout());
        let source = |c: usize, y: usize| {
            let ch = r * wc + c;
            // SAFETY: channel ch < in_channels has rows 0..height of g.width floats.
            (ch < g.in_channels).then(|| unsafe { input.as_ptr().add(ch * plane + y * g.width) })
        };
        for y in ys {
            let dst_word = r * self.plane_words + (y + g.pads[0]) * wp + g.pads[1];
            // SAFETY: group r's row y of the padded grid (g.width words) is this task's own; the
            // AVX2 family was detected when the kernel was built.
            unsafe {
                let out = dst.ptr().add(4 * dst_word);
                if wc == 2 {
                    let pair = std::array::from_fn(|c| source(c, y));
                    crate::avx2::quantize_interleave2_words(&self.act, pair, g.width, out);
                } else {
                    let quad = std::array::from_fn(|c| source(c, y));
                    crate::avx2::quantize_interleave4(&self.act, quad, g.width, out);
                }
            }
        }
    }

    /// Row y of the channel groups of run r, into the blocked input at `dst`. The rows come
    /// from the input, or for a resized input are made in `scratch` first.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn block_row(
        &self,
        input: &[f32],
        r: usize,
        y: usize,
        run: usize,
        pixel_words: usize,
        dst: SharedMut<u8>,
        scratch: &mut Vec<f32>,
    ) {
        let g = &self.geo;
        let (_, wp) = g.padded();
        let plane = g.height * g.width;
        let flip = self.act.kernel_zero(self.layout()) ^ self.act.zero();
        let wc = word_channels(self.layout());
        let first_channel = r * run * wc;
        let channels = first_channel..((r + 1) * run * wc).min(g.in_channels);
        let rows_base: *const f32 = match &self.input_resize {
            None => input.as_ptr(),
            Some(resize) => {
                let (ih, iw) = resize.input;
                scratch.resize(iw + channels.len() * g.width, 0.0);
                let (vertical, rows) = scratch.split_at_mut(iw);
                for (ch, out) in channels.clone().zip(rows.chunks_exact_mut(g.width)) {
                    resize.rows_of_plane(
                        &input[ch * ih * iw..(ch + 1) * ih * iw],
                        y..y + 1,
                        vertical,
                        out,
                    );
                }
                rows.as_ptr()
            }
        };
        // Row y of input channel ch (< in_channels): g.width floats.
        let row = |ch: usize| -> *const f32 {
            // SAFETY: in the input, channel ch's row y; in the scratch, its one resized row.
            unsafe {
                match self.input_resize {
                    None => rows_base.add(ch * plane + y * g.width),
                    Some(_) => rows_base.add((ch - first_channel) * g.width),
                }
            }
        };
        {
            #[cfg(target_arch = "x86_64")]
            if self.isa == Isa::Amx && run == 16 {
                // A whole k-step of 16 groups: whole 64-byte pixel runs, transposed in registers.
                let groups: [[Option<*const f32>; 4]; 16] = std::array::from_fn(|gi| {
                    std::array::from_fn(|c| {
                        let ch = (r * 16 + gi) * 4 + c;
                        (ch < g.in_channels).then(|| row(ch))
                    })
                });
                let dst_word = r * self.plane_words * 16 + ((y + g.pads[0]) * wp + g.pads[1]) * 16;
                // SAFETY: task (r, y) owns the row's g.width pixel runs of k-step r; each input
                // row has g.width values.
                unsafe {
                    crate::avx512::quantize_pixel_major16(
                        &self.act,
                        &groups,
                        g.width,
                        dst.ptr().add(4 * dst_word),
                    )
                };
                return;
            }
            for cg in r * run..((r + 1) * run).min(self.channel_groups) {
                let group_base = if self.isa == Isa::Amx {
                    let kc = self.amx_step_groups;
                    (cg / kc) * self.plane_words * kc + cg % kc
                } else {
                    cg * self.plane_words
                };
                let dst_word = group_base + ((y + g.pads[0]) * wp + g.pads[1]) * pixel_words;
                // SAFETY: channel group cg owns its words of `out`; a row spans g.width pixels.
                let row_out = unsafe {
                    std::slice::from_raw_parts_mut(
                        dst.ptr().add(4 * dst_word),
                        4 * ((g.width - 1) * pixel_words + 1),
                    )
                };
                #[cfg(target_arch = "x86_64")]
                if self.layout() == Isa::Avx2 {
                    let pair: [Option<*const f32>; 2] = std::array::from_fn(|c| {
                        let ch = cg * 2 + c;
                        (ch < g.in_channels).then(|| row(ch))
                    });
                    // SAFETY: each row has g.width values; the destination row has g.width words.
                    unsafe {
                        crate::avx2::quantize_interleave2_words(
                            &self.act,
                            pair,
                            g.width,
                            row_out.as_mut_ptr(),
                        )
                    };
                    continue;
                }
                let ptrs: [Option<*const f32>; 4] = std::array::from_fn(|c| {
                    let ch = cg * 4 + c;
                    (ch < g.in_channels).then(|| row(ch))
                });
                #[cfg(target_arch = "x86_64")]
                if matches!(self.isa, Isa::Avx512Vnni | Isa::Amx) {
                    // SAFETY: each row has g.width values; the destination row has g.width words.
                    unsafe {
                        crate::avx512::quantize_interleave4(
                            &self.act,
                            ptrs,
                            g.width,
                            row_out.as_mut_ptr(),
                            pixel_words,
                        )
                    };
                    continue;
                }
                #[cfg(target_arch = "x86_64")]
                if self.layout() == Isa::Avx2Vnni {
                    // SAFETY: each row has g.width values; the destination row has g.width words
                    // (pixel_words is 1 outside AMX).
                    unsafe {
                        crate::avx2::quantize_interleave4(
                            &self.act,
                            ptrs,
                            g.width,
                            row_out.as_mut_ptr(),
                        )
                    };
                    continue;
                }
                #[cfg(target_arch = "aarch64")]
                if self.isa.is_neon() && self.act.is_wide() {
                    // SAFETY: as above, in both planes (the low one `plane_bytes` further).
                    unsafe {
                        crate::neon::quantize_interleave4_planes(
                            &self.act,
                            ptrs,
                            g.width,
                            crate::neon::RowSpan::ONE,
                            [row_out.as_mut_ptr(), row_out.as_mut_ptr().add(self.plane_bytes())],
                        )
                    };
                    continue;
                }
                #[cfg(target_arch = "aarch64")]
                if self.isa.is_neon() {
                    // SAFETY: as above; NEON is baseline on aarch64.
                    unsafe {
                        crate::neon::quantize_interleave4_signed(
                            &self.act,
                            ptrs,
                            g.width,
                            crate::neon::RowSpan::ONE,
                            row_out.as_mut_ptr(),
                        )
                    };
                    continue;
                }
                for (c, p) in ptrs.iter().enumerate() {
                    if let Some(p) = p {
                        // SAFETY: each row has g.width values.
                        let src = unsafe { std::slice::from_raw_parts(*p, g.width) };
                        for (x, &v) in src.iter().enumerate() {
                            row_out[4 * x * pixel_words + c] = self.act.quantize(v) ^ flip;
                        }
                    }
                }
            }
        }
    }

    /// Calls `f(tile, block)` for every tile of `tiles` and channel block: with panels read in
    /// place, in runs of TILE_RUN tiles per block, so that a block's output planes are written
    /// TILE_RUN tiles at a time (a tile at a time over all blocks writes every plane at once:
    /// that many write streams bound the 1x1 layers, 1.3-1.7x slower in a side-by-side probe);
    /// the run's operands stay in L2 across the blocks. Gathered panels go a tile at a time,
    /// block 0 first (it fills the tile's panel).
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    pub(crate) fn tile_block_order(
        &self,
        tiles: std::ops::Range<usize>,
        blocks: usize,
        mut f: impl FnMut(usize, usize),
    ) {
        self.tile_block_chunk_order(tiles, blocks, 1, |tile, _, block, _| f(tile, block))
    }

    /// As `tile_block_order`, with each block's reduction cut into `chunks` parts taken in
    /// turn over the whole run: `f(tile, slot, block, chunk)`, where `slot` is the tile's place
    /// in its run (where its partial sums wait for the next chunk). A chunk's weights are read
    /// from L1 by every tile of the run instead of from L2 by each.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    pub(crate) fn tile_block_chunk_order(
        &self,
        tiles: std::ops::Range<usize>,
        blocks: usize,
        chunks: usize,
        mut f: impl FnMut(usize, usize, usize, usize),
    ) {
        let run = match self.panels {
            Panels::Direct => TILE_RUN,
            Panels::Gather { .. } => 1,
        };
        let mut start = tiles.start;
        while start < tiles.end {
            let group = start..(start + run).min(tiles.end);
            start = group.end;
            for block in 0..blocks {
                for chunk in 0..chunks {
                    for (slot, tile) in group.clone().enumerate() {
                        f(tile, slot, block, chunk);
                    }
                }
            }
        }
    }

    /// Packs one tile's panel for the gather path: for every k-group (channel group, tap), the
    /// tile's pixels as 4-byte words (pixels past the end repeat the last one; not stored).
    pub(crate) fn gather_panel(
        &self,
        blocked: &[u8],
        pixel_base: &[u32],
        tile: usize,
        dst: &mut [u32],
    ) {
        let taps = self.tap_bytes.len();
        let first = tile * self.tile;
        let inside =
            &pixel_base[first.min(pixel_base.len())..(first + self.tile).min(pixel_base.len())];
        let last = *pixel_base.last().expect("a convolution has pixels") as usize;
        // One bounds check for the whole panel instead of one per word: the largest word read
        // is the last channel group's plane, the last pixel (bases grow with the pixel) and
        // the largest tap.
        let max_tap = self.tap_bytes.iter().max().map_or(0, |&b| b / 4);
        let max_word = (self.channel_groups - 1) * self.plane_words + last + max_tap;
        assert!(4 * (max_word + 1) <= blocked.len(), "gather panel past the blocked input");
        assert!(dst.len() >= self.channel_groups * taps * self.tile);
        // SAFETY: every index below is at most `max_word`, checked above.
        let word =
            |i: usize| unsafe { (blocked.as_ptr().add(4 * i) as *const u32).read_unaligned() };
        #[cfg(target_arch = "aarch64")]
        if self.geo.stride[1] == 2 && inside.len() == self.tile && self.tile % 4 == 0 {
            return self.gather_quads(blocked, inside, max_tap, dst);
        }
        for cg in 0..self.channel_groups {
            let plane = cg * self.plane_words;
            for t in 0..taps {
                let offset = plane + self.tap_bytes[t] / 4;
                let run = &mut dst[(cg * taps + t) * self.tile..][..self.tile];
                let (run_inside, run_past) = run.split_at_mut(inside.len());
                for (d, &base) in run_inside.iter_mut().zip(inside) {
                    *d = word(offset + base as usize);
                }
                run_past.fill(word(offset + last));
            }
        }
    }

    /// `gather_panel` of a whole tile of a layer with column stride 2: 4 pixels in a row are
    /// every other word, one `ld2` (which deinterleaves) per quad instead of 4 indexed loads.
    /// A tile with a quad that crosses a row, or a run whose loads would pass the input, takes
    /// the words one by one.
    /// (MonoFormer's stride-2 rows are multiples of 4 pixels: its quads never cross.)
    #[cfg(target_arch = "aarch64")]
    fn gather_quads(&self, blocked: &[u8], inside: &[u32], max_tap: usize, dst: &mut [u32]) {
        use std::arch::aarch64::*;
        let taps = self.tap_bytes.len();
        let words = blocked.len() / 4;
        // A tile of 12 pixels in one row (most of them): every run is the 24 words from the
        // first pixel's, every other one: three `ld2` and one store per k-group, no per-quad
        // bases (the stem's 7 x 7 / 2 gathers 49 runs per channel group and tile).
        const ROW_TILE: usize = crate::neon::CONV_NV * crate::neon::LANES;
        if inside.len() == ROW_TILE && inside.windows(2).all(|p| p[1] == p[0] + 2) {
            let max_offset = (self.channel_groups - 1) * self.plane_words + max_tap;
            let first = inside[0] as usize;
            if max_offset + first + 2 * ROW_TILE <= words
                && dst.len() >= self.channel_groups * taps * ROW_TILE
            {
                // SAFETY: every run reads the words offset + first .. + 24 with offset at most
                // `max_offset` (checked: inside `blocked`) and writes its 12 words of `dst`
                // (checked).
                unsafe {
                    let from = (blocked.as_ptr() as *const u32).add(first);
                    let mut to = dst.as_mut_ptr();
                    for cg in 0..self.channel_groups {
                        let plane = from.add(cg * self.plane_words);
                        for &tap in &self.tap_bytes {
                            let src = plane.add(tap / 4);
                            let quads = uint32x4x3_t(
                                vld2q_u32(src).0,
                                vld2q_u32(src.add(8)).0,
                                vld2q_u32(src.add(16)).0,
                            );
                            vst1q_u32_x3(to, quads);
                            to = to.add(ROW_TILE);
                        }
                    }
                }
                return;
            }
        }
        let regular = inside.chunks_exact(4).all(|p| (1..4).all(|i| p[i] == p[0] + 2 * i as u32));
        // Where the last quad's load ends (its base is the last pixel's less 6), past `offset`.
        let reach = *inside.last().expect("a whole tile") as usize + 2;
        for cg in 0..self.channel_groups {
            let plane = cg * self.plane_words;
            for t in 0..taps {
                let offset = plane + self.tap_bytes[t] / 4;
                let run = &mut dst[(cg * taps + t) * self.tile..][..self.tile];
                if regular && offset + reach <= words {
                    for (d, p) in run.chunks_exact_mut(4).zip(inside.chunks_exact(4)) {
                        // SAFETY: the load reads the 8 words from this quad's first, inside
                        // `blocked` (checked for the last quad, whose bases are the largest);
                        // `d` holds 4 words.
                        unsafe {
                            let src = blocked.as_ptr().add(4 * (offset + p[0] as usize));
                            vst1q_u32(d.as_mut_ptr(), vld2q_u32(src as *const u32).0);
                        }
                    }
                } else {
                    for (d, &base) in run.iter_mut().zip(inside) {
                        let i = 4 * (offset + base as usize);
                        *d = u32::from_ne_bytes(blocked[i..i + 4].try_into().unwrap());
                    }
                }
            }
        }
    }
}

/// The output size of a non-empty convolution whose weight has `weight_len` values.
fn check_geometry(geo: &Conv2dGeometry, weight_len: usize) -> Result<(usize, usize)> {
    let (co, ci) = (geo.out_channels, geo.in_channels);
    let [kh, kw] = geo.kernel;
    if co == 0 || ci == 0 || geo.height == 0 || geo.width == 0 {
        return err(format!("{geo:?}: empty convolution"));
    }
    let out = geo.output()?;
    if weight_len != co * ci * kh * kw {
        return err(format!("weight has {weight_len} values, expected {co}x{ci}x{kh}x{kw}"));
    }
    Ok(out)
}

/// The family a layer runs on when `isa` is asked for. AMX pays off where the products
/// dominate: whole k-steps (16 channel groups, 64 channels) and more than one tap. Narrower
/// layers run mostly on padding, and 1x1 layers are bound by the activations' memory traffic,
/// where the AVX-512 kernel's planar quantization streams better (BENCHMARKS.md, per-layer
/// profile).
fn family_for(isa: Isa, geo: &Conv2dGeometry, act: &ActivationQuant) -> Isa {
    if act.is_wide() {
        // 16-bit codes: the word kernel of AVX2 (present on every x86 family) multiplies them
        // as it does widened bytes; NEON as two byte planes; elsewhere the reference.
        return if isa.is_fast() && cfg!(target_arch = "x86_64") && Isa::Avx2.is_supported() {
            Isa::Avx2
        } else if isa.is_neon() {
            isa
        } else {
            Isa::Portable
        };
    }
    let amx_pays =
        geo.in_channels.div_ceil(4) >= crate::amx::TILE_ROWS && geo.kernel[0] * geo.kernel[1] > 1;
    if isa == Isa::Amx && !amx_pays {
        Isa::Avx512Vnni
    } else {
        isa
    }
}

/// The packed weight of one layer and the channel grouping it implies.
struct Packing {
    packed: Vec<u8>,
    /// Channel groups (of `word_channels`).
    groups: usize,
    /// `groups`, or for AMX rounded up to whole k-steps.
    padded_groups: usize,
    /// AMX: channel groups per k-step.
    amx_step_groups: usize,
}

/// Most products per output that 16-bit activations can sum in i32 without overflow: each is at
/// most 2^15 x 2^7 in magnitude (an int8 weight of -128 included), so 511 of them stay below
/// 2^31. With a zero point other than 0, code minus zero point spans 17 bits: half as many.
pub fn wide_max_products(zero_point: i32) -> usize {
    let code_bits = if zero_point == 0 { 15 } else { 16 };
    (1 << (31 - code_bits - 7)) - 1
}

/// A convolution with 16-bit activations must sum at most `wide_max_products` products.
fn check_wide_sum(geo: &Conv2dGeometry, act: &ActivationQuant) -> Result<()> {
    let k = geo.in_channels * geo.kernel[0] * geo.kernel[1];
    let most = wide_max_products(act.zero_point);
    if k > most {
        return err(format!(
            "16-bit activations: {k} products per output could overflow the i32 sum (at most \
             {most} with zero point {})",
            act.zero_point
        ));
    }
    Ok(())
}

/// The weight in `isa`'s layout: AMX B tiles [16-channel block][tap][k-step][group][16][4]; the
/// vector families [channel block][k-group][block channels][one word], a word of four bytes or
/// (AVX2 without VNNI) two 16-bit values.
fn pack_weights(geo: &Conv2dGeometry, weights: &[i8], isa: Isa) -> Packing {
    let (co, ci) = (geo.out_channels, geo.in_channels);
    let taps = geo.kernel[0] * geo.kernel[1];
    let wc = word_channels(isa);
    let groups = ci.div_ceil(wc);
    let weight = |o: usize, c: usize, t: usize| weights[(o * ci + c) * taps + t];
    if isa == Isa::Amx {
        let step = crate::amx::k_step_groups(groups);
        let steps = groups.div_ceil(step);
        let blocks = co.div_ceil(AMX_TILE) * 2;
        let tile_bytes = 16 * 4 * step;
        let mut packed = vec![0u8; blocks * taps * steps * tile_bytes];
        for o in 0..co {
            for c in 0..ci {
                for t in 0..taps {
                    // B tile (block, tap, k-step): row g = channel group, 16 channels x 4 bytes.
                    let (g, s) = (c / 4 % step, c / 4 / step);
                    packed[((o / 16 * taps + t) * steps + s) * tile_bytes
                        + g * 64
                        + (o % 16) * 4
                        + c % 4] = weight(o, c, t) as u8;
                }
            }
        }
        return Packing { packed, groups, padded_groups: steps * step, amx_step_groups: step };
    }
    let kgroups = groups * taps;
    let mr = block_channels(isa, geo);
    let mut packed = vec![0u8; co.div_ceil(mr) * kgroups * mr * 4];
    for o in 0..co {
        let (b, m) = (o / mr, o % mr);
        for c in 0..ci {
            for t in 0..taps {
                let word = ((b * kgroups + (c / wc) * taps + t) * mr + m) * 4;
                let w = weight(o, c, t);
                if wc == 2 {
                    packed[word + 2 * (c % 2)..][..2].copy_from_slice(&(w as i16).to_le_bytes());
                } else {
                    packed[word + c % 4] = w as u8;
                }
            }
        }
    }
    Packing { packed, groups, padded_groups: groups, amx_step_groups: 0 }
}

/// Where a layer's tiles read and write.
struct TilePlan {
    tap_bytes: Vec<usize>,
    plane_words: usize,
    panels: Panels,
    tile: usize,
    tiles: usize,
    stores: Vec<(u16, u32)>,
}

/// The tiles of a layer with output `(ho, wo)` on `isa`: the tap offsets in a channel-group
/// plane, and for every vector of every tile the lanes it stores and the output offset of the
/// first. Stride 1 computes flat positions q = y * Wp + x of the padded grid (the lanes with
/// x >= Wo fall on padding and are not stored); other strides gather each output pixel's taps.
fn plan_tiles(geo: &Conv2dGeometry, (ho, wo): (usize, usize), isa: Isa) -> TilePlan {
    let kw = geo.kernel[1];
    let taps = geo.kernel[0] * kw;
    let (hp, wp) = geo.padded();
    let tap_words: Vec<usize> =
        (0..taps).map(|t| (t / kw) * geo.dilation[0] * wp + (t % kw) * geo.dilation[1]).collect();
    let max_tap = tap_words.iter().copied().max().unwrap_or(0);
    let (lanes, tile) = (pixel_lanes(isa), tile_pixels(isa));
    let vectors = tile / lanes;
    let tap_bytes = tap_words.iter().map(|w| 4 * w).collect();
    if geo.stride == [1, 1] {
        let span = ho * wp;
        let tiles = span.div_ceil(tile);
        let stores = (0..tiles * vectors)
            .map(|v| {
                let q0 = v * lanes;
                let mut mask = 0u16;
                let mut first = None;
                for j in 0..lanes {
                    let q = q0 + j;
                    if q < span && q % wp < wo {
                        mask |= 1 << j;
                        first.get_or_insert((q / wp) * wo + q % wp);
                    }
                }
                (mask, first.unwrap_or(0) as u32)
            })
            .collect();
        return TilePlan {
            tap_bytes,
            plane_words: (hp * wp).max(tiles * tile + max_tap),
            panels: Panels::Direct,
            tile,
            tiles,
            stores,
        };
    }
    let pixels = ho * wo;
    let tiles = pixels.div_ceil(tile);
    let pixel_base = (0..pixels)
        .map(|p| ((p / wo) * geo.stride[0] * wp + (p % wo) * geo.stride[1]) as u32)
        .collect();
    let stores = (0..tiles * vectors)
        .map(|v| {
            let p0 = v * lanes;
            let valid = pixels.saturating_sub(p0).min(lanes);
            (((1u32 << valid) - 1) as u16, p0 as u32)
        })
        .collect();
    TilePlan {
        tap_bytes,
        plane_words: hp * wp,
        panels: Panels::Gather { pixel_base },
        tile,
        tiles,
        stores,
    }
}

/// Per-channel weight scales (or one shared) times the activation scale.
pub(crate) fn expand_scales(
    weight_scales: &[f32],
    channels: usize,
    act_scale: f32,
    what: &str,
) -> Result<Vec<f32>> {
    let s: Vec<f32> = match weight_scales.len() {
        1 => vec![weight_scales[0]; channels],
        n if n == channels => weight_scales.to_vec(),
        n => return err(format!("{what} has {n} values, expected 1 or {channels}")),
    };
    if let Some(bad) = s.iter().find(|v| !(v.is_finite() && **v > 0.0)) {
        return err(format!("{what} {bad} is not a positive finite number"));
    }
    Ok(s.iter().map(|w| w * act_scale).collect())
}
