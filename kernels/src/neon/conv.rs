//! The NEON convolution tiles: 8 channels x 12 pixels on signed codes, by `sdot` (`neon-dotprod`)
//! or widening multiplies (`neon`), tiles in groups of 4 per block of weights.

use std::arch::aarch64::*;

use crate::conv::{Panels, QConv2d, MR, NEON_TILE_GROUP, NV};
use crate::neon::{
    conv_accumulate, conv_accumulate_planes, dequantize, relu, store_selected, FullBlock, KGroups,
    Products, Sdot, Widening,
};
use crate::parallel::SharedMut;

impl QConv2d {
    /// A group of tiles at a time: every block of output channels runs over the whole group
    /// before the next block, so its weights stay in L1 across the group.
    #[target_feature(enable = "neon,dotprod")]
    pub(crate) unsafe fn tiles_neon_dotprod(
        &self,
        blocked: &[u8],
        tiles: std::ops::Range<usize>,
        out: SharedMut,
    ) {
        self.tiles_neon::<Sdot>(blocked, tiles, out)
    }

    /// The same tiles without FEAT_DotProd.
    #[target_feature(enable = "neon")]
    pub(crate) unsafe fn tiles_neon_widening(
        &self,
        blocked: &[u8],
        tiles: std::ops::Range<usize>,
        out: SharedMut,
    ) {
        if self.six_bit_weights {
            self.tiles_neon::<Widening<4>>(blocked, tiles, out)
        } else if self.pairs_fit_i16 {
            self.tiles_neon::<Widening<2>>(blocked, tiles, out)
        } else {
            self.tiles_neon::<Widening<1>>(blocked, tiles, out)
        }
    }

    #[inline(always)]
    unsafe fn tiles_neon<P: Products>(
        &self,
        blocked: &[u8],
        tiles: std::ops::Range<usize>,
        out: SharedMut,
    ) {
        let co = self.geo.out_channels;
        let (ho, wo) = self.out_hw;
        let out_plane = ho * wo;
        let kgroups = self.channel_groups * self.tap_bytes.len();
        let panel_words = kgroups * self.tile;
        // 16-bit codes come in two byte planes (`byte_planes`), each read as an 8-bit input.
        let planes = self.byte_planes();
        let plane_bytes = blocked.len() / planes;
        let mut scratch: Vec<u32> = match self.panels {
            Panels::Gather { .. } => vec![0; planes * NEON_TILE_GROUP * panel_words],
            Panels::Direct => Vec::new(),
        };
        let gathered = NEON_TILE_GROUP * panel_words;
        // The products walk every k-group in one loop (`sdot` as the taps of a single group,
        // so that its tight inner loop runs over all of them, not per channel group: 1x1 layers
        // had one tap per group; the widening products in pairs).
        let offsets = &self.kgroup_bytes[..];
        let (corrections, scales, biases) =
            (&self.corrections[..co], &self.scales[..co], &self.bias[..co]);
        let mut start = tiles.start;
        while start < tiles.end {
            let group = start..(start + NEON_TILE_GROUP).min(tiles.end);
            start = group.end;
            if let Panels::Gather { pixel_base } = &self.panels {
                for plane in 0..planes {
                    let source = &blocked[plane * plane_bytes..][..plane_bytes];
                    for (i, tile) in group.clone().enumerate() {
                        self.gather_panel(
                            source,
                            pixel_base,
                            tile,
                            &mut scratch[plane * gathered + i * panel_words..][..panel_words],
                        );
                    }
                }
            }
            for block in 0..co.div_ceil(MR) {
                let weights = self.packed.as_ptr().add(block * kgroups * MR * 4);
                for (i, tile) in group.clone().enumerate() {
                    // (the panel in plane 0, plane 1 that far on)
                    let (panel, next_plane) = match &self.panels {
                        Panels::Direct => (blocked.as_ptr().add(tile * self.tile * 4), plane_bytes),
                        Panels::Gather { .. } => {
                            (scratch.as_ptr().add(i * panel_words) as *const u8, 4 * gathered)
                        }
                    };
                    let channels = (co - block * MR).min(MR);
                    let kg =
                        KGroups { groups: 1, group_stride: 0, taps: offsets, offsets, channels };
                    let acc = if planes == 2 {
                        let both = [panel, panel.add(next_plane)];
                        conv_accumulate_planes::<P>(&kg, both, weights)
                    } else {
                        conv_accumulate::<P>(&kg, panel, weights)
                    };
                    // Sliced once per tile: the loops below then carry no bounds checks.
                    let stores = &self.stores[tile * NV..][..NV];
                    if channels == MR && stores.iter().all(|&(mask, _)| mask == 0xf) {
                        let first = block * MR;
                        let offsets = std::array::from_fn(|v| stores[v].1 as usize);
                        let epilogue = FullBlock {
                            corrections: corrections[first..][..MR].try_into().unwrap(),
                            scales: scales[first..][..MR].try_into().unwrap(),
                            biases: biases[first..][..MR].try_into().unwrap(),
                        };
                        let dst = out.0.add(first * out_plane);
                        if self.relu {
                            epilogue.store::<true>(&acc, dst, out_plane, offsets);
                        } else {
                            epilogue.store::<false>(&acc, dst, out_plane, offsets);
                        }
                        continue;
                    }
                    for (m, acc_row) in acc.iter().enumerate() {
                        let o = block * MR + m;
                        if o >= co {
                            break;
                        }
                        let corr = vdupq_n_s32(corrections[o]);
                        let scale = vdupq_n_f32(scales[o]);
                        let bias = vdupq_n_f32(biases[o]);
                        let dst = out.0.add(o * out_plane);
                        for (&a, &(mask, off)) in acc_row.iter().zip(stores) {
                            if mask != 0 {
                                let y = dequantize(a, corr, scale, bias);
                                let y = if self.relu { relu(y) } else { y };
                                store_selected(dst.add(off as usize), mask, y);
                            }
                        }
                    }
                }
            }
        }
    }
}
