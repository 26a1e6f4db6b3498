//! The f16 tiles of the float convolution (`float_conv`, f16 plans on cores with FEAT_FP16):
//! 8 output channels x up to 3 vectors of 8 pixels, 24 accumulators of 8 halves. Each (input
//! channel, tap) step is 3 input loads, one load of the 8 channels' weights and 24 `fmla` by
//! element: 192 multiply-adds in 28 instructions, where tract's f16 path first gathers an
//! im2col panel (on the tiny model 36 M of the f16 frame's 172 M instructions).
//!
//! Rust 1.96 has no stable f16 vector type, so the registers travel as `uint16x8_t` and the
//! half arithmetic is `asm!` (pure, no memory: the compiler allocates and schedules it as an
//! intrinsic). `fmla` by element takes its element register from v0-v15 (`vreg_low16`).
//! Each tile sums one chunk of input channels (at most 16 x taps products) in f16 from zero and
//! adds that to the f32 bias or partial sum, so no f16 sum runs longer than one chunk.

use std::arch::aarch64::*;
use std::arch::asm;

use crate::float_conv::CO_BLOCK_F16;

/// Pixels per vector: 8 halves.
pub(crate) const LANES_F16: usize = 8;

/// One tile call: as `float_conv::Tile`, on the f16 band and weights.
pub(crate) struct TileF16<'a> {
    /// The band at (chunk channel 0, band row of the output row's first tap, column).
    pub band: *const u16,
    pub channel_stride: usize,
    /// Offsets of the taps in the band, in halves.
    pub taps: &'a [usize],
    pub channels: usize,
    /// [channel][tap][CO_BLOCK_F16] for this chunk and channel block.
    pub weights: *const u16,
    pub out: *mut f32,
    pub out_plane: usize,
    pub valid_channels: usize,
    pub valid_pixels: usize,
    /// The first chunk: start from the bias (else from the partial sums in `out`).
    pub bias: Option<&'a [f32; CO_BLOCK_F16]>,
    pub relu: bool,
}

/// `src` as f16 bits into `dst` (the same length), 8 values per `fcvtn` pair; values past
/// f16's range become infinities, as tract's cast does.
#[target_feature(enable = "neon")]
pub(crate) unsafe fn narrow_to_f16(src: &[f32], dst: &mut [u16]) {
    debug_assert_eq!(src.len(), dst.len());
    let n = src.len().min(dst.len());
    let eight = |a: float32x4_t, b: float32x4_t| -> uint16x8_t {
        let h: uint16x8_t;
        asm!(
            "fcvtn {h:v}.4h, {a:v}.4s",
            "fcvtn2 {h:v}.8h, {b:v}.4s",
            h = out(vreg) h,
            a = in(vreg) a,
            b = in(vreg) b,
            options(pure, nomem, nostack, preserves_flags)
        );
        h
    };
    let mut i = 0;
    while i + LANES_F16 <= n {
        let p = src.as_ptr().add(i);
        vst1q_u16(dst.as_mut_ptr().add(i), eight(vld1q_f32(p), vld1q_f32(p.add(4))));
        i += LANES_F16;
    }
    if i < n {
        let mut tail = [0f32; LANES_F16];
        tail[..n - i].copy_from_slice(&src[i..n]);
        let mut out = [0u16; LANES_F16];
        vst1q_u16(
            out.as_mut_ptr(),
            eight(vld1q_f32(tail.as_ptr()), vld1q_f32(tail.as_ptr().add(4))),
        );
        dst[i..n].copy_from_slice(&out[..n - i]);
    }
}

/// The low and high 4 halves of `h` as f32.
#[inline(always)]
unsafe fn widen(h: uint16x8_t) -> (float32x4_t, float32x4_t) {
    let (lo, hi): (float32x4_t, float32x4_t);
    asm!(
        "fcvtl {lo:v}.4s, {h:v}.4h",
        "fcvtl2 {hi:v}.4s, {h:v}.8h",
        lo = out(vreg) lo,
        hi = out(vreg) hi,
        h = in(vreg) h,
        options(pure, nomem, nostack, preserves_flags)
    );
    (lo, hi)
}

/// acc[o] += x * w[o] for the 8 channels o (f16 lanes).
#[inline(always)]
unsafe fn fmla_8(acc: &mut [uint16x8_t; CO_BLOCK_F16], x: uint16x8_t, w: uint16x8_t) {
    asm!(
        "fmla {a0:v}.8h, {x:v}.8h, {w:v}.h[0]",
        "fmla {a1:v}.8h, {x:v}.8h, {w:v}.h[1]",
        "fmla {a2:v}.8h, {x:v}.8h, {w:v}.h[2]",
        "fmla {a3:v}.8h, {x:v}.8h, {w:v}.h[3]",
        "fmla {a4:v}.8h, {x:v}.8h, {w:v}.h[4]",
        "fmla {a5:v}.8h, {x:v}.8h, {w:v}.h[5]",
        "fmla {a6:v}.8h, {x:v}.8h, {w:v}.h[6]",
        "fmla {a7:v}.8h, {x:v}.8h, {w:v}.h[7]",
        a0 = inout(vreg) acc[0],
        a1 = inout(vreg) acc[1],
        a2 = inout(vreg) acc[2],
        a3 = inout(vreg) acc[3],
        a4 = inout(vreg) acc[4],
        a5 = inout(vreg) acc[5],
        a6 = inout(vreg) acc[6],
        a7 = inout(vreg) acc[7],
        x = in(vreg) x,
        w = in(vreg_low16) w,
        options(pure, nomem, nostack, preserves_flags)
    );
}

/// One tile of NV vectors (1-3).
#[target_feature(enable = "neon,fp16")]
pub(crate) unsafe fn tile_f16<const NV: usize>(t: &TileF16<'_>) {
    // f16 zeros are zero bits.
    let mut acc = [[vdupq_n_u16(0); CO_BLOCK_F16]; NV];
    let taps = t.taps.len();
    for c in 0..t.channels {
        let base = t.band.add(c * t.channel_stride);
        let w = t.weights.add(c * taps * CO_BLOCK_F16);
        for (k, &tap) in t.taps.iter().enumerate() {
            let wv = vld1q_u16(w.add(k * CO_BLOCK_F16));
            let row = base.add(tap);
            for (v, a) in acc.iter_mut().enumerate() {
                fmla_8(a, vld1q_u16(row.add(v * LANES_F16)), wv);
            }
        }
    }
    let zero = vdupq_n_f32(0.0);
    for o in 0..t.valid_channels {
        let dst = t.out.add(o * t.out_plane);
        for (v, a) in acc.iter().enumerate() {
            let first = v * LANES_F16;
            if first >= t.valid_pixels {
                break;
            }
            let (lo, hi) = widen(a[o]);
            let n = (t.valid_pixels - first).min(LANES_F16);
            let p = dst.add(first);
            // The start: the bias, or the partial sum of the chunks before (only the valid
            // pixels are read).
            let mut start = [0f32; LANES_F16];
            match t.bias {
                Some(b) => start = [b[o]; LANES_F16],
                None => std::ptr::copy_nonoverlapping(p, start.as_mut_ptr(), n),
            }
            let mut y0 = vaddq_f32(lo, vld1q_f32(start.as_ptr()));
            let mut y1 = vaddq_f32(hi, vld1q_f32(start.as_ptr().add(4)));
            if t.relu {
                y0 = vmaxq_f32(y0, zero);
                y1 = vmaxq_f32(y1, zero);
            }
            if n == LANES_F16 {
                vst1q_f32(p, y0);
                vst1q_f32(p.add(4), y1);
            } else {
                let mut y = [0f32; LANES_F16];
                vst1q_f32(y.as_mut_ptr(), y0);
                vst1q_f32(y.as_mut_ptr().add(4), y1);
                std::ptr::copy_nonoverlapping(y.as_ptr(), p, n);
            }
        }
    }
}
