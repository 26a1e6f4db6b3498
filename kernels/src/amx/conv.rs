//! The AMX-INT8 convolution tiles: 32 pixels x 32 channels per block, `tdpbusd` on 16 x 64
//! byte tiles of the pixel-major blocked input, transposed in the AVX-512 epilogue.

use crate::aligned::Aligned64;
use crate::conv::{Panels, QConv2d, AMX_TILE};
use crate::parallel::SharedMut;

impl QConv2d {
    /// 32 pixels x 32 channels at a time: A = 16 pixels x (k-step groups x 4 bytes) of the
    /// blocked input, read in place in the direct path (one contiguous tile per tap), B = the
    /// packed weights of 16 channels. C comes out pixel-major and is transposed in the epilogue.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bw")]
    pub(crate) unsafe fn tiles_amx(
        &self,
        blocked: &[u8],
        tiles: std::ops::Range<usize>,
        out: SharedMut,
    ) {
        use crate::amx::{Accumulators, Tiles};
        use crate::avx512::{dequantize, store_selected, transpose16};
        use std::arch::x86_64::*;
        if tiles.is_empty() {
            return;
        }
        let co = self.geo.out_channels;
        let (ho, wo) = self.out_hw;
        let out_plane = ho * wo;
        let taps = self.tap_bytes.len();
        let kc = self.amx_step_groups;
        let steps = self.padded_groups / kc;
        let pixel_bytes = 4 * kc;
        let b_tile = 16 * pixel_bytes;
        let step_bytes = self.plane_words * pixel_bytes;
        let tap_offsets: Vec<usize> = self.tap_bytes.iter().map(|b| b / 4 * pixel_bytes).collect();
        let mut scratch = match self.panels {
            Panels::Gather { .. } => Aligned64::filled(taps * steps * AMX_TILE * pixel_bytes, 0),
            Panels::Direct => Aligned64::default(),
        };
        let mut acc = Accumulators::new();
        let amx = Tiles::configure(kc);
        self.tile_block_order(tiles, co.div_ceil(AMX_TILE), |tile, pair| {
            if let (Panels::Gather { pixel_base }, 0) = (&self.panels, pair) {
                // [tap][k-step][32 pixels][pixel_bytes]; pixels past the end repeat the last one.
                let last = pixel_base.len() - 1;
                for p in 0..AMX_TILE {
                    let base = pixel_base[(tile * AMX_TILE + p).min(last)] as usize * pixel_bytes;
                    #[allow(clippy::needless_range_loop)] // `t` also places the tap in the tile
                    for t in 0..taps {
                        for s in 0..steps {
                            let src = base + s * step_bytes + tap_offsets[t];
                            let dst = ((t * steps + s) * AMX_TILE + p) * pixel_bytes;
                            if pixel_bytes == 64 {
                                // One line: a single load and store rather than a memcpy call.
                                let line =
                                    _mm512_loadu_si512(blocked[src..src + 64].as_ptr() as *const _);
                                _mm512_storeu_si512(
                                    scratch[dst..dst + 64].as_mut_ptr() as *mut _,
                                    line,
                                );
                            } else {
                                scratch[dst..dst + pixel_bytes]
                                    .copy_from_slice(&blocked[src..src + pixel_bytes]);
                            }
                        }
                    }
                }
            }
            // A operand of (tap, k-step): its first pixel's address (rows pixel_bytes apart).
            let a_at = |t: usize, s: usize| -> *const u8 {
                match self.panels {
                    Panels::Direct => blocked
                        .as_ptr()
                        .add(tile * AMX_TILE * pixel_bytes + s * step_bytes + tap_offsets[t]),
                    Panels::Gather { .. } => {
                        scratch.as_ptr().add((t * steps + s) * AMX_TILE * pixel_bytes)
                    }
                }
            };
            {
                amx.zero();
                let b_block = [pair * 2, pair * 2 + 1]
                    .map(|b| self.packed.as_ptr().add(b * taps * steps * b_tile));
                for t in 0..taps {
                    for s in 0..steps {
                        let a0 = a_at(t, s);
                        let b_off = (t * steps + s) * b_tile;
                        amx.step_unsigned_a(
                            [a0, a0.add(16 * pixel_bytes)],
                            pixel_bytes,
                            [b_block[0].add(b_off), b_block[1].add(b_off)],
                            64,
                        );
                    }
                }
                amx.store(&mut acc);
                for j in 0..2 {
                    let o0 = (pair * 2 + j) * 16;
                    if o0 >= co {
                        break;
                    }
                    let corr = _mm512_loadu_si512(self.corrections.as_ptr().add(o0) as *const _);
                    let scale = _mm512_loadu_ps(self.scales.as_ptr().add(o0));
                    let bias = _mm512_loadu_ps(self.bias.as_ptr().add(o0));
                    for i in 0..2 {
                        let (mask, off) = self.stores[tile * 2 + i];
                        if mask == 0 {
                            continue;
                        }
                        // Row r: pixel r of block i, lanes = 16 channels; transposed to rows of
                        // one channel's 16 pixels.
                        let mut rows = [_mm512_setzero_ps(); 16];
                        for (r, row) in rows.iter_mut().enumerate() {
                            let y = dequantize(
                                _mm512_loadu_si512(acc.row(i, j, r) as *const _),
                                corr,
                                scale,
                                bias,
                            );
                            *row =
                                if self.relu { _mm512_max_ps(y, _mm512_setzero_ps()) } else { y };
                        }
                        transpose16(&mut rows);
                        for (c, row) in rows.iter().enumerate().take(co - o0) {
                            store_selected(
                                out.0.add((o0 + c) * out_plane + off as usize),
                                mask,
                                *row,
                            );
                        }
                    }
                }
            }
        });
        drop(amx);
    }
}
