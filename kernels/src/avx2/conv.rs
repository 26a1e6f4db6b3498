//! The AVX2 convolution tiles: bytes and `vpdpbusd` with AVX-VNNI (8 channels x 24 pixels in
//! halves of 4 rows), 16-bit words and `vpmaddwd` without (6 channels x 16 pixels; for 8-32
//! channels 8 in halves of 4, see `avx2_narrow`), and for weights within +-32 without VNNI the
//! VNNI path's bytes with paired `vpmaddubsw` (`AVX2_BYTE_STEP_MAX_WEIGHT`).

use crate::conv::{
    avx2_narrow, Panels, QConv2d, AVX2_NARROW_BLOCK, AVX2_NARROW_ROWS, AVX2_VNNI_ROWS,
    AVX2_WORDS_BLOCK, AVX2_WORDS_NV, MR, NV, TILE_RUN,
};
use crate::parallel::SharedMut;

/// The dot step of a tile loop: `vpdpbusd` on bytes, `vpmaddwd` on 16-bit words, or paired
/// `vpmaddubsw` on bytes (weights within +-32).
const STEP_VNNI: u8 = 0;
const STEP_WORDS: u8 = 1;
const STEP_BYTE_PAIRS: u8 = 2;

/// Rows of a register block of the byte-pair step: 2 channels x 3 vectors of 8 pixels (6
/// accumulators, the two k-groups' 6 panel vectors, the broadcasts and ones in 16 registers).
const BYTE_PAIR_ROWS: usize = 2;

/// Weight bytes per reduction chunk of the words path with several taps: a fifth of a 32 KiB
/// L1, so that the chunk's weights and its panel lines (re-read by every tap) both stay there
/// across the run's tiles. 2-8 KiB measured alike on Zen 3 (1.2-1.45x over one chunk for 3x3
/// layers of 128-1024 channels); 1x1 layers gain nothing and are left whole.
const L1_WEIGHT_BYTES: usize = 6144;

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
        self.tiles_avx2::<AVX2_VNNI_ROWS, MR, NV, STEP_VNNI>(blocked, tiles, out)
    }

    /// The AVX2 tiles on AVX-VNNI's byte layout with paired `vpmaddubsw`, for weights within
    /// +-32; built without `avxvnni` on purpose.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    pub(crate) unsafe fn tiles_avx2_byte_step(
        &self,
        blocked: &[u8],
        tiles: std::ops::Range<usize>,
        out: SharedMut,
    ) {
        self.tiles_avx2::<BYTE_PAIR_ROWS, MR, NV, STEP_BYTE_PAIRS>(blocked, tiles, out)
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
        if avx2_narrow(&self.geo) {
            self.tiles_avx2::<AVX2_NARROW_ROWS, AVX2_NARROW_BLOCK, AVX2_WORDS_NV, STEP_WORDS>(
                blocked, tiles, out,
            )
        } else {
            self.tiles_avx2::<AVX2_WORDS_BLOCK, AVX2_WORDS_BLOCK, AVX2_WORDS_NV, STEP_WORDS>(
                blocked, tiles, out,
            )
        }
    }

    /// As `tiles_avx512` with 8-lane vectors: tiles of NVEC vectors, each packed block of BLOCK
    /// channels in parts of ROWS rows.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn tiles_avx2<
        const ROWS: usize,
        const BLOCK: usize,
        const NVEC: usize,
        const STEP: u8,
    >(
        &self,
        blocked: &[u8],
        tiles: std::ops::Range<usize>,
        out: SharedMut,
    ) {
        use crate::avx2::{
            accumulate, accumulate_byte_pairs_onto, accumulate_words_onto, dequantize,
            store_selected,
        };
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
        // Deep reductions in chunks of channel groups whose weights fit in L1 (words path,
        // panels in place; one partial sum per tile of the run and part of the block).
        let parts = BLOCK / ROWS;
        let chunk_groups = match self.panels {
            Panels::Direct if STEP != STEP_VNNI && taps > 1 => {
                (L1_WEIGHT_BYTES / (taps * BLOCK * 4)).clamp(1, self.channel_groups)
            }
            _ => self.channel_groups,
        };
        let chunks = self.channel_groups.div_ceil(chunk_groups);
        let zero = [[_mm256_setzero_si256(); NVEC]; ROWS];
        let mut partial = vec![zero; if chunks > 1 { TILE_RUN * parts } else { 0 }];
        // The byte-pair step walks the k-groups as panel byte offsets, in the packed weights'
        // order (channel group, then tap): made once, for panels in place or gathered.
        let kgroup_offsets: Vec<usize> = match (STEP, &self.panels) {
            (STEP_BYTE_PAIRS, Panels::Direct) => (0..self.channel_groups)
                .flat_map(|g| self.tap_bytes.iter().map(move |&t| g * group_bytes + t))
                .collect(),
            (STEP_BYTE_PAIRS, Panels::Gather { .. }) => {
                (0..kgroups).map(|i| i * self.tile * 4).collect()
            }
            _ => Vec::new(),
        };
        self.tile_block_chunk_order(
            tiles,
            co.div_ceil(BLOCK),
            chunks,
            |tile, slot, block, chunk| {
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
                            (
                                scratch.as_ptr() as *const u8,
                                kgroups,
                                self.tile * 4,
                                &gather_tap_zero,
                            )
                        }
                    };
                // This chunk's channel groups (all of them when there is one chunk).
                let first = chunk * chunk_groups;
                let groups = if chunks > 1 { chunk_groups.min(groups - first) } else { groups };
                let panel = panel.add(first * group_stride);
                let weights =
                    self.packed.as_ptr().add((block * kgroups + first * taps) * BLOCK * 4);
                for part in 0..parts {
                    let o0 = block * BLOCK + part * ROWS;
                    if o0 >= co {
                        break;
                    }
                    let rows: [*const u8; ROWS] =
                        std::array::from_fn(|m| weights.add(4 * (part * ROWS + m)));
                    let start = if chunk == 0 { zero } else { partial[slot * parts + part] };
                    let acc = if STEP == STEP_BYTE_PAIRS {
                        accumulate_byte_pairs_onto::<ROWS, NVEC, true>(
                            start,
                            &kgroup_offsets[..groups * tap_list.len()],
                            panel,
                            &rows,
                            BLOCK * 4,
                        )
                    } else if STEP == STEP_VNNI {
                        accumulate::<ROWS, NVEC, true, true>(
                            groups,
                            group_stride,
                            tap_list,
                            panel,
                            &rows,
                            BLOCK * 4,
                        )
                    } else {
                        accumulate_words_onto::<ROWS, NVEC, false>(
                            start,
                            groups,
                            group_stride,
                            tap_list,
                            panel,
                            &rows,
                            BLOCK * 4,
                        )
                    };
                    if chunk + 1 < chunks {
                        partial[slot * parts + part] = acc;
                        continue;
                    }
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
            },
        );
    }
}
