//! The AVX2 matrix-product panels: bytes and `vpdpbusd` with AVX-VNNI (2 rows x 32 columns),
//! 16-bit words and `vpmaddwd` without (6 rows x 16 columns), and for weights within +-32 the
//! VNNI path's bytes with paired `vpmaddubsw`; GELU and the residual in the epilogue.

use crate::linear::{code_layout, QLinear, AVX2_NV, AVX2_VNNI_MR, AVX2_WORDS_MR, AVX2_WORDS_NV};
use crate::parallel::{Shared, SharedMut};

/// The dot step of a panel loop (as in the convolution tiles).
const STEP_VNNI: u8 = 0;
const STEP_WORDS: u8 = 1;
const STEP_BYTE_PAIRS: u8 = 2;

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
        self.panel_avx2::<AVX2_VNNI_MR, AVX2_NV, STEP_VNNI>(rows, m, panel, blocks, residual, out)
    }

    /// AVX-VNNI's byte layout with paired `vpmaddubsw` (weights within +-32); built without
    /// `avxvnni` on purpose.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    pub(crate) unsafe fn panel_avx2_byte_step(
        &self,
        rows: &[u8],
        m: usize,
        panel: usize,
        blocks: std::ops::Range<usize>,
        residual: Shared,
        out: SharedMut,
    ) {
        self.panel_avx2::<AVX2_VNNI_MR, AVX2_NV, STEP_BYTE_PAIRS>(
            rows, m, panel, blocks, residual, out,
        )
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
        self.panel_avx2::<AVX2_WORDS_MR, AVX2_WORDS_NV, STEP_WORDS>(
            rows, m, panel, blocks, residual, out,
        )
    }

    /// One panel of NV x 8 columns over a run of row blocks, as `panel_avx512` on 8-lane
    /// vectors: bytes and `vpdpbusd` with VNNI, 16-bit words and `vpmaddwd` without. GELU and
    /// the residual are applied in the epilogue.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn panel_avx2<const ROWS: usize, const NVEC: usize, const STEP: u8>(
        &self,
        rows: &[u8],
        m: usize,
        panel: usize,
        blocks: std::ops::Range<usize>,
        residual: Shared,
        out: SharedMut,
    ) {
        use crate::avx2::{
            accumulate, accumulate_byte_pairs_onto, accumulate_words, dequantize, store_prefix,
            LANES,
        };
        use std::arch::x86_64::*;
        let nr = NVEC * LANES;
        let kgroups = self.kp / code_layout(self.layout()).1;
        let weights = self
            .packed
            .as_ptr()
            .add(panel * kgroups * nr * crate::linear::weight_word_bytes(self.layout()));
        let kgroup_offsets: Vec<usize> = if STEP == STEP_BYTE_PAIRS {
            (0..kgroups).map(|g| g * nr * 4).collect()
        } else {
            Vec::new()
        };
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
            let acc = if STEP == STEP_BYTE_PAIRS {
                let zero = [[_mm256_setzero_si256(); NVEC]; ROWS];
                accumulate_byte_pairs_onto::<ROWS, NVEC, false>(
                    zero,
                    &kgroup_offsets,
                    weights,
                    &row_ptrs,
                    4,
                )
            } else if STEP == STEP_VNNI {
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
