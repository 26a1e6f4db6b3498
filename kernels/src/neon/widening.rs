//! The NEON register blocks without FEAT_DotProd (Cortex-A53, A72, A73: Raspberry Pi 3 and 4,
//! most RK3399 and Allwinner boards). Each `sdot` of the dotprod kernels becomes byte products
//! widened to 16 bits (`smull`, `smull2`), a second k-group's products added into the same
//! 16-bit lanes (`smlal`, `smlal2`) and adjacent lanes summed into i32 accumulators (`sadalp`):
//! 6 instructions per 32 multiply-adds, where f32 needs 8 `fmla`. Same operands, same packing,
//! same i32 sums as `sdot`: the results are bit-identical to the dotprod family's.
//!
//! Exact: a product of two signed codes is at most 128 x 128 = 16384 in magnitude, and two of
//! them fit an i16 lane unless both are (-128) x (-128) = +16384. Symmetric weights stop at
//! -127, so that never happens; a layer with a -128 weight code (the high byte plane of 16-bit
//! weights reaches it, and so may a foreign file) takes one k-group per 16-bit lane instead
//! (`RUN` 1: 8 instructions per 32). Weights within +-32 (`calibrate --weight-bits 6`) keep
//! four k-groups in the same lanes (at most 4 x 128 x 32 = 16384) before `sadalp` (`RUN` 4:
//! 10 instructions per 64).
//!
//! The sums come out as two half vectors per 4 outputs, [o0 (k0+k1), o0 (k2+k3), o1 .., o1 ..]
//! and the same for o2, o3; one `addp` at the end gives [o0, o1, o2, o3], the `sdot` layout.
//! Two halves per accumulator double the registers, so the convolution's 8-channel block runs
//! as four passes of 2 channels (12 half accumulators each), re-reading the panel from L1.

use std::arch::aarch64::*;

use super::{KGroups, CONV_MR, CONV_NV, LINEAR_MR, LINEAR_NR, LINEAR_NV};

/// Half accumulators of one vector of 4 outputs (see the module comment).
type Halves = [int32x4_t; 2];

#[inline(always)]
unsafe fn zero_halves() -> Halves {
    [vdupq_n_s32(0); 2]
}

/// The 4 bytes of lane `L` of `v` in every lane: one channel's (or row's) k-group against a
/// vector of 4 pixels' (or columns') k-groups.
#[inline(always)]
unsafe fn broadcast<const L: i32>(v: int8x16_t) -> int8x16_t {
    vreinterpretq_s8_s32(vdupq_laneq_s32::<L>(vreinterpretq_s32_s8(v)))
}

/// `acc += a . b` for one k-group, one product per 16-bit lane.
#[inline(always)]
unsafe fn single(acc: &mut Halves, a: int8x16_t, b: int8x16_t) {
    acc[0] = vpadalq_s16(acc[0], vmull_s8(vget_low_s8(a), vget_low_s8(b)));
    acc[1] = vpadalq_s16(acc[1], vmull_high_s8(a, b));
}

/// `acc += a0 . b0 + a1 . b1` for two k-groups: with `RUN` >= 2, both products in one 16-bit
/// lane.
#[inline(always)]
unsafe fn pair<const RUN: usize>(
    acc: &mut Halves,
    (a0, b0): (int8x16_t, int8x16_t),
    (a1, b1): (int8x16_t, int8x16_t),
) {
    if RUN >= 2 {
        let low = vmull_s8(vget_low_s8(a0), vget_low_s8(b0));
        let low = vmlal_s8(low, vget_low_s8(a1), vget_low_s8(b1));
        let high = vmlal_high_s8(vmull_high_s8(a0, b0), a1, b1);
        acc[0] = vpadalq_s16(acc[0], low);
        acc[1] = vpadalq_s16(acc[1], high);
    } else {
        single(acc, a0, b0);
        single(acc, a1, b1);
    }
}

/// `acc += sum_j a[j] . b[j]` for four k-groups, all products in one 16-bit lane (weights
/// within +-32).
#[inline(always)]
unsafe fn quad(acc: &mut Halves, a: &[int8x16_t; 4], b: &[int8x16_t; 4]) {
    let mut low = vmull_s8(vget_low_s8(a[0]), vget_low_s8(b[0]));
    let mut high = vmull_high_s8(a[0], b[0]);
    for j in 1..4 {
        low = vmlal_s8(low, vget_low_s8(a[j]), vget_low_s8(b[j]));
        high = vmlal_high_s8(high, a[j], b[j]);
    }
    acc[0] = vpadalq_s16(acc[0], low);
    acc[1] = vpadalq_s16(acc[1], high);
}

/// [o0, o1, o2, o3] from the two half accumulators.
#[inline(always)]
unsafe fn reduce(h: &Halves) -> int32x4_t {
    vpaddq_s32(h[0], h[1])
}

/// The dotprod family's `conv_accumulate_onto` without `sdot`: the same k-groups in order,
/// 3 activation vectors at each of `kgroups.offsets` from `panel`, 32 bytes of weights per
/// k-group from `weights`. Passes whose two channels do not exist (a last block narrower than
/// 8) are skipped.
#[inline(always)]
pub(super) unsafe fn conv_accumulate_onto<const RUN: usize>(
    mut acc: [[int32x4_t; CONV_NV]; CONV_MR],
    kgroups: &KGroups,
    panel: *const u8,
    weights: *const u8,
) -> [[int32x4_t; CONV_NV]; CONV_MR] {
    // Channels (0, 1) and (2, 3) are lanes of the k-group's first weight register, (4, 5) and
    // (6, 7) of its second.
    let (offsets, channels) = (kgroups.offsets, kgroups.channels);
    conv_channel_pair::<RUN, 0, 0, 1>(&mut acc, offsets, panel, weights);
    if channels > 2 {
        conv_channel_pair::<RUN, 0, 2, 3>(&mut acc, offsets, panel, weights);
    }
    if channels > 4 {
        conv_channel_pair::<RUN, 1, 0, 1>(&mut acc, offsets, panel, weights);
    }
    if channels > 6 {
        conv_channel_pair::<RUN, 1, 2, 3>(&mut acc, offsets, panel, weights);
    }
    acc
}

/// One pass: output channels 4R + L0 and 4R + L1 over every k-group, two k-groups per step.
#[inline(always)]
unsafe fn conv_channel_pair<const RUN: usize, const R: usize, const L0: i32, const L1: i32>(
    acc: &mut [[int32x4_t; CONV_NV]; CONV_MR],
    offsets: &[usize],
    panel: *const u8,
    weights: *const u8,
) {
    let mut halves = [[zero_halves(); CONV_NV]; 2];
    let load = |offset: usize| {
        let p = panel.add(offset) as *const i8;
        [vld1q_s8(p), vld1q_s8(p.add(16)), vld1q_s8(p.add(32))]
    };
    let mut w = weights.add(16 * R) as *const i8;
    let kg_bytes = 4 * CONV_MR;
    // Weights within +-32: four k-groups per 16-bit lane, one vector of pixels at a time (4
    // activation registers, 8 broadcasts, 12 half accumulators).
    let offsets = if RUN == 4 {
        let mut quads = offsets.chunks_exact(4);
        for q in &mut quads {
            let wq: [int8x16_t; 4] = std::array::from_fn(|j| vld1q_s8(w.add(j * kg_bytes)));
            let b0: [int8x16_t; 4] = std::array::from_fn(|j| broadcast::<L0>(wq[j]));
            let b1: [int8x16_t; 4] = std::array::from_fn(|j| broadcast::<L1>(wq[j]));
            for v in 0..CONV_NV {
                let a: [int8x16_t; 4] =
                    std::array::from_fn(|j| vld1q_s8(panel.add(q[j] + 16 * v) as *const i8));
                quad(&mut halves[0][v], &a, &b0);
                quad(&mut halves[1][v], &a, &b1);
            }
            w = w.add(4 * kg_bytes);
        }
        quads.remainder()
    } else {
        offsets
    };
    let mut pairs = offsets.chunks_exact(2);
    for pair_offsets in &mut pairs {
        let (a0, a1) = (load(pair_offsets[0]), load(pair_offsets[1]));
        // One load per k-group and a `dup` per channel: `ld1r` per channel was 2 instructions
        // more per step (it takes no offset, so each needs its address computed).
        let (w0, w1) = (vld1q_s8(w), vld1q_s8(w.add(kg_bytes)));
        let (b0, b1) = (broadcast::<L0>(w0), broadcast::<L0>(w1));
        for v in 0..CONV_NV {
            pair::<RUN>(&mut halves[0][v], (a0[v], b0), (a1[v], b1));
        }
        let (b0, b1) = (broadcast::<L1>(w0), broadcast::<L1>(w1));
        for v in 0..CONV_NV {
            pair::<RUN>(&mut halves[1][v], (a0[v], b0), (a1[v], b1));
        }
        w = w.add(2 * kg_bytes);
    }
    if let [last] = pairs.remainder() {
        let a = load(*last);
        let w0 = vld1q_s8(w);
        let (b0, b1) = (broadcast::<L0>(w0), broadcast::<L1>(w0));
        for v in 0..CONV_NV {
            single(&mut halves[0][v], a[v], b0);
            single(&mut halves[1][v], a[v], b1);
        }
    }
    for (c, lane) in [L0, L1].into_iter().enumerate() {
        let row = &mut acc[4 * R + lane as usize];
        for v in 0..CONV_NV {
            row[v] = vaddq_s32(row[v], reduce(&halves[c][v]));
        }
    }
}

/// The dotprod family's `linear_accumulate` without `sdot`: `kgroups` (a multiple of 4)
/// k-groups of 16 columns x 4 bytes each from `weights`, rows of 16-byte loads holding 4
/// k-groups. One row at a time (8 half accumulators), re-reading the panel's weights from L1.
#[inline(always)]
pub(super) unsafe fn linear_accumulate<const RUN: usize>(
    kgroups: usize,
    weights: *const u8,
    rows: &[*const u8; LINEAR_MR],
) -> [[int32x4_t; LINEAR_NV]; LINEAR_MR] {
    let mut out = [[vdupq_n_s32(0); LINEAR_NV]; LINEAR_MR];
    let kg_bytes = 4 * LINEAR_NR;
    for (r, row) in rows.iter().enumerate() {
        let mut halves = [zero_halves(); LINEAR_NV];
        let mut w = weights as *const i8;
        for i in 0..kgroups / 4 {
            let a = vld1q_s8(row.add(16 * i) as *const i8);
            if RUN == 4 {
                // Weights within +-32: the row register's four k-groups in one 16-bit lane.
                let b =
                    [broadcast::<0>(a), broadcast::<1>(a), broadcast::<2>(a), broadcast::<3>(a)];
                for (v, h) in halves.iter_mut().enumerate() {
                    let wv: [int8x16_t; 4] =
                        std::array::from_fn(|j| vld1q_s8(w.add(j * kg_bytes + 16 * v)));
                    quad(h, &wv, &b);
                }
            } else {
                linear_pair::<RUN, 0, 1>(&mut halves, a, w, kg_bytes);
                linear_pair::<RUN, 2, 3>(&mut halves, a, w.add(2 * kg_bytes), kg_bytes);
            }
            w = w.add(4 * kg_bytes);
        }
        out[r] = std::array::from_fn(|v| reduce(&halves[v]));
    }
    out
}

/// k-groups L0 and L1 of the row register `a` against their 16 columns at `w` and
/// `w + kg_bytes`.
#[inline(always)]
unsafe fn linear_pair<const RUN: usize, const L0: i32, const L1: i32>(
    halves: &mut [Halves; LINEAR_NV],
    a: int8x16_t,
    w: *const i8,
    kg_bytes: usize,
) {
    let (a0, a1) = (broadcast::<L0>(a), broadcast::<L1>(a));
    for (v, h) in halves.iter_mut().enumerate() {
        let (b0, b1) = (vld1q_s8(w.add(16 * v)), vld1q_s8(w.add(kg_bytes + 16 * v)));
        pair::<RUN>(h, (b0, a0), (b1, a1));
    }
}
