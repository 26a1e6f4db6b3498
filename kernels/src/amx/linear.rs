//! The AMX-INT8 matrix-product panels: 32 rows x 32 columns per block of 2 x 2 tiles.

use crate::linear::{QLinear, AMX_BLOCK};
use crate::parallel::{Shared, SharedMut};

impl QLinear {
    /// One panel of 32 columns over a run of 32-row blocks: A = 16 rows x 64 bytes of the
    /// quantized activations (row stride kp), B = one packed 1 KB weight tile per k-step.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bw")]
    #[allow(clippy::too_many_arguments)]
    pub(crate) unsafe fn panel_amx(
        &self,
        rows: &[u8],
        m: usize,
        panel: usize,
        blocks: std::ops::Range<usize>,
        residual: Shared,
        out: SharedMut,
    ) {
        use crate::amx::{Accumulators, Tiles, ROW_BYTES, TILE_ROWS};
        use crate::avx512::dequantize;
        use std::arch::x86_64::*;
        if blocks.is_empty() {
            return;
        }
        let ksteps = self.kp / ROW_BYTES;
        let b_tile = TILE_ROWS * ROW_BYTES;
        let b_block =
            [panel * 2, panel * 2 + 1].map(|b| self.packed.as_ptr().add(b * ksteps * b_tile));
        let col0 = panel * AMX_BLOCK;
        let mut corr = [_mm512_setzero_si512(); 2];
        let mut scale = [_mm512_setzero_ps(); 2];
        let mut bias = [_mm512_setzero_ps(); 2];
        let mut masks = [0u16; 2];
        for j in 0..2 {
            let c = col0 + 16 * j;
            corr[j] = _mm512_loadu_si512(self.corrections.as_ptr().add(c) as *const _);
            scale[j] = _mm512_loadu_ps(self.scales.as_ptr().add(c));
            bias[j] = _mm512_loadu_ps(self.bias.as_ptr().add(c));
            masks[j] = ((1u32 << self.n.saturating_sub(c).min(16)) - 1) as u16;
        }
        let mut acc = Accumulators::new();
        let amx = Tiles::configure(TILE_ROWS);
        for block in blocks {
            let m0 = block * AMX_BLOCK;
            amx.zero();
            for s in 0..ksteps {
                let a0 = rows.as_ptr().add(m0 * self.kp + s * ROW_BYTES);
                let a = [a0, a0.add(TILE_ROWS * self.kp)];
                amx.step_unsigned_a(
                    a,
                    self.kp,
                    [b_block[0].add(s * b_tile), b_block[1].add(s * b_tile)],
                    ROW_BYTES,
                );
            }
            amx.store(&mut acc);
            for i in 0..2 {
                for r in 0..TILE_ROWS {
                    let row = m0 + i * TILE_ROWS + r;
                    if row >= m {
                        break;
                    }
                    let dst = out.0.add(row * self.n + col0);
                    for j in 0..2 {
                        if masks[j] != 0 {
                            let a = _mm512_loadu_si512(acc.row(i, j, r) as *const _);
                            let y = dequantize(a, corr[j], scale[j], bias[j]);
                            let y = if self.gelu { crate::gelu::gelu16(y) } else { y };
                            let y = match residual.ptr() {
                                r if r.is_null() => y,
                                r => _mm512_add_ps(
                                    y,
                                    _mm512_maskz_loadu_ps(
                                        masks[j],
                                        r.add(row * self.n + col0 + 16 * j),
                                    ),
                                ),
                            };
                            _mm512_mask_storeu_ps(dst.add(16 * j), masks[j], y);
                        }
                    }
                }
            }
        }
        drop(amx);
    }
}
