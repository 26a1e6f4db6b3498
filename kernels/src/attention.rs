//! Fused attention in f32: `out = softmax(scale * A . B) . V` over the last axis, one block of
//! query rows at a time, so the N x M score matrix never exists in full.
//!
//! MonoFormer's position attention at 1/4 resolution relates 7680 positions to 7680: as
//! separate ops that is a 236 MB score matrix written, soft-maxed, packed and read again (tract:
//! ~800 ms of a 2.2 s hybrid run). Here a block of 8 rows of scores (8 x M floats) stays in cache;
//! the AVX-512 kernel goes further with 32 rows against chunks of 128 keys and an online softmax.

use crate::isa::{Isa, Width};
#[cfg(target_arch = "aarch64")]
use crate::neon::attention as neon;
use crate::parallel::{self, SharedMut};
#[cfg(target_arch = "x86_64")]
use crate::{avx2::attention as avx2, avx512::attention as avx512};
use crate::{err, Result};

pub mod binned;

/// Query rows per block.
const ROWS: usize = 8;

/// Shapes of one fused attention: `a` [batch][n][dk], `b` [batch][dk][m], `v` [batch][m][dv].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AttentionShape {
    pub batch: usize,
    pub n: usize,
    pub dk: usize,
    pub m: usize,
    pub dv: usize,
}

impl AttentionShape {
    pub fn macs(&self) -> u64 {
        (self.batch * self.n * self.m * (self.dk + self.dv)) as u64
    }
}

/// Multiply-add as the target does it best: fused where the CPU has FMA (inside the
/// feature-enabled wrapper), plain elsewhere (a libm `fmaf` call per element would be slower).
pub(crate) trait MulAdd {
    fn mul_add(a: f32, b: f32, c: f32) -> f32;
}

pub(crate) struct Fused;
// aarch64 always fuses (FMA is baseline there); its unit tests still use the plain form.
#[cfg_attr(target_arch = "aarch64", allow(dead_code))]
pub(crate) struct Plain;

impl MulAdd for Fused {
    #[inline(always)]
    fn mul_add(a: f32, b: f32, c: f32) -> f32 {
        a.mul_add(b, c)
    }
}

impl MulAdd for Plain {
    #[inline(always)]
    fn mul_add(a: f32, b: f32, c: f32) -> f32 {
        a * b + c
    }
}

/// Below this, e^x is taken as 0: e^-80 is 2e-35 of the row's largest term, and products of
/// anything nearer the f32 limit with V would be subnormal, which x86 multiplies through a
/// microcode assist (measured 7x slower on a peaked ViT attention).
pub(crate) const EXP_FLUSH: f32 = -80.0;

/// e^x for x <= 0 (scores minus their row maximum), branch-free so that it vectorises:
/// x = n ln2 + r with |r| <= ln2 / 2 (Cody-Waite, ln2 in two parts), e^r by a degree-7 Taylor
/// polynomial, 2^n added to the exponent bits. Relative error below 3e-7; 0 below `EXP_FLUSH`.
#[inline(always)]
pub(crate) fn exp_nonpositive<F: MulAdd>(x: f32) -> f32 {
    let e = exp_nonpositive_unflushed::<F>(x);
    if x < EXP_FLUSH {
        0.0
    } else {
        e
    }
}

#[inline(always)]
fn exp_nonpositive_unflushed<F: MulAdd>(x: f32) -> f32 {
    // Round to nearest by the 1.5 * 2^23 trick: no libm call, vectorises on any SIMD level.
    const ROUND: f32 = 12_582_912.0;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    let x = x.max(-87.0);
    let shifted = x * std::f32::consts::LOG2_E + ROUND;
    let n = shifted - ROUND;
    // n as an integer is in the low mantissa bits of `shifted`: no float -> int conversion
    // (Rust's saturating `as` keeps a loop scalar).
    let n_bits = shifted.to_bits().wrapping_sub(ROUND.to_bits());
    let r = F::mul_add(-n, LN2_LO, F::mul_add(-n, LN2_HI, x));
    let mut p = 1.0 / 5040.0f32;
    for c in [1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
        p = F::mul_add(p, r, c);
    }
    f32::from_bits(p.to_bits().wrapping_add(n_bits << 23))
}

/// Query-lane blocks (AVX2, NEON) take attentions with at most this many key dimensions.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
pub(crate) const QUERY_LANE_MAX_DK: usize = 4;

/// True for shapes a query-lane block can take: few key dimensions and a V of at most `max_dv`
/// columns (one accumulator register per column: 8 of AVX2's 16, 16 of NEON's 32), as the tiny
/// model's position attentions (dk 1, dv 8: 1920 x 1920 at 320x96; dk 2, dv 16: 480 x 480).
/// Keys-in-lanes blocks spend most of such a frame storing, reloading and broadcasting scores
/// and probabilities one by one; with query rows in the lanes each key costs one broadcast per
/// key dimension and V column and nothing is stored.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
pub(crate) fn takes_query_lanes(shape: &AttentionShape, max_dv: usize) -> bool {
    (1..=QUERY_LANE_MAX_DK).contains(&shape.dk) && (1..=max_dv).contains(&shape.dv)
}

/// Calls `$block::<DK, DV> $args` for `$shape`'s dk (1..=4) and dv (one of the listed, or the
/// last for any other): every query-lane block takes both as constants, so that its scores and
/// accumulators stay in registers.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
macro_rules! query_lane_dispatch {
    ($block:ident $args:tt, $shape:expr, [$($dv:literal),*] else $last:literal) => {
        match $shape.dk {
            1 => $crate::attention::query_lane_dispatch!(@dv 1, $block $args, $shape, [$($dv),*] else $last),
            2 => $crate::attention::query_lane_dispatch!(@dv 2, $block $args, $shape, [$($dv),*] else $last),
            3 => $crate::attention::query_lane_dispatch!(@dv 3, $block $args, $shape, [$($dv),*] else $last),
            _ => $crate::attention::query_lane_dispatch!(@dv 4, $block $args, $shape, [$($dv),*] else $last),
        }
    };
    (@dv $dk:literal, $block:ident $args:tt, $shape:expr, [$($dv:literal),*] else $last:literal) => {
        match $shape.dv {
            $($dv => $block::<$dk, $dv> $args,)*
            _ => $block::<$dk, $last> $args,
        }
    };
}
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
pub(crate) use query_lane_dispatch;

/// Writes a query-lane block's context, lane-major (`context[d][i]`: row i's column d), to its
/// rows of the batch's [n][DV] output.
///
/// # Safety
/// `out` holds the batch's output, rows `rows` (at most L) of which belong to the block only.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
#[inline(always)]
pub(crate) unsafe fn write_lane_rows<const L: usize, const DV: usize>(
    context: &[[f32; L]; DV],
    rows: std::ops::Range<usize>,
    out: *mut f32,
) {
    for (i, r) in rows.enumerate() {
        for (d, lane) in context.iter().enumerate() {
            *out.add(r * DV + d) = lane[i];
        }
    }
}

/// 2^r on |r| <= 1/2 as 1 + r (c1 + r (c2 + ...)): degree 5, fitted to the relative error
/// (at most 1.7e-7 in f32 with fused steps; exactly 1 at r = 0). The query-lane blocks take
/// scores in log2 units (log2 e folded into the queries), so this is their whole exponential
/// after the split t = n + r.
// c1 is the fit's, 0.693147003... (ln 2 is 0.693147181...): its shortest f32 form only looks like
// a rounded ln 2.
#[allow(clippy::approx_constant)]
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
pub(crate) const EXP2_POLY: [f32; 6] =
    [1.0, 0.693_147, 0.240_222_42, 0.055_507_343, 0.009_671_505, 0.001_326_455_2];
/// Below this (in log2 units) 2^t is taken as 0: `EXP_FLUSH` in log2 units.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
pub(crate) const EXP2_FLUSH: f32 = EXP_FLUSH * std::f32::consts::LOG2_E;

/// The query rows of a query-lane block in log2 units, lane-major: `lanes[k][i]` = row i's key
/// dimension k times `scale`, times log2 e (rows past the block's end stay 0).
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
pub(crate) fn query_lanes<const L: usize>(
    a: &[f32],
    dk: usize,
    scale: f32,
    rows: std::ops::Range<usize>,
) -> [[f32; L]; QUERY_LANE_MAX_DK] {
    let mut lanes = [[0f32; L]; QUERY_LANE_MAX_DK];
    for (i, r) in rows.enumerate() {
        for (k, lane) in lanes.iter_mut().enumerate().take(dk) {
            // The scaled query first, as the other blocks round it, then log2 e: a graph that
            // folds the scale into A (scale 1 here) gives the same bits as one that does not.
            lane[i] = (a[r * dk + k] * scale) * std::f32::consts::LOG2_E;
        }
    }
    lanes
}

/// The start of a vector block (AVX-512, AVX2, NEON): the block's query rows times `scale`
/// into `queries` ([rows][dk]), its context accumulators ([rows][dv]) zeroed.
pub(crate) fn start_block(
    a: &[f32],
    shape: &AttentionShape,
    scale: f32,
    rows: std::ops::Range<usize>,
    queries: &mut [f32],
    acc: &mut [f32],
) {
    let AttentionShape { dk, dv, .. } = *shape;
    acc[..rows.len() * dv].fill(0.0);
    for (i, r) in rows.enumerate() {
        for (q, &x) in queries[i * dk..(i + 1) * dk].iter_mut().zip(&a[r * dk..(r + 1) * dk]) {
            *q = x * scale;
        }
    }
}

/// The online softmax's rescale when a row's running maximum rises from `old` to `new`: the
/// factor for its sum and context so far (0 before its first keys, when both are still 0).
#[inline(always)]
pub(crate) fn max_rescale(old: f32, new: f32) -> f32 {
    if old == f32::NEG_INFINITY {
        0.0
    } else {
        exp_nonpositive::<Fused>(old - new)
    }
}

/// The end of a vector block on 1-wide code (AVX2, NEON): output row r = context row i / sum i.
///
/// # Safety
/// `out` holds the batch's [n][dv] output, rows `rows` of which belong to this block only.
pub(crate) unsafe fn finish_block(
    out: *mut f32,
    acc: &[f32],
    row_sum: &[f32],
    rows: std::ops::Range<usize>,
    dv: usize,
) {
    for (i, r) in rows.enumerate() {
        let norm = 1.0 / row_sum[i];
        for (c, &x) in acc[i * dv..(i + 1) * dv].iter().enumerate() {
            *out.add(r * dv + c) = x * norm;
        }
    }
}

// The block's shape, its four operands, its row range and its scratch: one call per block of
// rows, inlined, so the arguments cost nothing and a struct would only rename them.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn block<F: MulAdd>(
    shape: &AttentionShape,
    scale: f32,
    a: &[f32],
    b: &[f32],
    v: &[f32],
    out: *mut f32,
    rows: std::ops::Range<usize>,
    scores: &mut [f32],
    acc: &mut [f32],
) {
    let AttentionShape { dk, m, dv, .. } = *shape;
    let count = rows.len();
    // Scores: for each row, sum_k a[r][k] * b[k][:] (rows of b are contiguous).
    for (i, r) in rows.clone().enumerate() {
        let row = &mut scores[i * m..(i + 1) * m];
        row.fill(0.0);
        for k in 0..dk {
            let s = a[r * dk + k] * scale;
            let brow = &b[k * m..(k + 1) * m];
            for (d, &x) in row.iter_mut().zip(brow) {
                *d = F::mul_add(s, x, *d);
            }
        }
    }
    // Softmax numerators in place; the 1 / sum is applied to the output row.
    let mut inv = [0f32; ROWS];
    for i in 0..count {
        let row = &mut scores[i * m..(i + 1) * m];
        // Reductions in 16 independent lanes: a single running max / sum is a serial chain
        // the compiler may not reorder, which would keep this loop scalar.
        let mut lanes = [f32::NEG_INFINITY; 16];
        let mut chunks = row.chunks_exact(16);
        for c in &mut chunks {
            for (l, &x) in lanes.iter_mut().zip(c) {
                *l = if x > *l { x } else { *l };
            }
        }
        let max = chunks
            .remainder()
            .iter()
            .chain(lanes.iter())
            .copied()
            .fold(f32::NEG_INFINITY, f32::max);
        for x in row.iter_mut() {
            *x = exp_nonpositive::<F>(*x - max);
        }
        let mut sums = [0f32; 16];
        let mut chunks = row.chunks_exact(16);
        for c in &mut chunks {
            for (l, &x) in sums.iter_mut().zip(c) {
                *l += x;
            }
        }
        inv[i] = 1.0 / (chunks.remainder().iter().sum::<f32>() + sums.iter().sum::<f32>());
    }
    // Context: out[r][:] = sum_j p[r][j] * v[j][:], rows of v contiguous.
    let acc = &mut acc[..count * dv];
    acc.fill(0.0);
    for j in 0..m {
        let vrow = &v[j * dv..(j + 1) * dv];
        for i in 0..count {
            let p = scores[i * m + j];
            for (d, &x) in acc[i * dv..(i + 1) * dv].iter_mut().zip(vrow) {
                *d = F::mul_add(p, x, *d);
            }
        }
    }
    for (i, r) in rows.enumerate() {
        for c in 0..dv {
            // SAFETY: row r of this batch belongs to this block only.
            unsafe { *out.add(r * dv + c) = acc[i * dv + c] * inv[i] };
        }
    }
}

/// Where one operand's elements are: element (batch item b, row r, column c) at
/// `offset + (b / heads) * batch_stride + (b % heads) * head_stride + r * row_stride + c * col_stride`.
/// Batch items are (sample, head) pairs, so heads can sit interleaved inside each row, as a
/// transformer's fused QKV projection writes them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct OperandLayout {
    pub offset: usize,
    pub heads: usize,
    pub batch_stride: usize,
    pub head_stride: usize,
    pub row_stride: usize,
    pub col_stride: usize,
}

impl OperandLayout {
    /// A dense [batch][rows][cols] tensor.
    pub fn dense(rows: usize, cols: usize) -> Self {
        OperandLayout {
            offset: 0,
            heads: 1,
            batch_stride: rows * cols,
            head_stride: 0,
            row_stride: cols,
            col_stride: 1,
        }
    }

    #[inline(always)]
    fn base(&self, b: usize) -> usize {
        self.offset + (b / self.heads) * self.batch_stride + (b % self.heads) * self.head_stride
    }

    #[inline(always)]
    fn at(&self, b: usize, r: usize, c: usize) -> usize {
        self.base(b) + r * self.row_stride + c * self.col_stride
    }

    /// One past the largest offset of a [batch][rows][cols] operand (0 when empty).
    fn extent(&self, batch: usize, rows: usize, cols: usize) -> usize {
        if batch == 0 || rows == 0 || cols == 0 || self.heads == 0 {
            return 0;
        }
        self.at(batch - 1, 0, 0).max(self.base(0))
            + (rows - 1) * self.row_stride
            + (cols - 1) * self.col_stride
            + 1
    }
}

/// The layouts of `a` [batch][n][dk], `b` [batch][dk][m], `v` [batch][m][dv] and the output
/// [batch][n][dv].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct AttentionLayout {
    pub a: OperandLayout,
    pub b: OperandLayout,
    pub v: OperandLayout,
    pub out: OperandLayout,
}

impl AttentionLayout {
    pub fn dense(s: &AttentionShape) -> Self {
        AttentionLayout {
            a: OperandLayout::dense(s.n, s.dk),
            b: OperandLayout::dense(s.dk, s.m),
            v: OperandLayout::dense(s.m, s.dv),
            out: OperandLayout::dense(s.n, s.dv),
        }
    }

    /// Transformer heads as a fused projection leaves them: q, k and v are column ranges
    /// starting at `q_offset`, `k_offset`, `v_offset` of [samples][tokens][width] rows, head h
    /// at columns h * head_dim.. of its range, and the output is [samples][tokens][heads][dv].
    /// `b` is then K itself, key-major (element (d, j) at key j's row).
    #[allow(clippy::too_many_arguments)]
    pub fn interleaved_heads(
        s: &AttentionShape,
        heads: usize,
        tokens_q: usize,
        tokens_k: usize,
        widths: [usize; 3],
        offsets: [usize; 3],
    ) -> Self {
        let [wq, wk, wv] = widths;
        let [oq, ok, ov] = offsets;
        AttentionLayout {
            a: OperandLayout {
                offset: oq,
                heads,
                batch_stride: tokens_q * wq,
                head_stride: s.dk,
                row_stride: wq,
                col_stride: 1,
            },
            b: OperandLayout {
                offset: ok,
                heads,
                batch_stride: tokens_k * wk,
                head_stride: s.dk,
                row_stride: 1,
                col_stride: wk,
            },
            v: OperandLayout {
                offset: ov,
                heads,
                batch_stride: tokens_k * wv,
                head_stride: s.dv,
                row_stride: wv,
                col_stride: 1,
            },
            out: OperandLayout {
                offset: 0,
                heads,
                batch_stride: tokens_q * heads * s.dv,
                head_stride: s.dv,
                row_stride: heads * s.dv,
                col_stride: 1,
            },
        }
    }
}

/// Copies a strided operand into `dst`, a dense [batch][rows][cols] one, the batch items split
/// over `threads`: rows by slice where the columns are contiguous, else reading along whichever
/// axis is (a key-major K read across its keys misses on every value).
fn densify_into(
    x: &[f32],
    l: &OperandLayout,
    (batch, rows, cols): (usize, usize, usize),
    dst: &mut [f32],
    threads: usize,
) {
    let size = rows * cols;
    if size == 0 {
        return;
    }
    let out = SharedMut(dst[..batch * size].as_mut_ptr());
    parallel::for_each(batch, threads, |bi| {
        // SAFETY: item bi writes its own [rows][cols] block of dst, which holds batch of them.
        let dst = unsafe { std::slice::from_raw_parts_mut(out.ptr().add(bi * size), size) };
        let base = l.base(bi);
        if l.col_stride == 1 {
            for (r, d) in dst.chunks_exact_mut(cols).enumerate() {
                let at = base + r * l.row_stride;
                d.copy_from_slice(&x[at..at + cols]);
            }
        } else if l.row_stride == 1 {
            for c in 0..cols {
                let at = base + c * l.col_stride;
                for (r, &v) in x[at..at + rows].iter().enumerate() {
                    dst[r * cols + c] = v;
                }
            }
        } else {
            for r in 0..rows {
                for c in 0..cols {
                    dst[r * cols + c] = x[base + r * l.row_stride + c * l.col_stride];
                }
            }
        }
    });
}

/// The dense copies of a strided attention's operands and output, kept per calling thread:
/// fresh ones cost a page fault per 4 KiB every call (a ViT block's 12 heads of 481 tokens:
/// ~6 MB, measured 4.3 ms of 15 on one thread with the copies).
#[derive(Default)]
struct DenseCopies {
    a: Vec<f32>,
    b: Vec<f32>,
    v: Vec<f32>,
    out: Vec<f32>,
}

thread_local! {
    static DENSE: std::cell::RefCell<DenseCopies> = std::cell::RefCell::new(DenseCopies::default());
}

/// Runs `f` on this thread's kept buffers in `key`, or on fresh ones when the thread is already
/// inside a call holding them (rayon can run another attention on it while one waits for its
/// tasks).
pub(crate) fn with_kept<T: Default + 'static, R>(
    key: &'static std::thread::LocalKey<std::cell::RefCell<T>>,
    f: impl FnOnce(&mut T) -> R,
) -> R {
    key.with(|cell| match cell.try_borrow_mut() {
        Ok(mut kept) => f(&mut kept),
        Err(_) => f(&mut T::default()),
    })
}

/// The arithmetic of the two products.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum AttentionPrecision {
    /// f32 throughout: the reference arithmetic of the fp32 plans.
    F32,
    /// Q, K, probabilities and V rounded to bf16, products summed in f32 on AMX-BF16 tiles, the
    /// softmax in f32 (see `attention_bf16`); only where [`AttentionPrecision::bf16_supported`].
    Bf16,
    /// f32, but attentions with one key dimension and many keys run over their keys binned to
    /// 128 levels, two moment-keeping keys each (`binned`): at most 256 exponentials per query.
    /// Not exact; for int8 and f16 plans.
    BinnedKeys,
}

impl AttentionPrecision {
    /// True when this CPU has AMX-BF16 (and AVX512-BF16) and the tile state is granted.
    pub fn bf16_supported() -> bool {
        #[cfg(target_arch = "x86_64")]
        return crate::amx::attention::supported();
        #[cfg(not(target_arch = "x86_64"))]
        false
    }
}

/// One fused attention kernel: its arithmetic and the family whose vector code runs it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Attention {
    pub precision: AttentionPrecision,
    pub isa: Isa,
}

impl Attention {
    /// An error where this CPU cannot run the family, or bf16 where it lacks AMX-BF16.
    pub fn new(precision: AttentionPrecision, isa: Isa) -> Result<Self> {
        isa.check()?;
        if precision == AttentionPrecision::Bf16 && !AttentionPrecision::bf16_supported() {
            return err("bf16 attention needs AMX-BF16 and AVX512-BF16, which this CPU lacks");
        }
        Ok(Attention { precision, isa })
    }

    /// f32 attention on `isa`'s vector width.
    pub fn f32(isa: Isa) -> Result<Self> {
        Attention::new(AttentionPrecision::F32, isa)
    }

    /// The kernel's name as `info` and the profile show it.
    pub fn kernel_name(&self, s: &AttentionShape) -> String {
        if self.precision == AttentionPrecision::BinnedKeys {
            let exact = Attention { precision: AttentionPrecision::F32, ..*self };
            if binned::takes(s, 1.0) {
                let bins = AttentionShape { dk: 2, m: 2 * binned::KEY_BINS, ..*s };
                let over = exact.kernel_name(&bins);
                return format!("binned_keys {}, over at most {}: {over}", s.m, bins.m);
            }
            return exact.kernel_name(s);
        }
        let kernel = match (self.precision, self.isa.width()) {
            (AttentionPrecision::Bf16, _) => "amx_bf16_softmax_attention_16x64",
            #[cfg(target_arch = "x86_64")]
            (_, Width::Avx512) => "avx512_softmax_attention_f32",
            #[cfg(target_arch = "x86_64")]
            (_, Width::Avx2) if avx2::takes_query_lanes(s) => {
                "avx2_softmax_attention_f32_query_lanes"
            }
            #[cfg(target_arch = "x86_64")]
            (_, Width::Avx2) => "avx2_softmax_attention_f32",
            #[cfg(target_arch = "aarch64")]
            (_, Width::Baseline) if neon::takes_query_lanes(s) => {
                "neon_softmax_attention_f32_query_lanes"
            }
            #[cfg(target_arch = "aarch64")]
            (_, Width::Baseline) if neon::takes(s) => "neon_softmax_attention_f32",
            (_, Width::Baseline) => "fused_softmax_attention_f32",
        };
        format!("{kernel} {}x({}x{} . {}x{}) . {}x{}", s.batch, s.n, s.dk, s.dk, s.m, s.m, s.dv)
    }

    /// Runs on dense operands; `threads` splits the query blocks over the current rayon pool.
    #[allow(clippy::too_many_arguments)]
    pub fn run(
        &self,
        shape: AttentionShape,
        scale: f32,
        a: &[f32],
        b: &[f32],
        v: &[f32],
        out: &mut [f32],
        threads: usize,
    ) -> Result<()> {
        let AttentionShape { batch, n, dk, m, dv } = shape;
        for (name, got, want) in [
            ("A", a.len(), batch * n * dk),
            ("B", b.len(), batch * dk * m),
            ("V", v.len(), batch * m * dv),
            ("output", out.len(), batch * n * dv),
        ] {
            if got != want {
                return err(format!(
                    "attention {shape:?}: {name} has {got} values, expected {want}"
                ));
            }
        }
        if m == 0 {
            return err("attention over zero keys");
        }
        if self.precision == AttentionPrecision::BinnedKeys && binned::takes(&shape, scale) {
            let exact = Attention { precision: AttentionPrecision::F32, ..*self };
            return binned::run(&exact, shape, scale, a, b, v, out, threads);
        }
        if self.precision == AttentionPrecision::Bf16 {
            #[cfg(target_arch = "x86_64")]
            crate::amx::attention::attention(
                shape,
                &AttentionLayout::dense(&shape),
                scale,
                a,
                b,
                v,
                out,
                threads,
            );
            return Ok(());
        }
        let width = self.isa.width();
        let block_rows = match width {
            #[cfg(target_arch = "x86_64")]
            Width::Avx512 => avx512::WIDE_ROWS,
            #[cfg(target_arch = "x86_64")]
            Width::Avx2 if avx2::takes_query_lanes(&shape) => avx2::QUERY_LANE_ROWS,
            #[cfg(target_arch = "x86_64")]
            Width::Avx2 => avx2::AVX2_ROWS,
            #[cfg(target_arch = "aarch64")]
            Width::Baseline if neon::takes_query_lanes(&shape) => neon::QUERY_LANE_ROWS,
            #[cfg(target_arch = "aarch64")]
            Width::Baseline if neon::takes(&shape) => neon::NEON_ROWS,
            Width::Baseline => ROWS,
        };
        let blocks = n.div_ceil(block_rows);
        let dst = SharedMut(out.as_mut_ptr());
        parallel::for_each(batch * blocks, threads, |item| {
            let (bi, blk) = (item / blocks, item % blocks);
            let rows = blk * block_rows..((blk + 1) * block_rows).min(n);
            let (a, b, v) = (
                &a[bi * n * dk..(bi + 1) * n * dk],
                &b[bi * dk * m..(bi + 1) * dk * m],
                &v[bi * m * dv..(bi + 1) * m * dv],
            );
            // SAFETY: each item writes its own rows of its own batch.
            let out = unsafe { dst.ptr().add(bi * n * dv) };
            SCRATCH.with(|s| {
                let mut s = s.borrow_mut();
                match width {
                    #[cfg(target_arch = "x86_64")]
                    Width::Avx512 => {
                        let (scores, acc, queries) = s.buffers(
                            avx512::WIDE_ROWS * avx512::KEY_CHUNK,
                            avx512::WIDE_ROWS * dv,
                            avx512::WIDE_ROWS * dk,
                        );
                        // SAFETY: the family was checked at construction.
                        unsafe {
                            avx512::block_avx512(
                                &shape, scale, a, b, v, out, rows, scores, acc, queries,
                            )
                        };
                    }
                    #[cfg(target_arch = "x86_64")]
                    Width::Avx2 if avx2::takes_query_lanes(&shape) => {
                        // SAFETY: the family was checked at construction; the block has at
                        // most QUERY_LANE_ROWS rows.
                        unsafe { avx2::block_query_lanes_avx2(&shape, scale, a, b, v, out, rows) };
                    }
                    #[cfg(target_arch = "x86_64")]
                    Width::Avx2 => {
                        let (scores, acc, queries) = s.buffers(
                            avx2::AVX2_ROWS * avx2::AVX2_KEY_CHUNK,
                            avx2::AVX2_ROWS * dv,
                            avx2::AVX2_ROWS * dk,
                        );
                        // SAFETY: the family was checked at construction.
                        unsafe {
                            avx2::block_avx2(
                                &shape, scale, a, b, v, out, rows, scores, acc, queries,
                            )
                        };
                    }
                    #[cfg(target_arch = "aarch64")]
                    Width::Baseline if neon::takes_query_lanes(&shape) => {
                        // SAFETY: NEON is baseline on aarch64; the block has at most
                        // QUERY_LANE_ROWS rows.
                        unsafe { neon::block_query_lanes_neon(&shape, scale, a, b, v, out, rows) };
                    }
                    #[cfg(target_arch = "aarch64")]
                    Width::Baseline if neon::takes(&shape) => {
                        let (scores, acc, queries) = s.buffers(
                            neon::NEON_ROWS * neon::NEON_KEY_CHUNK,
                            neon::NEON_ROWS * dv,
                            neon::NEON_ROWS * dk,
                        );
                        // SAFETY: NEON is baseline on aarch64; `takes` holds.
                        unsafe {
                            neon::block_neon(
                                &shape, scale, a, b, v, out, rows, scores, acc, queries,
                            )
                        };
                    }
                    Width::Baseline => {
                        let (scores, acc, _) = s.buffers(ROWS * m, ROWS * dv, 0);
                        #[cfg(target_arch = "aarch64")]
                        block::<Fused>(&shape, scale, a, b, v, out, rows, scores, acc);
                        #[cfg(not(target_arch = "aarch64"))]
                        block::<Plain>(&shape, scale, a, b, v, out, rows, scores, acc);
                    }
                }
            });
        });
        Ok(())
    }

    /// Runs the fused attention on operands in `layout` (any strides; the inputs may be one and
    /// the same buffer). The bf16 kernel reads interleaved heads in place; other cases go through
    /// dense copies.
    #[allow(clippy::too_many_arguments)]
    pub fn run_strided(
        &self,
        shape: AttentionShape,
        layout: &AttentionLayout,
        scale: f32,
        a: &[f32],
        b: &[f32],
        v: &[f32],
        out: &mut [f32],
        threads: usize,
    ) -> Result<()> {
        let AttentionShape { batch, n, dk, m, dv } = shape;
        for (name, got, l, rows, cols) in [
            ("A", a.len(), &layout.a, n, dk),
            ("B", b.len(), &layout.b, dk, m),
            ("V", v.len(), &layout.v, m, dv),
            ("output", out.len(), &layout.out, n, dv),
        ] {
            let need = l.extent(batch, rows, cols);
            if got < need || l.heads == 0 {
                return err(format!(
                    "attention {shape:?}: {name} has {got} values, its layout {l:?} reaches {need}"
                ));
            }
        }
        if *layout == AttentionLayout::dense(&shape) {
            return self.run(shape, scale, a, b, v, out, threads);
        }
        #[cfg(target_arch = "x86_64")]
        if self.precision == AttentionPrecision::Bf16
            && crate::amx::attention::takes(layout)
            && m > 0
        {
            crate::amx::attention::attention(shape, layout, scale, a, b, v, out, threads);
            return Ok(());
        }
        with_kept(&DENSE, |copies| {
            let DenseCopies { a: ad, b: bd, v: vd, out: od } = copies;
            for (buf, len) in [(&mut *ad, batch * n * dk), (&mut *bd, batch * dk * m)]
                .into_iter()
                .chain([(&mut *vd, batch * m * dv), (&mut *od, batch * n * dv)])
            {
                buf.resize(len, 0.0);
            }
            densify_into(a, &layout.a, (batch, n, dk), ad, threads);
            densify_into(b, &layout.b, (batch, dk, m), bd, threads);
            densify_into(v, &layout.v, (batch, m, dv), vd, threads);
            self.run(shape, scale, ad, bd, vd, od, threads)?;
            let lo = &layout.out;
            for bi in 0..batch {
                for r in 0..n {
                    let at = lo.at(bi, r, 0);
                    let row = &od[(bi * n + r) * dv..(bi * n + r + 1) * dv];
                    if lo.col_stride == 1 {
                        out[at..at + dv].copy_from_slice(row);
                    } else {
                        for (c, &x) in row.iter().enumerate() {
                            out[at + c * lo.col_stride] = x;
                        }
                    }
                }
            }
            Ok(())
        })
    }
}

/// Per-thread scratch, reused across calls so the hot loop allocates nothing.
#[derive(Default)]
struct Scratch {
    scores: Vec<f32>,
    acc: Vec<f32>,
    queries: Vec<f32>,
}

impl Scratch {
    fn buffers(
        &mut self,
        scores: usize,
        acc: usize,
        queries: usize,
    ) -> (&mut [f32], &mut [f32], &mut [f32]) {
        for (buf, len) in
            [(&mut self.scores, scores), (&mut self.acc, acc), (&mut self.queries, queries)]
        {
            if buf.len() < len {
                buf.resize(len, 0.0);
            }
        }
        (&mut self.scores[..scores], &mut self.acc[..acc], &mut self.queries[..queries])
    }
}

thread_local! {
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::new(Scratch::default());
}

/// Straightforward reference: materialised scores, libm exp.
pub fn attention_reference(
    shape: AttentionShape,
    scale: f32,
    a: &[f32],
    b: &[f32],
    v: &[f32],
) -> Vec<f32> {
    let AttentionShape { batch, n, dk, m, dv } = shape;
    let mut out = vec![0f32; batch * n * dv];
    for bi in 0..batch {
        for r in 0..n {
            let s: Vec<f64> = (0..m)
                .map(|j| {
                    (0..dk)
                        .map(|k| a[(bi * n + r) * dk + k] as f64 * b[(bi * dk + k) * m + j] as f64)
                        .sum::<f64>()
                        * scale as f64
                })
                .collect();
            let max = s.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let e: Vec<f64> = s.iter().map(|x| (x - max).exp()).collect();
            let sum: f64 = e.iter().sum();
            for c in 0..dv {
                out[(bi * n + r) * dv + c] = (e
                    .iter()
                    .enumerate()
                    .map(|(j, p)| p * v[(bi * m + j) * dv + c] as f64)
                    .sum::<f64>()
                    / sum) as f32;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_is_accurate_on_its_domain() {
        let mut worst = 0f64;
        for i in 0..=200_000 {
            let x = EXP_FLUSH * i as f32 / 200_000.0;
            let rel =
                ((exp_nonpositive::<Fused>(x) as f64 - (x as f64).exp()) / (x as f64).exp()).abs();
            worst = worst.max(rel);
        }
        assert!(worst < 5e-7, "worst relative error {worst}");
        assert_eq!(exp_nonpositive::<Plain>(0.0), 1.0);
        assert_eq!(exp_nonpositive::<Plain>(-1000.0), 0.0);
        assert_eq!(exp_nonpositive::<Fused>(EXP_FLUSH - 0.5), 0.0);
    }
}
