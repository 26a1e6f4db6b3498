//! Intel AMX-INT8 primitives (Sapphire Rapids and later): the 2 x 2 block of 16 x 16 i32 tile
//! accumulators that the convolution and the matrix product share, and the process-level
//! set-up AMX needs. The quantization and the dequantising epilogue stay on AVX-512
//! (`crate::avx512`), which every AMX CPU has.
//!
//! One `tdpbusd` multiplies a 16 x 64-byte tile by a 16 x 64-byte tile held in
//! "VNNI" order (16 rows of k-groups, each 16 columns x 4 bytes) into 16 x 16 i32: 16384
//! multiply-adds, 256x one `vpdpbusd`. The products and i32 sums are the same as `vpdpbusd`'s,
//! so the results stay bit-identical to the reference.
//!
//! Tile registers: tmm0..tmm3 accumulate C[i][j] (tmm 2i + j), tmm4/tmm5 hold the A operands of
//! rows 0-15 / 16-31, tmm6/tmm7 the B operands of columns 0-15 / 16-31. The registers are not
//! known to the compiler, so every use is inside this module's `asm!` blocks and a [`Tiles`]
//! guard brackets them on each thread. Stable Rust has no AMX intrinsics, hence `asm!`.
//! The tile geometry (and so the packed layouts' arithmetic) is portable; the instructions are
//! x86_64 only.

/// The matrix-product epilogue: the AVX-512 epilogue after the tile store: GELU and the residual there.
#[cfg(target_arch = "x86_64")]
pub(crate) const MATMUL_EPILOGUE: crate::isa::Epilogue =
    crate::isa::Epilogue { gelu: true, residual: true };

#[cfg(target_arch = "x86_64")]
pub(crate) mod attention;
#[cfg(target_arch = "x86_64")]
mod conv;
#[cfg(target_arch = "x86_64")]
mod linear;

#[cfg(target_arch = "x86_64")]
use std::arch::asm;
#[cfg(target_arch = "x86_64")]
use std::sync::OnceLock;

/// Bytes of one tile row and the rows of a full tile.
pub const ROW_BYTES: usize = 64;
pub const TILE_ROWS: usize = 16;

/// The tile palette (`ldtilecfg`'s 64-byte operand).
#[cfg(target_arch = "x86_64")]
#[repr(C, align(64))]
struct TileConfig {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

/// Loads a palette-1 configuration of tiles tmm0..tmm7 on this thread: tile t has `rows[t]`
/// rows of `colsb[t]` bytes. Shared by every tile kernel (int8 here, bf16 attention).
///
/// # Safety
/// [`available`] must have returned true; every tile at most 16 rows x 64 bytes.
#[cfg(target_arch = "x86_64")]
pub(crate) unsafe fn load_tile_config(rows: [u8; 8], colsb: [u16; 8]) {
    let mut cfg =
        TileConfig { palette: 1, start_row: 0, reserved: [0; 14], colsb: [0; 16], rows: [0; 16] };
    cfg.rows[..8].copy_from_slice(&rows);
    cfg.colsb[..8].copy_from_slice(&colsb);
    asm!("ldtilecfg [{}]", in(reg) &cfg, options(nostack, readonly, preserves_flags));
}

/// Releases this thread's tile state (its later context switches are cheap again).
///
/// # Safety
/// A configuration was loaded by [`load_tile_config`] on this thread.
#[cfg(target_arch = "x86_64")]
pub(crate) unsafe fn release_tiles() {
    asm!("tilerelease", options(nostack, nomem, preserves_flags));
}

/// True when the CPU has AMX-TILE and AMX-INT8 and Linux lets this process use the tile data
/// (`arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`: without it the first tile load
/// faults). Asked once per process; the grant covers every thread.
#[cfg(target_arch = "x86_64")]
pub fn available() -> bool {
    static GRANTED: OnceLock<bool> = OnceLock::new();
    *GRANTED.get_or_init(|| {
        let leaf7 = std::arch::x86_64::__cpuid_count(7, 0);
        let (amx_tile, amx_int8) = (leaf7.edx & (1 << 24) != 0, leaf7.edx & (1 << 25) != 0);
        amx_tile && amx_int8 && request_tile_data()
    })
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn request_tile_data() -> bool {
    const SYS_ARCH_PRCTL: i64 = 158;
    const ARCH_REQ_XCOMP_PERM: i64 = 0x1023;
    const XFEATURE_XTILEDATA: i64 = 18;
    let ret: i64;
    // SAFETY: a plain system call; it reads no memory of ours. Kernels without AMX support
    // answer with an error code.
    unsafe {
        asm!(
            "syscall",
            inlateout("rax") SYS_ARCH_PRCTL => ret,
            in("rdi") ARCH_REQ_XCOMP_PERM,
            in("rsi") XFEATURE_XTILEDATA,
            lateout("rcx") _,
            lateout("r11") _,
            options(nostack)
        );
    }
    ret == 0
}

#[cfg(all(target_arch = "x86_64", not(target_os = "linux")))]
fn request_tile_data() -> bool {
    false
}

/// The tile configuration of one kernel on the current thread: A operands of `a_bytes` per row
/// (16 rows), B operands of `b_rows` rows (64 bytes each), full 16 x 16 i32 accumulators.
/// Dropping it releases the tile state, so that the thread's later context switches are cheap
/// again.
#[cfg(target_arch = "x86_64")]
pub struct Tiles(());

#[cfg(target_arch = "x86_64")]
impl Tiles {
    /// # Safety
    /// [`available`] must have returned true. `a_bytes == 4 * b_rows`, `b_rows` in 1..=16.
    pub unsafe fn configure(b_rows: usize) -> Tiles {
        debug_assert!((1..=TILE_ROWS).contains(&b_rows));
        // tmm0-3 accumulators, tmm4-5 A operands, tmm6-7 B operands.
        let (full, a, b) = (TILE_ROWS as u8, (4 * b_rows) as u16, b_rows as u8);
        let row = ROW_BYTES as u16;
        load_tile_config(
            [full, full, full, full, full, full, b, b],
            [row, row, row, row, a, a, row, row],
        );
        Tiles(())
    }

    /// Zeroes the four accumulators.
    #[inline(always)]
    pub unsafe fn zero(&self) {
        asm!(
            "tilezero tmm0",
            "tilezero tmm1",
            "tilezero tmm2",
            "tilezero tmm3",
            options(nostack, nomem, preserves_flags)
        );
    }

    /// One k-step of the 2 x 2 block with unsigned A (activations) and signed B (weights):
    /// `C[i][j] += A_i . B_j`. Operand rows are `a_stride` / `b_stride` bytes apart.
    #[inline(always)]
    pub unsafe fn step_unsigned_a(
        &self,
        a: [*const u8; 2],
        a_stride: usize,
        b: [*const u8; 2],
        b_stride: usize,
    ) {
        asm!(
            "tileloadd tmm4, [{a0} + {as_}*1]",
            "tileloadd tmm6, [{b0} + {bs}*1]",
            "tdpbusd tmm0, tmm4, tmm6",
            "tileloadd tmm7, [{b1} + {bs}*1]",
            "tdpbusd tmm1, tmm4, tmm7",
            "tileloadd tmm5, [{a1} + {as_}*1]",
            "tdpbusd tmm2, tmm5, tmm6",
            "tdpbusd tmm3, tmm5, tmm7",
            a0 = in(reg) a[0],
            a1 = in(reg) a[1],
            b0 = in(reg) b[0],
            b1 = in(reg) b[1],
            as_ = in(reg) a_stride,
            bs = in(reg) b_stride,
            options(nostack, readonly, preserves_flags)
        );
    }

    /// Writes the accumulators to `out`: C[i][j] as 16 rows of 16 i32 at `out[2i + j]`.
    #[inline(always)]
    pub unsafe fn store(&self, out: &mut Accumulators) {
        let p = out.0.as_mut_ptr() as *mut u8;
        asm!(
            "tilestored [{p} + {s}*1], tmm0",
            "tilestored [{p} + {s}*1 + 1024], tmm1",
            "tilestored [{p} + {s}*1 + 2048], tmm2",
            "tilestored [{p} + {s}*1 + 3072], tmm3",
            p = in(reg) p,
            s = in(reg) ROW_BYTES,
            options(nostack, preserves_flags)
        );
    }
}

#[cfg(target_arch = "x86_64")]
impl Drop for Tiles {
    fn drop(&mut self) {
        // SAFETY: a configuration was loaded by `configure`.
        unsafe { release_tiles() };
    }
}

/// The four 16 x 16 i32 accumulators as stored by [`Tiles::store`].
#[cfg(target_arch = "x86_64")]
#[repr(C, align(64))]
pub struct Accumulators(pub [[[i32; 16]; 16]; 4]);

#[cfg(target_arch = "x86_64")]
impl Accumulators {
    pub fn new() -> Self {
        Accumulators([[[0; 16]; 16]; 4])
    }

    /// Row `r` of C[i][j].
    #[inline(always)]
    pub fn row(&self, i: usize, j: usize, r: usize) -> *const i32 {
        self.0[2 * i + j][r].as_ptr()
    }
}

/// k-groups (4 bytes each) per k-step for `groups` k-groups in all: at most 16 (one tile row),
/// spread evenly over the fewest steps, so that padding stays below one group per step.
pub fn k_step_groups(groups: usize) -> usize {
    let steps = groups.div_ceil(TILE_ROWS).max(1);
    groups.div_ceil(steps)
}
