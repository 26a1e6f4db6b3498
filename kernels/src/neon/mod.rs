//! aarch64 NEON primitives of two families, `neon-dotprod` and `neon` (without FEAT_DotProd):
//! the register-blocked accumulations of the convolution (8 channels x 12 pixels) and of the
//! matrix product (4 rows x 16 columns), by `sdot` or by widening multiplies (`widening`), the
//! fused dequantising epilogue and activation quantization to signed codes, shared by both.
//! Callers check the ISA first.
//!
//! `sdot vd.4s, vn.16b, vm.4b[l]` adds to i32 lane i of vd the dot product of bytes 4i..4i+3 of
//! vn with bytes 4l..4l+3 of vm: vn carries four 4-byte groups of one operand, vm[l] broadcasts
//! one 4-byte group of the other. Its intrinsic (`vdotq_laneq_s32`) is unstable in Rust 1.96
//! (feature `stdarch_neon_dotprod`), hence one `asm!` instruction that the compiler schedules
//! and allocates like an intrinsic (pure, no memory).

/// The matrix-product epilogue: the accumulators hold the 16 registers the epilogue would need: GELU and the residual are passes.
pub(crate) const MATMUL_EPILOGUE: crate::isa::Epilogue =
    crate::isa::Epilogue { gelu: false, residual: false };

pub(crate) mod attention;
mod conv;
pub(crate) mod float_conv_f16;
mod linear;
mod widening;

use std::arch::aarch64::*;
use std::arch::asm;

use crate::quantize::ActivationQuant;

/// i32 lanes per register.
pub const LANES: usize = 4;

/// Convolution register block: 8 output channels x 3 vectors of 4 pixels = 24 accumulators,
/// plus 3 activation and 2 weight registers per k-group (29 of the 32).
pub const CONV_MR: usize = 8;
pub const CONV_NV: usize = 3;

/// Matrix-product register block: 4 rows x 4 vectors of 4 columns = 16 accumulators, plus 4
/// activation registers (4 k-groups of each row) and 4 weight registers.
pub const LINEAR_MR: usize = 4;
pub const LINEAR_NV: usize = 4;
/// Columns per packed weight panel.
pub const LINEAR_NR: usize = LANES * LINEAR_NV;
/// K is padded to this many bytes, so that a row's 16-byte load always holds 4 whole k-groups.
pub const LINEAR_K_ALIGN: usize = 16;

/// `acc + dot4(a's 4-byte group i, b's group L)` in lane i.
#[inline(always)]
unsafe fn sdot_lane<const L: i32>(acc: int32x4_t, a: int8x16_t, b: int8x16_t) -> int32x4_t {
    let mut acc = acc;
    asm!(
        "sdot {acc:v}.4s, {a:v}.16b, {b:v}.4b[{lane}]",
        acc = inout(vreg) acc,
        a = in(vreg) a,
        b = in(vreg) b,
        lane = const L,
        options(pure, nomem, nostack, preserves_flags)
    );
    acc
}

/// How a NEON kernel forms its exact i32 sums: [`Sdot`] (FEAT_DotProd) or [`Widening`]
/// multiplies without it. The tiles and panels are generic over it; each entry point enables
/// the target features of its choice.
pub(crate) trait Products {
    /// `acc[m][v] += dot4(channel m's weights, pixel vector v)` over every k-group, for the
    /// channels m below `kgroups.channels` at least.
    ///
    /// k-groups are (group g, tap t) in that order. The activation operand of (g, t) is the
    /// three 16-byte vectors at `panel + g * group_stride + taps[t]` (4 pixels x 4 channels
    /// each); the weights are 32 bytes per k-group (8 channels x 4 bytes), consecutive from
    /// `weights`.
    unsafe fn conv_onto(
        acc: [[int32x4_t; CONV_NV]; CONV_MR],
        kgroups: &KGroups,
        panel: *const u8,
        weights: *const u8,
    ) -> [[int32x4_t; CONV_NV]; CONV_MR];

    /// `acc[r][v] = dot4(row r's k-group, columns 4v..4v+3)` summed over `kgroups` k-groups (a
    /// multiple of 4). Each row's 16-byte load holds 4 consecutive k-groups; the weights are
    /// 64 bytes per k-group (16 columns x 4 bytes), consecutive from `weights`.
    unsafe fn linear(
        kgroups: usize,
        weights: *const u8,
        rows: &[*const u8; LINEAR_MR],
    ) -> [[int32x4_t; LINEAR_NV]; LINEAR_MR];
}

/// Where a convolution tile's k-groups are, and which of its block's channels exist.
pub(crate) struct KGroups<'a> {
    pub groups: usize,
    pub group_stride: usize,
    pub taps: &'a [usize],
    /// The same k-groups as byte offsets from the panel, in order (`groups x taps` of them).
    pub offsets: &'a [usize],
    /// Output channels of the block that exist: the last block may have fewer than 8.
    pub channels: usize,
}

/// `sdot`: 16 multiply-adds per instruction (needs `dotprod` enabled in the caller).
pub(crate) struct Sdot;

/// `smull`/`smlal` + `sadalp` on baseline NEON, `RUN` k-groups' products per 16-bit lane: 2
/// when no weight code is -128, 4 when all are within +-32, else 1 (see `widening`).
pub(crate) struct Widening<const RUN: usize>;

impl Products for Sdot {
    #[inline(always)]
    unsafe fn conv_onto(
        acc: [[int32x4_t; CONV_NV]; CONV_MR],
        kgroups: &KGroups,
        panel: *const u8,
        weights: *const u8,
    ) -> [[int32x4_t; CONV_NV]; CONV_MR] {
        let KGroups { groups, group_stride, taps, .. } = *kgroups;
        conv_accumulate_onto(acc, groups, group_stride, taps, panel, weights)
    }

    #[inline(always)]
    unsafe fn linear(
        kgroups: usize,
        weights: *const u8,
        rows: &[*const u8; LINEAR_MR],
    ) -> [[int32x4_t; LINEAR_NV]; LINEAR_MR] {
        linear_accumulate(kgroups, weights, rows)
    }
}

impl<const RUN: usize> Products for Widening<RUN> {
    #[inline(always)]
    unsafe fn conv_onto(
        acc: [[int32x4_t; CONV_NV]; CONV_MR],
        kgroups: &KGroups,
        panel: *const u8,
        weights: *const u8,
    ) -> [[int32x4_t; CONV_NV]; CONV_MR] {
        widening::conv_accumulate_onto::<RUN>(acc, kgroups, panel, weights)
    }

    #[inline(always)]
    unsafe fn linear(
        kgroups: usize,
        weights: *const u8,
        rows: &[*const u8; LINEAR_MR],
    ) -> [[int32x4_t; LINEAR_NV]; LINEAR_MR] {
        widening::linear_accumulate::<RUN>(kgroups, weights, rows)
    }
}

/// The convolution's sums over one panel (see [`Products::conv_onto`]).
#[inline(always)]
pub(crate) unsafe fn conv_accumulate<P: Products>(
    kgroups: &KGroups,
    panel: *const u8,
    weights: *const u8,
) -> [[int32x4_t; CONV_NV]; CONV_MR] {
    let zero = [[vdupq_n_s32(0); CONV_NV]; CONV_MR];
    P::conv_onto(zero, kgroups, panel, weights)
}

/// A 16-bit input's two byte planes (see `QConv2d::byte_planes`): 256 x the sums over the high
/// bytes plus those over the low bytes, in wrapping i32 arithmetic (exact once the correction
/// is subtracted: the true sum is within the bound checked at construction).
#[inline(always)]
pub(crate) unsafe fn conv_accumulate_planes<P: Products>(
    kgroups: &KGroups,
    [high, low]: [*const u8; 2],
    weights: *const u8,
) -> [[int32x4_t; CONV_NV]; CONV_MR] {
    let mut acc = conv_accumulate::<P>(kgroups, high, weights);
    for row in acc.iter_mut() {
        for a in row.iter_mut() {
            *a = vshlq_n_s32::<8>(*a);
        }
    }
    P::conv_onto(acc, kgroups, low, weights)
}

/// `sdot` sums added to `acc` (see [`Products::conv_onto`]).
#[inline(always)]
unsafe fn conv_accumulate_onto(
    mut acc: [[int32x4_t; CONV_NV]; CONV_MR],
    groups: usize,
    group_stride: usize,
    taps: &[usize],
    panel: *const u8,
    weights: *const u8,
) -> [[int32x4_t; CONV_NV]; CONV_MR] {
    let mut w = weights as *const i8;
    for g in 0..groups {
        let base = panel.add(g * group_stride) as *const i8;
        let mut step = |t: usize| {
            let p = base.add(t);
            let a = [vld1q_s8(p), vld1q_s8(p.add(16)), vld1q_s8(p.add(32))];
            let (w0, w1) = (vld1q_s8(w), vld1q_s8(w.add(16)));
            for v in 0..CONV_NV {
                acc[0][v] = sdot_lane::<0>(acc[0][v], a[v], w0);
                acc[1][v] = sdot_lane::<1>(acc[1][v], a[v], w0);
                acc[2][v] = sdot_lane::<2>(acc[2][v], a[v], w0);
                acc[3][v] = sdot_lane::<3>(acc[3][v], a[v], w0);
                acc[4][v] = sdot_lane::<0>(acc[4][v], a[v], w1);
                acc[5][v] = sdot_lane::<1>(acc[5][v], a[v], w1);
                acc[6][v] = sdot_lane::<2>(acc[6][v], a[v], w1);
                acc[7][v] = sdot_lane::<3>(acc[7][v], a[v], w1);
            }
            w = w.add(4 * CONV_MR);
        };
        // Four k-groups per trip: two loads of offsets and one loop test per 96 `sdot`s (one
        // k-group per trip, the loop's bookkeeping was 4 of its 7 non-`sdot` instructions).
        let quads = taps.chunks_exact(4);
        let rest = quads.remainder();
        for quad in quads {
            step(quad[0]);
            step(quad[1]);
            step(quad[2]);
            step(quad[3]);
        }
        for &t in rest {
            step(t);
        }
    }
    acc
}

/// `sdot` sums of the matrix product (see [`Products::linear`]); each row register's 4
/// k-groups are used lane by lane.
#[inline(always)]
unsafe fn linear_accumulate(
    kgroups: usize,
    weights: *const u8,
    rows: &[*const u8; LINEAR_MR],
) -> [[int32x4_t; LINEAR_NV]; LINEAR_MR] {
    let mut acc = [[vdupq_n_s32(0); LINEAR_NV]; LINEAR_MR];
    let mut w = weights as *const i8;
    let step = 4 * LINEAR_NR;
    for i in 0..kgroups / 4 {
        let a: [int8x16_t; LINEAR_MR] =
            std::array::from_fn(|r| vld1q_s8(rows[r].add(16 * i) as *const i8));
        linear_step::<0>(&mut acc, &a, w);
        linear_step::<1>(&mut acc, &a, w.add(step));
        linear_step::<2>(&mut acc, &a, w.add(2 * step));
        linear_step::<3>(&mut acc, &a, w.add(3 * step));
        w = w.add(4 * step);
    }
    acc
}

/// One k-group (lane L of the row registers) against the 16 columns at `w`.
#[inline(always)]
unsafe fn linear_step<const L: i32>(
    acc: &mut [[int32x4_t; LINEAR_NV]; LINEAR_MR],
    a: &[int8x16_t; LINEAR_MR],
    w: *const i8,
) {
    let b: [int8x16_t; LINEAR_NV] = std::array::from_fn(|v| vld1q_s8(w.add(16 * v)));
    for r in 0..LINEAR_MR {
        for v in 0..LINEAR_NV {
            acc[r][v] = sdot_lane::<L>(acc[r][v], b[v], a[r]);
        }
    }
}

/// `(acc - correction) * scale + bias` as f32: the reference's `(acc as f32).mul_add(s, b)`
/// (round-to-nearest conversion, one fused multiply-add), so the results are bit-identical.
#[inline(always)]
pub unsafe fn dequantize(
    acc: int32x4_t,
    correction: int32x4_t,
    scale: float32x4_t,
    bias: float32x4_t,
) -> float32x4_t {
    vfmaq_f32(bias, vcvtq_f32_s32(vsubq_s32(acc, correction)), scale)
}

/// The epilogue of a block of all 8 channels on a tile whose every vector stores its 4 lanes
/// (most tiles): straight-line code, so that the 24 accumulators stay in registers instead of
/// going through the stack, and no lane mask is tested.
pub(crate) struct FullBlock<'a> {
    pub corrections: &'a [i32; CONV_MR],
    pub scales: &'a [f32; CONV_MR],
    pub biases: &'a [f32; CONV_MR],
}

impl FullBlock<'_> {
    /// Channel m's vector v goes to `dst + m * plane + offsets[v]`.
    #[inline(always)]
    pub unsafe fn store<const RELU: bool>(
        &self,
        acc: &[[int32x4_t; CONV_NV]; CONV_MR],
        dst: *mut f32,
        plane: usize,
        offsets: [usize; CONV_NV],
    ) {
        for (m, row) in acc.iter().enumerate() {
            let corr = vdupq_n_s32(self.corrections[m]);
            let scale = vdupq_n_f32(self.scales[m]);
            let bias = vdupq_n_f32(self.biases[m]);
            let channel = dst.add(m * plane);
            for (&a, &off) in row.iter().zip(&offsets) {
                let y = dequantize(a, corr, scale, bias);
                vst1q_f32(channel.add(off), if RELU { relu(y) } else { y });
            }
        }
    }
}

/// max(0, y) with the reference's `f32::max` semantics (a NaN gives 0), as `vpmaxps` does on x86.
#[inline(always)]
pub unsafe fn relu(y: float32x4_t) -> float32x4_t {
    vmaxnmq_f32(y, vdupq_n_f32(0.0))
}

/// Stores the lanes selected by `mask` (bit i = lane i) contiguously at `dst`: one store for a
/// full vector, lane by lane for the few that straddle padding columns or the end of a row.
#[inline(always)]
pub unsafe fn store_selected(dst: *mut f32, mask: u16, v: float32x4_t) {
    if mask & 0xf == 0xf {
        vst1q_f32(dst, v);
        return;
    }
    let mut lanes = [0f32; LANES];
    vst1q_f32(lanes.as_mut_ptr(), v);
    let mut next = 0;
    for (i, &x) in lanes.iter().enumerate() {
        if (mask >> i) & 1 != 0 {
            *dst.add(next) = x;
            next += 1;
        }
    }
}

/// The constants of [`quantize16_signed`] for an 8-bit quantization (ceiling 255).
#[derive(Clone, Copy)]
struct Codes8 {
    scale: float32x4_t,
    /// floor - zero point, where x / scale is clamped before rounding.
    low: float32x4_t,
    zero_point: int16x8_t,
    floor: uint8x16_t,
}

impl Codes8 {
    #[inline(always)]
    unsafe fn new(q: &ActivationQuant) -> Self {
        debug_assert!(q.ceiling == 255 && (0..=255).contains(&q.floor));
        Codes8 {
            scale: vdupq_n_f32(q.scale),
            low: vdupq_n_f32((q.floor - q.zero_point) as f32),
            zero_point: vdupq_n_s16(q.zero_point as i16),
            floor: vdupq_n_u8(q.floor as u8),
        }
    }
}

/// 16 floats at `src` -> 16 signed codes (u8 code - 128, as bytes): the reference's
/// clamp(round_half_even(x / scale) + zero point, floor, 255) with the rounding and the
/// conversion in one `fcvtns` and the clamp in saturating narrows. The same codes: the floor
/// applied before rounding (floor - zero point is an integer, and rounding is monotone) is the
/// floor after, and a NaN becomes the floor as in the reference (`vmaxnm`); the saturations
/// only clip values far outside 0..=255.
#[inline(always)]
unsafe fn quantize16_signed(src: *const f32, c: Codes8) -> uint8x16_t {
    let q = |i: usize| {
        vcvtnq_s32_f32(vmaxnmq_f32(vdivq_f32(vld1q_f32(src.add(4 * i)), c.scale), c.low))
    };
    let low = vqaddq_s16(vqmovn_high_s32(vqmovn_s32(q(0)), q(1)), c.zero_point);
    let high = vqaddq_s16(vqmovn_high_s32(vqmovn_s32(q(2)), q(3)), c.zero_point);
    let codes = vmaxq_u8(vqmovun_high_s16(vqmovun_s16(low), high), c.floor);
    veorq_u8(codes, vdupq_n_u8(0x80))
}

/// Quantizes 4 channel rows of `len` pixels into 16-bit codes and writes them as two byte
/// planes, 4 bytes per pixel (channel c at byte c) in each: the codes' high bytes (signed) at
/// `dst[0]`, their low bytes minus 128 at `dst[1]`. Missing channels get the zero code. The
/// same for each row of `span`.
#[target_feature(enable = "neon")]
pub unsafe fn quantize_interleave4_planes(
    q: &ActivationQuant,
    rows: [Option<*const f32>; 4],
    len: usize,
    span: RowSpan,
    dst: [*mut u8; 2],
) {
    let zero_bytes = Planes16::split(q.zero_code());
    let codes = Planes16 {
        scale: vdupq_n_f32(q.scale),
        zero_point: vdupq_n_s32(q.zero_point),
        low: vdupq_n_f32((q.floor - q.zero_point) as f32),
        high: vdupq_n_f32((q.ceiling - q.zero_point) as f32),
        zero_bytes: zero_bytes.map(|b| vdupq_n_u8(b)),
    };
    for i in 0..span.count {
        let (rows, dst) = span.row(rows, dst, i);
        in_chunks_of_16(&codes, rows, len, dst);
    }
}

/// Consecutive rows for one call of the quantizations below: `count` rows, the source's
/// `src_stride` floats apart, the destination's `dst_stride` bytes apart (a channel group's
/// rows of the padded grid). One call per row cost ~150 instructions of dispatch and set-up,
/// 1.5 M a frame of the tiny model (9360 rows of 10 to 320 pixels).
#[derive(Clone, Copy)]
pub struct RowSpan {
    pub count: usize,
    pub src_stride: usize,
    pub dst_stride: usize,
}

impl RowSpan {
    pub const ONE: RowSpan = RowSpan { count: 1, src_stride: 0, dst_stride: 0 };

    /// Row i's sources and destinations.
    #[inline(always)]
    unsafe fn row<const P: usize>(
        &self,
        rows: [Option<*const f32>; 4],
        dst: [*mut u8; P],
        i: usize,
    ) -> ([Option<*const f32>; 4], [*mut u8; P]) {
        (
            rows.map(|r| r.map(|p| p.add(i * self.src_stride))),
            dst.map(|d| d.add(i * self.dst_stride)),
        )
    }
}

/// The constants of a 16-bit quantization into byte planes (see `quantize_interleave4_planes`).
struct Planes16 {
    scale: float32x4_t,
    zero_point: int32x4_t,
    /// The clamp before the rounding, relative to the zero point (integers, so the same codes:
    /// see `quantize16_signed`); a NaN becomes the floor (`vmaxnm`).
    low: float32x4_t,
    high: float32x4_t,
    zero_bytes: [uint8x16_t; 2],
}

impl Planes16 {
    fn split(code: i32) -> [u8; 2] {
        [(code >> 8) as u8, code as u8 ^ 0x80]
    }

    /// 8 floats -> 8 codes as i16 lanes (the codes are within the int16 range).
    #[inline(always)]
    unsafe fn codes8(&self, p: *const f32) -> int16x8_t {
        let code4 = |p: *const f32| {
            let x = vdivq_f32(vld1q_f32(p), self.scale);
            let clamped = vminq_f32(vmaxnmq_f32(x, self.low), self.high);
            vaddq_s32(vcvtnq_s32_f32(clamped), self.zero_point)
        };
        vmovn_high_s32(vmovn_s32(code4(p)), code4(p.add(4)))
    }
}

impl Chunk16<2> for Planes16 {
    #[inline(always)]
    unsafe fn store(&self, rows: [Option<*const f32>; 4], i: usize, dst: [*mut u8; 2]) {
        let planes = |c: usize| match rows[c] {
            Some(p) => {
                let (a, b) = (self.codes8(p.add(i)), self.codes8(p.add(i + 8)));
                let high = vcombine_s8(vshrn_n_s16::<8>(a), vshrn_n_s16::<8>(b));
                let low = vcombine_s8(vmovn_s16(a), vmovn_s16(b));
                [vreinterpretq_u8_s8(high), veorq_u8(vreinterpretq_u8_s8(low), vdupq_n_u8(0x80))]
            }
            None => self.zero_bytes,
        };
        let [c0, c1, c2, c3] = [planes(0), planes(1), planes(2), planes(3)];
        for (k, d) in dst.iter().enumerate() {
            vst4q_u8(d.add(4 * i), uint8x16x4_t(c0[k], c1[k], c2[k], c3[k]));
        }
    }
}

/// Quantizes `src` into `dst` as signed codes (the `sdot` operand domain).
#[target_feature(enable = "neon")]
pub unsafe fn quantize_slice_signed(q: &ActivationQuant, src: &[f32], dst: &mut [u8]) {
    let n = src.len().min(dst.len());
    let c = Codes8::new(q);
    let whole = n - n % 16;
    for i in (0..whole).step_by(16) {
        vst1q_u8(dst.as_mut_ptr().add(i), quantize16_signed(src.as_ptr().add(i), c));
    }
    for i in whole..n {
        dst[i] = q.quantize(src[i]) ^ 0x80;
    }
}

/// Quantizes up to 4 channel rows of `len` pixels to signed codes and writes them interleaved
/// (4 bytes per pixel, channel c at byte c) to `dst`. Missing channels (`None`) get the code of
/// a float 0. The same for each row of `span`.
#[target_feature(enable = "neon")]
pub unsafe fn quantize_interleave4_signed(
    q: &ActivationQuant,
    rows: [Option<*const f32>; 4],
    len: usize,
    span: RowSpan,
    dst: *mut u8,
) {
    let codes = Signed8 { codes: Codes8::new(q), zero_code: vdupq_n_u8(q.zero() ^ 0x80) };
    for i in 0..span.count {
        let (rows, dst) = span.row(rows, [dst], i);
        in_chunks_of_16(&codes, rows, len, dst);
    }
}

/// The constants of an 8-bit quantization to signed codes.
struct Signed8 {
    codes: Codes8,
    zero_code: uint8x16_t,
}

impl Chunk16<1> for Signed8 {
    #[inline(always)]
    unsafe fn store(&self, rows: [Option<*const f32>; 4], i: usize, [dst]: [*mut u8; 1]) {
        let channel = |c: usize| match rows[c] {
            Some(p) => quantize16_signed(p.add(i), self.codes),
            None => self.zero_code,
        };
        // vst4q interleaves the four registers byte by byte: pixel j's 4 channels are adjacent.
        vst4q_u8(dst.add(4 * i), uint8x16x4_t(channel(0), channel(1), channel(2), channel(3)));
    }
}

/// 16 pixels from pixel i on of 4 channel rows, quantized into `P` destinations of 4 bytes per
/// pixel. A trait with an always-inlined method rather than a closure: called from several
/// places, a closure was left out of line (one call per chunk).
trait Chunk16<const P: usize> {
    unsafe fn store(&self, rows: [Option<*const f32>; 4], i: usize, dst: [*mut u8; P]);
}

/// All `len` pixels of 4 channel rows by chunks of 16: a row that is not a multiple of 16 ends
/// with a chunk that overlaps the one before (its pixels get the same codes twice), a row
/// shorter than 16 goes through zero-padded copies. MonoFormer's rows of 10, 20 and 40 pixels
/// went pixel by pixel past their last whole 16 (up to all of them). Rows whose 4 channels all
/// exist take a loop without the per-channel test.
#[inline(always)]
unsafe fn in_chunks_of_16<const P: usize, C: Chunk16<P>>(
    chunk: &C,
    rows: [Option<*const f32>; 4],
    len: usize,
    dst: [*mut u8; P],
) {
    if len >= 16 {
        if rows.iter().all(Option::is_some) {
            // Known `Some` here: the per-channel match folds away.
            chunks_of_row(chunk, rows.map(|r| Some(r.unwrap_unchecked())), len, dst);
        } else {
            chunks_of_row(chunk, rows, len, dst);
        }
        return;
    }
    if len == 0 {
        return;
    }
    let mut copies = [[0f32; 16]; 4];
    let mut padded = [None; 4];
    for (c, row) in rows.iter().enumerate() {
        if let Some(p) = row {
            std::ptr::copy_nonoverlapping(*p, copies[c].as_mut_ptr(), len);
            padded[c] = Some(copies[c].as_ptr());
        }
    }
    let mut out = [[0u8; 64]; P];
    chunk.store(padded, 0, std::array::from_fn(|k| out[k].as_mut_ptr()));
    for (bytes, d) in out.iter().zip(dst) {
        std::ptr::copy_nonoverlapping(bytes.as_ptr(), d, 4 * len);
    }
}

/// The chunks of a row of at least 16 pixels (see `in_chunks_of_16`).
#[inline(always)]
unsafe fn chunks_of_row<const P: usize, C: Chunk16<P>>(
    chunk: &C,
    rows: [Option<*const f32>; 4],
    len: usize,
    dst: [*mut u8; P],
) {
    let mut i = 0;
    while i + 16 <= len {
        chunk.store(rows, i, dst);
        i += 16;
    }
    if i < len {
        chunk.store(rows, len - 16, dst);
    }
}
