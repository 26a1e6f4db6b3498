//! The AVX-512 VNNI matrix-product panels: 6 rows x 64 columns, GELU and the residual in the
//! epilogue.

use crate::linear::{QLinear, MR, NR, NV};
use crate::parallel::{Shared, SharedMut};

impl QLinear {
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    #[allow(clippy::too_many_arguments)]
    pub(crate) unsafe fn panel_avx512(
        &self,
        rows: &[u8],
        m: usize,
        panel: usize,
        blocks: std::ops::Range<usize>,
        residual: Shared,
        out: SharedMut,
    ) {
        use crate::avx512::{accumulate, dequantize};
        use std::arch::x86_64::*;
        let kgroups = self.kp / 4;
        let weights = self.packed.as_ptr().add(panel * kgroups * NR * 4);
        let col0 = panel * NR;
        let mut corr = [_mm512_setzero_si512(); NV];
        let mut scale = [_mm512_setzero_ps(); NV];
        let mut bias = [_mm512_setzero_ps(); NV];
        let mut masks = [0u16; NV];
        for v in 0..NV {
            let c = col0 + 16 * v;
            corr[v] = _mm512_loadu_si512(self.corrections.as_ptr().add(c) as *const _);
            scale[v] = _mm512_loadu_ps(self.scales.as_ptr().add(c));
            bias[v] = _mm512_loadu_ps(self.bias.as_ptr().add(c));
            let valid = self.n.saturating_sub(c).min(16);
            masks[v] = ((1u32 << valid) - 1) as u16;
        }
        for block in blocks {
            let m0 = block * MR;
            let valid_rows = (m - m0).min(MR);
            // Rows past the end re-read the last row; their results are not stored.
            let row_ptrs: [*const u8; MR] =
                std::array::from_fn(|r| rows.as_ptr().add((m0 + r.min(valid_rows - 1)) * self.kp));
            let acc = accumulate::<MR, NV, false>(kgroups, NR * 4, &[0], weights, &row_ptrs, 4);
            for (row, acc_row) in acc.iter().enumerate().take(valid_rows) {
                let dst = out.0.add((m0 + row) * self.n + col0);
                for v in 0..NV {
                    if masks[v] != 0 {
                        let y = dequantize(acc_row[v], corr[v], scale[v], bias[v]);
                        let y = if self.gelu { crate::gelu::gelu16(y) } else { y };
                        let y = match residual.ptr() {
                            r if r.is_null() => y,
                            r => _mm512_add_ps(
                                y,
                                _mm512_maskz_loadu_ps(
                                    masks[v],
                                    r.add((m0 + row) * self.n + col0 + 16 * v),
                                ),
                            ),
                        };
                        _mm512_mask_storeu_ps(dst.add(16 * v), masks[v], y);
                    }
                }
            }
        }
    }
}
