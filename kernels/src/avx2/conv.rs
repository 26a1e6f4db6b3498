//! The AVX2 convolution tiles: bytes and `vpdpbusd` with AVX-VNNI (8 channels x 24 pixels in
//! halves of 4 rows), 16-bit words and `vpmaddwd` without (6 channels x 16 pixels).

use crate::conv::{Panels, QConv2d, AVX2_VNNI_ROWS, AVX2_WORDS_BLOCK, AVX2_WORDS_NV, MR, NV};
use crate::parallel::SharedMut;

impl QConv2d {
    /// The AVX2 tiles with `vpdpbusd` (AVX-VNNI).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma,avxvnni")]
    pub(crate) unsafe fn tiles_avx2_vnni(
        &self,
        blocked: &[u8],
        tiles: std::ops::Range<usize>,
        out: SharedMut,
    ) {
        self.tiles_avx2::<AVX2_VNNI_ROWS, MR, NV, true>(blocked, tiles, out)
    }

    /// The AVX2 tiles on 16-bit words (`vpmaddwd`); built without `avxvnni` on purpose.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    pub(crate) unsafe fn tiles_avx2_emulated(
        &self,
        blocked: &[u8],
        tiles: std::ops::Range<usize>,
        out: SharedMut,
    ) {
        self.tiles_avx2::<AVX2_WORDS_BLOCK, AVX2_WORDS_BLOCK, AVX2_WORDS_NV, false>(
            blocked, tiles, out,
        )
    }

    /// As `tiles_avx512` with 8-lane vectors: tiles of NVEC vectors, each packed block of BLOCK
    /// channels in parts of ROWS rows.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn tiles_avx2<
        const ROWS: usize,
        const BLOCK: usize,
        const NVEC: usize,
        const VNNI: bool,
    >(
        &self,
        blocked: &[u8],
        tiles: std::ops::Range<usize>,
        out: SharedMut,
    ) {
        use crate::avx2::{accumulate, accumulate_words, dequantize, store_selected};
        use std::arch::x86_64::*;
        let co = self.geo.out_channels;
        let (ho, wo) = self.out_hw;
        let out_plane = ho * wo;
        let taps = self.tap_bytes.len();
        let kgroups = self.channel_groups * taps;
        let group_bytes = self.plane_words * 4;
        let mut scratch: Vec<u32> = match self.panels {
            Panels::Gather { .. } => vec![0; kgroups * self.tile],
            Panels::Direct => Vec::new(),
        };
        let gather_tap_zero = [0usize];
        self.tile_block_order(tiles, co.div_ceil(BLOCK), |tile, block| {
            let (panel, groups, group_stride, tap_list): (*const u8, usize, usize, &[usize]) =
                match &self.panels {
                    Panels::Direct => (
                        blocked.as_ptr().add(tile * self.tile * 4),
                        self.channel_groups,
                        group_bytes,
                        &self.tap_bytes,
                    ),
                    Panels::Gather { pixel_base } => {
                        if block == 0 {
                            self.gather_panel(blocked, pixel_base, tile, &mut scratch);
                        }
                        (scratch.as_ptr() as *const u8, kgroups, self.tile * 4, &gather_tap_zero)
                    }
                };
            {
                let weights = self.packed.as_ptr().add(block * kgroups * BLOCK * 4);
                for part in 0..BLOCK / ROWS {
                    let o0 = block * BLOCK + part * ROWS;
                    if o0 >= co {
                        break;
                    }
                    let rows: [*const u8; ROWS] =
                        std::array::from_fn(|m| weights.add(4 * (part * ROWS + m)));
                    let acc = if VNNI {
                        accumulate::<ROWS, NVEC, true, true>(
                            groups,
                            group_stride,
                            tap_list,
                            panel,
                            &rows,
                            BLOCK * 4,
                        )
                    } else {
                        accumulate_words::<ROWS, NVEC, false>(
                            groups,
                            group_stride,
                            tap_list,
                            panel,
                            &rows,
                            BLOCK * 4,
                        )
                    };
                    for (m, acc_row) in acc.iter().enumerate() {
                        let o = o0 + m;
                        if o >= co {
                            break;
                        }
                        let corr = _mm256_set1_epi32(self.corrections[o]);
                        let scale = _mm256_set1_ps(self.scales[o]);
                        let bias = _mm256_set1_ps(self.bias[o]);
                        let dst = out.0.add(o * out_plane);
                        for (v, &a) in acc_row.iter().enumerate() {
                            let (mask, off) = self.stores[tile * NVEC + v];
                            if mask != 0 {
                                let y = dequantize(a, corr, scale, bias);
                                let y = if self.relu {
                                    _mm256_max_ps(y, _mm256_setzero_ps())
                                } else {
                                    y
                                };
                                store_selected(dst.add(off as usize), mask, y);
                            }
                        }
                    }
                }
            }
        });
    }
}
