//! The NEON matrix-product panels: 4 rows x 16 columns, by `sdot` (`neon-dotprod`) or widening
//! multiplies (`neon`).

use std::arch::aarch64::*;

use crate::linear::QLinear;
use crate::neon::{
    dequantize, store_selected, Products, Sdot, Widening, LANES, LINEAR_MR, LINEAR_NR, LINEAR_NV,
};
use crate::parallel::SharedMut;

impl QLinear {
    /// One panel of 16 columns over a run of 4-row blocks; the panel's weights (K x 16 bytes)
    /// stay in cache across the blocks.
    #[target_feature(enable = "neon,dotprod")]
    pub(crate) unsafe fn panel_neon_dotprod(
        &self,
        rows: &[u8],
        m: usize,
        panel: usize,
        blocks: std::ops::Range<usize>,
        out: SharedMut,
    ) {
        self.panel_neon::<Sdot>(rows, m, panel, blocks, out)
    }

    /// The same panel without FEAT_DotProd.
    #[target_feature(enable = "neon")]
    pub(crate) unsafe fn panel_neon_widening(
        &self,
        rows: &[u8],
        m: usize,
        panel: usize,
        blocks: std::ops::Range<usize>,
        out: SharedMut,
    ) {
        if self.six_bit_weights {
            self.panel_neon::<Widening<4>>(rows, m, panel, blocks, out)
        } else if self.pairs_fit_i16 {
            self.panel_neon::<Widening<2>>(rows, m, panel, blocks, out)
        } else {
            self.panel_neon::<Widening<1>>(rows, m, panel, blocks, out)
        }
    }

    #[inline(always)]
    unsafe fn panel_neon<P: Products>(
        &self,
        rows: &[u8],
        m: usize,
        panel: usize,
        blocks: std::ops::Range<usize>,
        out: SharedMut,
    ) {
        let kgroups = self.kp / 4;
        let weights = self.packed.as_ptr().add(panel * kgroups * self.nr * 4);
        let col0 = panel * self.nr;
        let valid_cols = (self.n - col0).min(self.nr);
        for block in blocks {
            let m0 = block * LINEAR_MR;
            let valid_rows = (m - m0).min(LINEAR_MR);
            // Rows past the end re-read the last row; their results are not stored.
            let row_ptrs: [*const u8; LINEAR_MR] =
                std::array::from_fn(|r| rows.as_ptr().add((m0 + r.min(valid_rows - 1)) * self.kp));
            let acc = P::linear(kgroups, weights, &row_ptrs);
            if valid_rows == LINEAR_MR && valid_cols == LINEAR_NR {
                // A whole block (most of them): straight-line on the accumulators' registers, the
                // 16 columns' constants loaded once, no lane masks.
                let at = |v: usize| col0 + LANES * v;
                let corrections: [int32x4_t; LINEAR_NV] =
                    std::array::from_fn(|v| vld1q_s32(self.corrections.as_ptr().add(at(v))));
                let scales: [float32x4_t; LINEAR_NV] =
                    std::array::from_fn(|v| vld1q_f32(self.scales.as_ptr().add(at(v))));
                let biases: [float32x4_t; LINEAR_NV] =
                    std::array::from_fn(|v| vld1q_f32(self.bias.as_ptr().add(at(v))));
                for (r, acc_row) in acc.iter().enumerate() {
                    let dst = out.0.add((m0 + r) * self.n + col0);
                    for (v, &a) in acc_row.iter().enumerate() {
                        let y = dequantize(a, corrections[v], scales[v], biases[v]);
                        vst1q_f32(dst.add(LANES * v), y);
                    }
                }
                continue;
            }
            for (r, acc_row) in acc.iter().enumerate().take(valid_rows) {
                let dst = out.0.add((m0 + r) * self.n + col0);
                for (v, &a) in acc_row.iter().enumerate() {
                    let c = LANES * v;
                    if c >= valid_cols {
                        break;
                    }
                    // Loaded here rather than kept live: the accumulators need the registers.
                    let y = dequantize(
                        a,
                        vld1q_s32(self.corrections.as_ptr().add(col0 + c)),
                        vld1q_f32(self.scales.as_ptr().add(col0 + c)),
                        vld1q_f32(self.bias.as_ptr().add(col0 + c)),
                    );
                    let lanes = (valid_cols - c).min(LANES);
                    store_selected(dst.add(c), (1u16 << lanes) - 1, y);
                }
            }
        }
    }
}
