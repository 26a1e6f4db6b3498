//! The AVX-512 VNNI convolution tiles: 8 output channels x 48 pixels per register block,
//! `vpdpbusd` on the blocked input read in place (direct) or on gathered panels.

use crate::conv::{Panels, QConv2d, MR, NV, TILE};
use crate::parallel::SharedMut;

impl QConv2d {
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    pub(crate) unsafe fn tiles_avx512(
        &self,
        blocked: &[u8],
        tiles: std::ops::Range<usize>,
        out: SharedMut,
    ) {
        use crate::avx512::{accumulate, dequantize, store_selected};
        use std::arch::x86_64::*;
        let co = self.geo.out_channels;
        let (ho, wo) = self.out_hw;
        let out_plane = ho * wo;
        let taps = self.tap_bytes.len();
        let kgroups = self.channel_groups * taps;
        let group_bytes = self.plane_words * 4;
        let mut scratch: Vec<u32> = match self.panels {
            Panels::Gather { .. } => vec![0; kgroups * TILE],
            Panels::Direct => Vec::new(),
        };
        let gather_tap_zero = [0usize];
        self.tile_block_order(tiles, co.div_ceil(MR), |tile, block| {
            let (panel, groups, group_stride, tap_list): (*const u8, usize, usize, &[usize]) =
                match &self.panels {
                    Panels::Direct => (
                        blocked.as_ptr().add(tile * TILE * 4),
                        self.channel_groups,
                        group_bytes,
                        &self.tap_bytes,
                    ),
                    Panels::Gather { pixel_base } => {
                        if block == 0 {
                            self.gather_panel(blocked, pixel_base, tile, &mut scratch);
                        }
                        (scratch.as_ptr() as *const u8, kgroups, TILE * 4, &gather_tap_zero)
                    }
                };
            {
                let weights = self.packed.as_ptr().add(block * kgroups * MR * 4);
                let rows: [*const u8; MR] = std::array::from_fn(|m| weights.add(4 * m));
                let acc = accumulate::<MR, NV, true>(
                    groups,
                    group_stride,
                    tap_list,
                    panel,
                    &rows,
                    MR * 4,
                );
                for (m, acc_row) in acc.iter().enumerate() {
                    let o = block * MR + m;
                    if o >= co {
                        break;
                    }
                    let corr = _mm512_set1_epi32(self.corrections[o]);
                    let scale = _mm512_set1_ps(self.scales[o]);
                    let bias = _mm512_set1_ps(self.bias[o]);
                    let dst = out.0.add(o * out_plane);
                    for (v, &a) in acc_row.iter().enumerate() {
                        let (mask, off) = self.stores[tile * NV + v];
                        if mask != 0 {
                            let y = dequantize(a, corr, scale, bias);
                            let y =
                                if self.relu { _mm512_max_ps(y, _mm512_setzero_ps()) } else { y };
                            store_selected(dst.add(off as usize), mask, y);
                        }
                    }
                }
            }
        });
    }
}
