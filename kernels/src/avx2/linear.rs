//! The AVX2 matrix-product panels: bytes and `vpdpbusd` with AVX-VNNI (2 rows x 32 columns),
//! 16-bit words and `vpmaddwd` without (6 rows x 16 columns); GELU and the residual in the
//! epilogue.

use crate::linear::{code_layout, QLinear, AVX2_NV, AVX2_VNNI_MR, AVX2_WORDS_MR, AVX2_WORDS_NV};
use crate::parallel::{Shared, SharedMut};

impl QLinear {
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma,avxvnni")]
    pub(crate) unsafe fn panel_avx2_vnni(
        &self,
        rows: &[u8],
        m: usize,
        panel: usize,
        blocks: std::ops::Range<usize>,
        residual: Shared,
        out: SharedMut,
    ) {
        self.panel_avx2::<AVX2_VNNI_MR, AVX2_NV, true>(rows, m, panel, blocks, residual, out)
    }

    /// Built without `avxvnni` on purpose: the word products must not turn into `vpdpbusd`.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    pub(crate) unsafe fn panel_avx2_words(
        &self,
        rows: &[u8],
        m: usize,
        panel: usize,
        blocks: std::ops::Range<usize>,
        residual: Shared,
        out: SharedMut,
    ) {
        self.panel_avx2::<AVX2_WORDS_MR, AVX2_WORDS_NV, false>(
            rows, m, panel, blocks, residual, out,
        )
    }

    /// One panel of NV x 8 columns over a run of row blocks, as `panel_avx512` on 8-lane
    /// vectors: bytes and `vpdpbusd` with VNNI, 16-bit words and `vpmaddwd` without. GELU and
    /// the residual are applied in the epilogue.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn panel_avx2<const ROWS: usize, const NVEC: usize, const VNNI: bool>(
        &self,
        rows: &[u8],
        m: usize,
        panel: usize,
        blocks: std::ops::Range<usize>,
        residual: Shared,
        out: SharedMut,
    ) {
        use crate::avx2::{accumulate, accumulate_words, dequantize, store_prefix, LANES};
        use std::arch::x86_64::*;
        let nr = NVEC * LANES;
        let kgroups = self.kp / code_layout(self.isa).1;
        let weights = self
            .packed
            .as_ptr()
            .add(panel * kgroups * nr * crate::linear::weight_word_bytes(self.isa));
        let col0 = panel * nr;
        let valid_cols = (self.n - col0).min(nr);
        let row_bytes = self.row_bytes();
        for block in blocks {
            let m0 = block * ROWS;
            let valid_rows = (m - m0).min(ROWS);
            // Rows past the end re-read the last row; their results are not stored.
            let row_ptrs: [*const u8; ROWS] = std::array::from_fn(|r| {
                rows.as_ptr().add((m0 + r.min(valid_rows - 1)) * row_bytes)
            });
            let acc = if VNNI {
                accumulate::<ROWS, NVEC, false, true>(kgroups, nr * 4, &[0], weights, &row_ptrs, 4)
            } else {
                accumulate_words::<ROWS, NVEC, true>(kgroups, nr * 2, &[0], weights, &row_ptrs, 4)
            };
            for (r, acc_row) in acc.iter().enumerate().take(valid_rows) {
                let at = (m0 + r) * self.n + col0;
                for (v, &a) in acc_row.iter().enumerate() {
                    let c = LANES * v;
                    if c >= valid_cols {
                        break;
                    }
                    // Loaded here rather than kept live: the accumulators need the registers.
                    let y = dequantize(
                        a,
                        _mm256_loadu_si256(self.corrections.as_ptr().add(col0 + c) as *const _),
                        _mm256_loadu_ps(self.scales.as_ptr().add(col0 + c)),
                        _mm256_loadu_ps(self.bias.as_ptr().add(col0 + c)),
                    );
                    let y = if self.gelu { crate::gelu::gelu8(y) } else { y };
                    let lanes = valid_cols - c;
                    let y = match residual.ptr() {
                        p if p.is_null() => y,
                        p => _mm256_add_ps(y, crate::avx2::load_prefix(p.add(at + c), lanes)),
                    };
                    store_prefix(out.0.add(at + c), lanes, y);
                }
            }
        }
    }
}
