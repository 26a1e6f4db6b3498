//! The FMA tiles of the float convolution (`crate::float_conv`): 4 output channels x NV vectors
//! of 8 pixels in 4 x NV accumulators. Each tap loads NV input vectors once and multiplies them
//! by the 4 channels' broadcast weights (also run by the AVX-512 families: the tile is bound by
//! loads and FMAs, not by the register width).

use std::arch::x86_64::*;

use crate::float_conv::{Tile, CO_BLOCK, LANES};

/// The lanes below `valid` of a vector, as a maskload/maskstore mask.
#[inline(always)]
unsafe fn lane_mask(valid: usize) -> __m256i {
    let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    _mm256_cmpgt_epi32(_mm256_set1_epi32(valid as i32), lanes)
}

/// Where each of a tile's NV vectors is: its output (first channel of the block) and its pixels
/// that exist (1-8), with their mask.
struct Vectors<const NV: usize> {
    out: [*mut f32; NV],
    valid: [usize; NV],
    mask: [__m256i; NV],
}

impl<const NV: usize> Vectors<NV> {
    /// NV adjacent vectors from `t.out`, the last one holding what is left of `t.valid_pixels`.
    // Loops, not closures: a closure here is compiled without the caller's AVX2 and its
    // intrinsics become calls (12% slower tiles).
    #[inline(always)]
    unsafe fn adjacent(t: &Tile<'_>) -> Self {
        let mut out = [t.out; NV];
        let mut valid = [LANES; NV];
        for v in 0..NV {
            out[v] = t.out.add(v * LANES);
            valid[v] = LANES.min(t.valid_pixels.saturating_sub(v * LANES));
        }
        Self::at(out, valid)
    }

    #[inline(always)]
    unsafe fn at(out: [*mut f32; NV], valid: [usize; NV]) -> Self {
        let mut mask = [_mm256_setzero_si256(); NV];
        for v in 0..NV {
            mask[v] = lane_mask(valid[v]);
        }
        Vectors { out, valid, mask }
    }

    /// The tile's starting sums: the bias (first chunk), or the partial sums in the output.
    #[inline(always)]
    unsafe fn start(&self, t: &Tile<'_>) -> [[__m256; NV]; CO_BLOCK] {
        let mut acc = [[_mm256_setzero_ps(); NV]; CO_BLOCK];
        for (o, acc) in acc.iter_mut().enumerate() {
            match t.bias {
                Some(b) => *acc = [_mm256_set1_ps(b[o]); NV],
                None if o < t.valid_channels => {
                    for (v, a) in acc.iter_mut().enumerate() {
                        let at = self.out[v].add(o * t.out_plane);
                        *a = if self.valid[v] == LANES {
                            _mm256_loadu_ps(at)
                        } else {
                            _mm256_maskload_ps(at, self.mask[v])
                        };
                    }
                }
                None => {}
            }
        }
        acc
    }

    /// The tile's sums into the output (max(0, .) on the last chunk of a conv with a Relu).
    #[inline(always)]
    unsafe fn store(&self, t: &Tile<'_>, acc: &[[__m256; NV]; CO_BLOCK]) {
        let zero = _mm256_setzero_ps();
        for (o, acc) in acc.iter().enumerate().take(t.valid_channels) {
            for (v, &a) in acc.iter().enumerate() {
                let a = if t.relu { _mm256_max_ps(a, zero) } else { a };
                let at = self.out[v].add(o * t.out_plane);
                if self.valid[v] == LANES {
                    _mm256_storeu_ps(at, a);
                } else {
                    _mm256_maskstore_ps(at, self.mask[v], a);
                }
            }
        }
    }
}

/// # Safety
/// The tile's pointers cover what it reads and writes (see `FloatConv::task`); AVX2 and FMA.
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn tile<const NV: usize>(t: &Tile<'_>) {
    let vectors = Vectors::<NV>::adjacent(t);
    let mut acc = vectors.start(t);
    let taps = t.taps.len();
    for c in 0..t.channels {
        let base = t.band.add(c * t.channel_stride);
        let w = t.weights.add(c * taps * CO_BLOCK);
        for (k, &tap) in t.taps.iter().enumerate() {
            let row = base.add(tap);
            let mut x = [_mm256_setzero_ps(); NV];
            for (v, x) in x.iter_mut().enumerate() {
                *x = _mm256_loadu_ps(row.add(v * LANES));
            }
            let wk = w.add(k * CO_BLOCK);
            for (o, acc) in acc.iter_mut().enumerate() {
                let wo = _mm256_broadcast_ss(&*wk.add(o));
                for v in 0..NV {
                    acc[v] = _mm256_fmadd_ps(wo, x[v], acc[v]);
                }
            }
        }
    }
    vectors.store(t, &acc);
}

/// The 4 x 3 tile (12 accumulators, 3 input vectors, 1 broadcast weight: all 16 registers),
/// written out so that no accumulator is spilled in the loop; the same sums as `tile::<3>`.
///
/// # Safety
/// As `tile`.
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn tile_4x3(t: &Tile<'_>) {
    let vectors = Vectors::<3>::adjacent(t);
    let acc = vectors.start(t);
    let [[mut a0, mut a1, mut a2], [mut a3, mut a4, mut a5], [mut a6, mut a7, mut a8], [mut a9, mut a10, mut a11]] =
        acc;
    debug_assert!(t.channels > 0 && !t.taps.is_empty());
    // Per channel, per tap: the 3 input vectors at the tap's offset (in floats, from the
    // channel's base), then channel o's weight broadcast into 3 FMAs, for o = 0..4.
    std::arch::asm!(
        "2:",
        "xor {k:e}, {k:e}",
        "3:",
        "mov {off}, qword ptr [{taps} + 8*{k}]",
        "vmovups ymm12, ymmword ptr [{base} + 4*{off}]",
        "vmovups ymm13, ymmword ptr [{base} + 4*{off} + 32]",
        "vmovups ymm14, ymmword ptr [{base} + 4*{off} + 64]",
        "vbroadcastss ymm15, dword ptr [{w}]",
        "vfmadd231ps ymm0, ymm15, ymm12",
        "vfmadd231ps ymm1, ymm15, ymm13",
        "vfmadd231ps ymm2, ymm15, ymm14",
        "vbroadcastss ymm15, dword ptr [{w} + 4]",
        "vfmadd231ps ymm3, ymm15, ymm12",
        "vfmadd231ps ymm4, ymm15, ymm13",
        "vfmadd231ps ymm5, ymm15, ymm14",
        "vbroadcastss ymm15, dword ptr [{w} + 8]",
        "vfmadd231ps ymm6, ymm15, ymm12",
        "vfmadd231ps ymm7, ymm15, ymm13",
        "vfmadd231ps ymm8, ymm15, ymm14",
        "vbroadcastss ymm15, dword ptr [{w} + 12]",
        "vfmadd231ps ymm9, ymm15, ymm12",
        "vfmadd231ps ymm10, ymm15, ymm13",
        "vfmadd231ps ymm11, ymm15, ymm14",
        "add {w}, 16",
        "inc {k}",
        "cmp {k}, {ntaps}",
        "jne 3b",
        "add {base}, {cstride}",
        "dec {c}",
        "jnz 2b",
        base = inout(reg) t.band => _,
        w = inout(reg) t.weights => _,
        c = inout(reg) t.channels => _,
        k = out(reg) _,
        off = out(reg) _,
        taps = in(reg) t.taps.as_ptr(),
        ntaps = in(reg) t.taps.len(),
        cstride = in(reg) t.channel_stride * 4,
        inout("ymm0") a0,
        inout("ymm1") a1,
        inout("ymm2") a2,
        inout("ymm3") a3,
        inout("ymm4") a4,
        inout("ymm5") a5,
        inout("ymm6") a6,
        inout("ymm7") a7,
        inout("ymm8") a8,
        inout("ymm9") a9,
        inout("ymm10") a10,
        inout("ymm11") a11,
        out("ymm12") _,
        out("ymm13") _,
        out("ymm14") _,
        out("ymm15") _,
        options(nostack, readonly),
    );
    vectors.store(t, &[[a0, a1, a2], [a3, a4, a5], [a6, a7, a8], [a9, a10, a11]]);
}

/// One tap of the spread 4 x 3 tile: vector v's input at `{bv}` plus the tap's offset.
macro_rules! tap_4x3_spread {
    ($off:literal, $w:literal) => {
        concat!(
            "vmovups ymm12, ymmword ptr [{b0}",
            $off,
            "]\n",
            "vmovups ymm13, ymmword ptr [{b1}",
            $off,
            "]\n",
            "vmovups ymm14, ymmword ptr [{b2}",
            $off,
            "]\n",
            "vbroadcastss ymm15, dword ptr [{w} + ",
            $w,
            "]\n",
            "vfmadd231ps ymm0, ymm15, ymm12\n",
            "vfmadd231ps ymm1, ymm15, ymm13\n",
            "vfmadd231ps ymm2, ymm15, ymm14\n",
            "vbroadcastss ymm15, dword ptr [{w} + ",
            $w,
            " + 4]\n",
            "vfmadd231ps ymm3, ymm15, ymm12\n",
            "vfmadd231ps ymm4, ymm15, ymm13\n",
            "vfmadd231ps ymm5, ymm15, ymm14\n",
            "vbroadcastss ymm15, dword ptr [{w} + ",
            $w,
            " + 8]\n",
            "vfmadd231ps ymm6, ymm15, ymm12\n",
            "vfmadd231ps ymm7, ymm15, ymm13\n",
            "vfmadd231ps ymm8, ymm15, ymm14\n",
            "vbroadcastss ymm15, dword ptr [{w} + ",
            $w,
            " + 12]\n",
            "vfmadd231ps ymm9, ymm15, ymm12\n",
            "vfmadd231ps ymm10, ymm15, ymm13\n",
            "vfmadd231ps ymm11, ymm15, ymm14\n",
        )
    };
}

/// Three vectors of 8 output pixels anywhere in a task's band (the next three of its rows'
/// vectors, taken in order across row ends), for `tile_4x3_k3_spread`.
pub(crate) struct Spread3 {
    /// Each vector's input in the band, as `Tile::band` for a one-vector tile.
    pub band: [*const f32; 3],
    /// Each vector's output (first channel of the block).
    pub out: [*mut f32; 3],
    /// Each vector's pixels that exist (1-8).
    pub valid: [usize; 3],
}

/// The 4 x 3 tile of a 3x3 kernel on three vectors that need not be adjacent, with its nine
/// taps unrolled (rows at `+ {row}` and `+ 2 * {row}` bytes, columns 0, 4 and 8 bytes in: no
/// tap table, 108 FMAs per channel between two branches). Every tile of a task is a full
/// 4 x 3 one whatever the row width (40- and 80-pixel rows had 2 of every 5 or 10 vectors in
/// 4 x 2 tiles, 7% slower per multiply-add). The same sums in the same order as `tile_4x3`.
///
/// # Safety
/// As `tile`, for each of the three vectors; `t.band`, `t.out` and `t.valid_pixels` are unused;
/// the taps are those of a 3x3 kernel over rows `row_len` floats apart.
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn tile_4x3_k3_spread(t: &Tile<'_>, s: &Spread3, row_len: usize) {
    debug_assert_eq!(t.taps.len(), 9);
    let vectors = Vectors::<3>::at(s.out, s.valid);
    let acc = vectors.start(t);
    let [[mut a0, mut a1, mut a2], [mut a3, mut a4, mut a5], [mut a6, mut a7, mut a8], [mut a9, mut a10, mut a11]] =
        acc;
    std::arch::asm!(
        "2:",
        tap_4x3_spread!("", "0"),
        tap_4x3_spread!(" + 4", "16"),
        tap_4x3_spread!(" + 8", "32"),
        tap_4x3_spread!(" + {row}", "48"),
        tap_4x3_spread!(" + {row} + 4", "64"),
        tap_4x3_spread!(" + {row} + 8", "80"),
        tap_4x3_spread!(" + 2*{row}", "96"),
        tap_4x3_spread!(" + 2*{row} + 4", "112"),
        tap_4x3_spread!(" + 2*{row} + 8", "128"),
        "add {w}, 144",
        "add {b0}, {cstride}",
        "add {b1}, {cstride}",
        "add {b2}, {cstride}",
        "dec {c}",
        "jnz 2b",
        b0 = inout(reg) s.band[0] => _,
        b1 = inout(reg) s.band[1] => _,
        b2 = inout(reg) s.band[2] => _,
        w = inout(reg) t.weights => _,
        c = inout(reg) t.channels => _,
        row = in(reg) row_len * 4,
        cstride = in(reg) t.channel_stride * 4,
        inout("ymm0") a0,
        inout("ymm1") a1,
        inout("ymm2") a2,
        inout("ymm3") a3,
        inout("ymm4") a4,
        inout("ymm5") a5,
        inout("ymm6") a6,
        inout("ymm7") a7,
        inout("ymm8") a8,
        inout("ymm9") a9,
        inout("ymm10") a10,
        inout("ymm11") a11,
        out("ymm12") _,
        out("ymm13") _,
        out("ymm14") _,
        out("ymm15") _,
        options(nostack, readonly),
    );
    vectors.store(t, &[[a0, a1, a2], [a3, a4, a5], [a6, a7, a8], [a9, a10, a11]]);
}
