//! Fused attention on AMX-BF16 tiles (Sapphire Rapids and later): the two products of
//! `softmax(scale * A . B) . V` as `tdpbf16ps` (16 x 16 x 32 bf16 multiply-adds into f32 per
//! instruction), the softmax on AVX-512 in f32 between them.
//!
//! The f32 kernel (`attention::block_avx512`) is bound by its multiply-adds: 7680 x 7680
//! positions with dk 8 and dv 64 are 4.2 G of them. Here they cost a few milliseconds and the
//! exponentials dominate, so the exponential is cut to what a bf16 probability needs
//! (2^f by a degree-4 polynomial, relative error 4e-5, 8 AVX-512 ops per 16 scores).
//!
//! One task owns 16 query rows and walks the keys in chunks of 32, keeping the context in four
//! tile accumulators (16 rows x 64 columns) for the whole walk:
//! 1. scores of 32 keys into tmm4 / tmm7 (Q rows as A, K in pair order as B), stored to L1;
//! 2. p = 2^((s - ref) log2 e) in f32, row sums in f32, p rounded to bf16 as the next A tile;
//! 3. context += P . V (V in pair order as B).
//!
//! The steps are software-pipelined: while AVX-512 exponentiates chunk c, the tiles take chunk
//! c - 1's products and chunk c + 1's scores (double-buffered in L1).
//!
//! K and V are packed once per head; Q, K and V may be read in place from a transformer's fused
//! QKV projection (`AttentionLayout::interleaved_heads`, K then key-major), and the output
//! written with its heads interleaved.
//!
//! `ref` is a per-row reference that may lag the true maximum by up to `LAG`: the context is
//! rescaled only when a score exceeds it by more, which after the first chunk is rare. Scaling
//! by any e^c is exact up to rounding in f32 and bf16, so this is the same softmax.
//!
//! Rounding Q, K, P and V to bf16 (8-bit mantissa) moves the output by about 0.4% of |V|: the
//! int8 plans take it (their inputs were quantized to 8 bits already); f32 plans keep the f32
//! kernel.

use std::arch::asm;
use std::arch::x86_64::*;

use crate::attention::{AttentionLayout, AttentionShape};
use crate::parallel::{self, SharedMut};

/// Query rows per task and keys per chunk (the K dimension of one bf16 tile).
const ROWS: usize = 16;
const KEYS: usize = 32;
/// Context columns per pass: four 16-column accumulators.
const COLUMNS: usize = 64;
/// How far above the reference a score may be before the context is rescaled: e^16 times
/// 10^5 keys is still far inside f32.
const LAG: f32 = 16.0;

/// True when the CPU has AMX-BF16 and AVX512-BF16 and the tile state is granted.
pub fn supported() -> bool {
    let leaf7 = std::arch::x86_64::__cpuid_count(7, 0);
    let amx_bf16 = leaf7.edx & (1 << 22) != 0;
    amx_bf16
        && std::is_x86_feature_detected!("avx512bf16")
        && std::is_x86_feature_detected!("avx512bw")
        && crate::amx::available()
}

/// Every tile 16 rows x 64 bytes; released on drop.
struct Tiles(());

impl Tiles {
    /// # Safety
    /// [`supported`] returned true.
    unsafe fn configure() -> Tiles {
        crate::amx::load_tile_config([ROWS as u8; 8], [64; 8]);
        Tiles(())
    }

    #[inline(always)]
    unsafe fn zero_context(&self) {
        asm!(
            "tilezero tmm0",
            "tilezero tmm1",
            "tilezero tmm2",
            "tilezero tmm3",
            options(nostack, nomem, preserves_flags)
        );
    }

    /// Scores of 32 keys: tmm4 (keys 0-15) and tmm7 (16-31) over `steps` k-steps of 32 dk.
    #[inline(always)]
    unsafe fn scores(
        &self,
        q: *const u16,
        q_stride: usize,
        k: *const u16,
        k_stride: usize,
        steps: usize,
        out: *mut f32,
    ) {
        asm!("tilezero tmm4", "tilezero tmm7", options(nostack, nomem, preserves_flags));
        for s in 0..steps {
            let (qs, ks) = (q.add(s * 32), (k as *const u8).add(s * ROWS * k_stride));
            asm!(
                "tileloadd tmm5, [{q} + {qs}*1]",
                "tileloadd tmm6, [{k0} + {ks}*1]",
                "tdpbf16ps tmm4, tmm5, tmm6",
                "tileloadd tmm6, [{k0} + {ks}*1 + 64]",
                "tdpbf16ps tmm7, tmm5, tmm6",
                q = in(reg) qs,
                qs = in(reg) q_stride,
                k0 = in(reg) ks,
                ks = in(reg) k_stride,
                options(nostack, readonly, preserves_flags)
            );
        }
        asm!(
            "tilestored [{p} + {s}*1], tmm4",
            "tilestored [{p} + {s}*1 + 64], tmm7",
            p = in(reg) out,
            s = in(reg) KEYS * 4,
            options(nostack, preserves_flags)
        );
    }

    /// context[c] += P . V[c] for the four column tiles; P is 16 rows x 32 bf16 (64 bytes).
    #[inline(always)]
    unsafe fn accumulate(&self, p: *const u16, v: *const u16, v_stride: usize) {
        asm!(
            "tileloadd tmm5, [{p} + {ps}*1]",
            "tileloadd tmm6, [{v} + {vs}*1]",
            "tdpbf16ps tmm0, tmm5, tmm6",
            "tileloadd tmm7, [{v} + {vs}*1 + 64]",
            "tdpbf16ps tmm1, tmm5, tmm7",
            "tileloadd tmm6, [{v} + {vs}*1 + 128]",
            "tdpbf16ps tmm2, tmm5, tmm6",
            "tileloadd tmm7, [{v} + {vs}*1 + 192]",
            "tdpbf16ps tmm3, tmm5, tmm7",
            p = in(reg) p,
            ps = in(reg) 64usize,
            v = in(reg) v,
            vs = in(reg) v_stride,
            options(nostack, readonly, preserves_flags)
        );
    }

    /// The context as 16 rows x 64 f32 (row stride 256 bytes).
    #[inline(always)]
    unsafe fn store_context(&self, out: *mut f32) {
        asm!(
            "tilestored [{p} + {s}*1], tmm0",
            "tilestored [{p} + {s}*1 + 64], tmm1",
            "tilestored [{p} + {s}*1 + 128], tmm2",
            "tilestored [{p} + {s}*1 + 192], tmm3",
            p = in(reg) out,
            s = in(reg) COLUMNS * 4,
            options(nostack, preserves_flags)
        );
    }

    #[inline(always)]
    unsafe fn load_context(&self, from: *const f32) {
        asm!(
            "tileloadd tmm0, [{p} + {s}*1]",
            "tileloadd tmm1, [{p} + {s}*1 + 64]",
            "tileloadd tmm2, [{p} + {s}*1 + 128]",
            "tileloadd tmm3, [{p} + {s}*1 + 192]",
            p = in(reg) from,
            s = in(reg) COLUMNS * 4,
            options(nostack, readonly, preserves_flags)
        );
    }
}

impl Drop for Tiles {
    fn drop(&mut self) {
        // SAFETY: a configuration was loaded by `configure`.
        unsafe { crate::amx::release_tiles() };
    }
}

fn mask(left: usize) -> u16 {
    if left >= 16 {
        0xffff
    } else {
        ((1u32 << left) - 1) as u16
    }
}

/// Interleaves rows `lo` and `hi` (each `len` f32, `hi` may be absent) into bf16 pairs:
/// dst[2j] = lo[j], dst[2j + 1] = hi[j], for j < `len`; `dst` has room for `len` pairs.
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
unsafe fn pack_pairs(lo: *const f32, hi: Option<*const f32>, len: usize, dst: *mut u16) {
    // vpermw index: word 2j from lo's j, word 2j + 1 from hi's j (hi sits in words 16-31).
    let idx = _mm512_set_epi16(
        31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8, 23, 7, 22, 6, 21, 5, 20, 4,
        19, 3, 18, 2, 17, 1, 16, 0,
    );
    for j in (0..len).step_by(16) {
        let m = mask(len - j);
        let l = _mm512_maskz_loadu_ps(m, lo.add(j));
        let h = match hi {
            Some(hi) => _mm512_maskz_loadu_ps(m, hi.add(j)),
            None => _mm512_setzero_ps(),
        };
        let words = _mm512_permutexvar_epi16(
            idx,
            std::mem::transmute::<__m512bh, __m512i>(_mm512_cvtne2ps_pbh(h, l)),
        );
        let pairs = if len - j >= 16 { u32::MAX } else { (1u32 << (2 * (len - j))) - 1 };
        _mm512_mask_storeu_epi16(dst.add(2 * j) as *mut i16, pairs, words);
    }
}

/// One head's K and V in pair order, zero-padded: `k` [dk_pad / 2][m_pad][2], `v` [m_pad / 2][dv_pad][2].
struct Packed {
    k: Vec<u16>,
    v: Vec<u16>,
}

struct Geometry {
    dk_pad: usize,
    m_pad: usize,
    dv_pad: usize,
}

/// True when this kernel reads `layout` in place: rows of A, V and the output contiguous, and B
/// either as rows over the keys ([dk][m]) or key-major (each key's dk values contiguous: K itself).
pub(crate) fn takes(layout: &AttentionLayout) -> bool {
    layout.a.col_stride == 1
        && layout.v.col_stride == 1
        && layout.out.col_stride == 1
        && (layout.b.col_stride == 1 || layout.b.row_stride == 1)
}

/// Packs batch item `bi`'s K and V (`b`, `v`: the whole operands, read through `layout`).
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16")]
unsafe fn pack_head(
    shape: &AttentionShape,
    g: &Geometry,
    layout: &AttentionLayout,
    bi: usize,
    b: &[f32],
    v: &[f32],
    out: &mut Packed,
) {
    let AttentionShape { dk, m, dv, .. } = *shape;
    out.k.clear();
    out.k.resize(g.dk_pad * g.m_pad, 0);
    out.v.clear();
    out.v.resize(g.m_pad * g.dv_pad, 0);
    let (lb, lv) = (&layout.b, &layout.v);
    let b0 = b
        .as_ptr()
        .add(lb.offset + (bi / lb.heads) * lb.batch_stride + (bi % lb.heads) * lb.head_stride);
    if lb.col_stride == 1 {
        // Rows of B over the keys: pair rows 2r and 2r + 1.
        for r in 0..dk.div_ceil(2) {
            let hi = (2 * r + 1 < dk).then(|| b0.add((2 * r + 1) * lb.row_stride));
            pack_pairs(
                b0.add(2 * r * lb.row_stride),
                hi,
                m,
                out.k.as_mut_ptr().add(r * 2 * g.m_pad),
            );
        }
    } else {
        // Key-major: key j's dk values are contiguous, and each pair of them is one 32-bit word
        // of pair row d / 2. 16 keys x 16 words are transposed in registers, so that every
        // store is 16 keys of one pair row (one line), not a word.
        let words = out.k.as_mut_ptr() as *mut u32;
        for j0 in (0..m).step_by(16) {
            let keys = (m - j0).min(16);
            for d in (0..dk).step_by(32) {
                let (lo_mask, hi_mask) = (mask(dk - d), mask((dk - d).saturating_sub(16)));
                let mut block: [__m512; 16] = std::array::from_fn(|k| {
                    if k >= keys {
                        return _mm512_setzero_ps();
                    }
                    let key = b0.add((j0 + k) * lb.col_stride + d);
                    let (lo, hi) = (
                        _mm512_maskz_loadu_ps(lo_mask, key),
                        _mm512_maskz_loadu_ps(hi_mask, key.add(16)),
                    );
                    _mm512_castsi512_ps(std::mem::transmute::<__m512bh, __m512i>(
                        _mm512_cvtne2ps_pbh(hi, lo),
                    ))
                });
                crate::avx512::transpose16(&mut block);
                for (w, row) in block.iter().enumerate().take((dk - d).div_ceil(2)) {
                    _mm512_mask_storeu_ps(
                        words.add((d / 2 + w) * g.m_pad + j0) as *mut f32,
                        mask(keys),
                        *row,
                    );
                }
            }
        }
    }
    let v0 = v
        .as_ptr()
        .add(lv.offset + (bi / lv.heads) * lv.batch_stride + (bi % lv.heads) * lv.head_stride);
    for r in 0..m.div_ceil(2) {
        let hi = (2 * r + 1 < m).then(|| v0.add((2 * r + 1) * lv.row_stride));
        pack_pairs(v0.add(2 * r * lv.row_stride), hi, dv, out.v.as_mut_ptr().add(r * 2 * g.dv_pad));
    }
}

/// 2^t on 16 lanes for finite t: t = n + f with |f| <= 1/2, 2^f by its degree-4 Taylor
/// polynomial (relative error < 5e-5), times 2^n by `vscalefps`; 0 below 2^-100 (results near
/// the f32 limit would be subnormal, and adding those takes a microcode assist).
#[inline(always)]
unsafe fn exp2_16(t: __m512) -> __m512 {
    const LN2: f32 = std::f32::consts::LN_2;
    let keep = _mm512_cmp_ps_mask::<_CMP_GE_OQ>(t, _mm512_set1_ps(-100.0));
    let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(t);
    let f = _mm512_sub_ps(t, n);
    let mut p = _mm512_set1_ps(LN2 * LN2 * LN2 * LN2 / 24.0);
    for c in [LN2 * LN2 * LN2 / 6.0, LN2 * LN2 / 2.0, LN2, 1.0] {
        p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(c));
    }
    _mm512_maskz_mov_ps(keep, _mm512_scalef_ps(p, n))
}

/// Per-thread buffers of one task (64-byte aligned by their element types' arrays).
#[repr(C, align(64))]
struct TaskScratch {
    /// Two of each: chunk c's scores are computed while chunk c - 1's are exponentiated, and its
    /// probabilities are read by the tiles one chunk after the AVX-512 code wrote them.
    scores: [[f32; ROWS * KEYS]; 2],
    probabilities: [[u16; ROWS * KEYS]; 2],
    context: [f32; ROWS * COLUMNS],
}

/// The query rows `rows` of one head: row r of Q (unscaled f32) at `q + r * q_stride`, of the
/// output at `out + r * out_stride`.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn rows_task(
    tiles: &Tiles,
    shape: &AttentionShape,
    g: &Geometry,
    scale: f32,
    q: *const f32,
    q_stride: usize,
    packed: &Packed,
    out: *mut f32,
    out_stride: usize,
    rows: std::ops::Range<usize>,
    queries: &mut Vec<u16>,
    s: &mut TaskScratch,
) {
    let AttentionShape { dk, m, dv, .. } = *shape;
    let count = rows.len();
    // Q rows scaled and in bf16, zero-padded to 16 rows x dk_pad.
    queries.clear();
    queries.resize(ROWS * g.dk_pad, 0);
    let vscale = _mm512_set1_ps(scale);
    for (i, r) in rows.clone().enumerate() {
        for d in (0..dk).step_by(16) {
            let x =
                _mm512_mul_ps(vscale, _mm512_maskz_loadu_ps(mask(dk - d), q.add(r * q_stride + d)));
            let h = std::mem::transmute::<__m256bh, __m256i>(_mm512_cvtneps_pbh(x));
            _mm256_mask_storeu_epi16(
                queries.as_mut_ptr().add(i * g.dk_pad + d) as *mut i16,
                mask(dk - d),
                h,
            );
        }
    }
    let log2e = _mm512_set1_ps(std::f32::consts::LOG2_E);
    let steps = g.dk_pad / 32;
    let cp = s.context.as_mut_ptr();
    let chunks = m.div_ceil(KEYS);
    let scores_of = |c: usize, s: &mut TaskScratch| {
        tiles.scores(
            queries.as_ptr(),
            g.dk_pad * 2,
            packed.k.as_ptr().add(2 * c * KEYS),
            g.m_pad * 4,
            steps,
            s.scores[c % 2].as_mut_ptr(),
        )
    };
    for c0 in (0..g.dv_pad).step_by(COLUMNS) {
        tiles.zero_context();
        let mut reference = [f32::NEG_INFINITY; ROWS];
        let mut sums = [_mm512_setzero_ps(); ROWS];
        // Software-pipelined over the chunks: in step c the tiles take chunk c - 1's products and
        // chunk c + 1's scores while AVX-512 exponentiates chunk c.
        scores_of(0, s);
        for c in 0..chunks {
            let j0 = c * KEYS;
            if c > 0 {
                tiles.accumulate(
                    s.probabilities[(c - 1) % 2].as_ptr(),
                    packed.v.as_ptr().add((j0 - KEYS) * g.dv_pad + 2 * c0),
                    g.dv_pad * 4,
                );
            }
            if c + 1 < chunks {
                scores_of(c + 1, s);
            }
            let (sp, pp) = (s.scores[c % 2].as_ptr(), s.probabilities[c % 2].as_mut_ptr());
            // Keys past the end (zero K rows: finite scores) get probability 0, in the last chunk only.
            let (m0, m1) = (mask(m - j0), mask((m - j0).saturating_sub(16)));
            let last = m - j0 <= KEYS;
            // Context rows to rescale before this chunk's products, gathered while its
            // probabilities are computed: the context goes through memory at most once.
            let mut spilled = false;
            for i in 0..ROWS {
                let mut lo = _mm512_loadu_ps(sp.add(i * KEYS));
                let mut hi = _mm512_loadu_ps(sp.add(i * KEYS + 16));
                if last {
                    lo = _mm512_mask_blend_ps(m0, _mm512_set1_ps(f32::NEG_INFINITY), lo);
                    hi = _mm512_mask_blend_ps(m1, _mm512_set1_ps(f32::NEG_INFINITY), hi);
                }
                let limit = _mm512_set1_ps(reference[i] + LAG);
                // The first chunk sets every reference (from -inf: every finite score is above it).
                if _mm512_cmp_ps_mask::<_CMP_GT_OQ>(lo, limit)
                    | _mm512_cmp_ps_mask::<_CMP_GT_OQ>(hi, limit)
                    != 0
                {
                    let max = _mm512_reduce_max_ps(_mm512_max_ps(lo, hi));
                    if reference[i] != f32::NEG_INFINITY {
                        if !spilled {
                            tiles.store_context(cp);
                            spilled = true;
                        }
                        let factor = _mm512_set1_ps((reference[i] - max).exp());
                        sums[i] = _mm512_mul_ps(sums[i], factor);
                        for c in (0..COLUMNS).step_by(16) {
                            let at = cp.add(i * COLUMNS + c);
                            _mm512_storeu_ps(at, _mm512_mul_ps(factor, _mm512_loadu_ps(at)));
                        }
                    }
                    reference[i] = max;
                }
                let offset = _mm512_set1_ps(reference[i] * std::f32::consts::LOG2_E);
                let mut p0 = exp2_16(_mm512_fmsub_ps(lo, log2e, offset));
                let mut p1 = exp2_16(_mm512_fmsub_ps(hi, log2e, offset));
                if last {
                    p0 = _mm512_maskz_mov_ps(m0, p0);
                    p1 = _mm512_maskz_mov_ps(m1, p1);
                }
                sums[i] = _mm512_add_ps(sums[i], _mm512_add_ps(p0, p1));
                let words = std::mem::transmute::<__m512bh, __m512i>(_mm512_cvtne2ps_pbh(p1, p0));
                _mm512_storeu_si512(pp.add(i * KEYS) as *mut __m512i, words);
            }
            if spilled {
                tiles.load_context(cp);
            }
        }
        tiles.accumulate(
            s.probabilities[(chunks - 1) % 2].as_ptr(),
            packed.v.as_ptr().add((chunks - 1) * KEYS * g.dv_pad + 2 * c0),
            g.dv_pad * 4,
        );
        tiles.store_context(cp);
        let width = (dv - c0).min(COLUMNS);
        #[allow(clippy::needless_range_loop)] // `i` also indexes the tile rows below
        for i in 0..count {
            let norm = _mm512_set1_ps(1.0 / _mm512_reduce_add_ps(sums[i]));
            let dst = out.add((rows.start + i) * out_stride + c0);
            for c in (0..width).step_by(16) {
                let x = _mm512_mul_ps(norm, _mm512_loadu_ps(cp.add(i * COLUMNS + c)));
                _mm512_mask_storeu_ps(dst.add(c), mask(width - c), x);
            }
        }
    }
}

/// Runs the attention with bf16 products. The caller checked the operands' extents, that
/// [`takes`] the layout and that [`supported`] is true.
#[allow(clippy::too_many_arguments)]
pub(crate) fn attention(
    shape: AttentionShape,
    layout: &AttentionLayout,
    scale: f32,
    a: &[f32],
    b: &[f32],
    v: &[f32],
    out: &mut [f32],
    threads: usize,
) {
    let AttentionShape { batch, n, dk, m, dv } = shape;
    let g = Geometry {
        dk_pad: dk.div_ceil(32) * 32,
        m_pad: m.div_ceil(KEYS) * KEYS,
        dv_pad: dv.div_ceil(COLUMNS) * COLUMNS,
    };
    // K and V of every head in pair order, packed in parallel over the heads.
    let mut packed: Vec<Packed> =
        (0..batch).map(|_| Packed { k: Vec::new(), v: Vec::new() }).collect();
    let slots = SharedMut(packed.as_mut_ptr());
    parallel::for_each(batch, threads, |bi| {
        // SAFETY: each head writes its own slot; features checked by the caller.
        unsafe { pack_head(&shape, &g, layout, bi, b, v, &mut *slots.ptr().add(bi)) };
    });
    let blocks = n.div_ceil(ROWS);
    let items = batch * blocks;
    // A few tasks per thread, each configuring the tiles once for a run of blocks.
    let tasks = if threads <= 1 { 1 } else { (threads * 4).min(items) };
    let dst = SharedMut(out.as_mut_ptr());
    let packed = &packed;
    parallel::for_each(tasks, threads, |t| {
        let range = t * items / tasks..(t + 1) * items / tasks;
        let mut queries = Vec::new();
        let mut scratch = Box::new(TaskScratch {
            scores: [[0.0; ROWS * KEYS]; 2],
            probabilities: [[0; ROWS * KEYS]; 2],
            context: [0.0; ROWS * COLUMNS],
        });
        // SAFETY: `supported` was checked by the caller; each item writes its own rows.
        unsafe {
            let tiles = Tiles::configure();
            for item in range {
                let (bi, blk) = (item / blocks, item % blocks);
                let rows = blk * ROWS..((blk + 1) * ROWS).min(n);
                let (la, lo) = (&layout.a, &layout.out);
                let q = a.as_ptr().add(
                    la.offset
                        + (bi / la.heads) * la.batch_stride
                        + (bi % la.heads) * la.head_stride,
                );
                let out = dst.ptr().add(
                    lo.offset
                        + (bi / lo.heads) * lo.batch_stride
                        + (bi % lo.heads) * lo.head_stride,
                );
                rows_task(
                    &tiles,
                    &shape,
                    &g,
                    scale,
                    q,
                    la.row_stride,
                    &packed[bi],
                    out,
                    lo.row_stride,
                    rows,
                    &mut queries,
                    &mut scratch,
                );
            }
        }
    });
}
