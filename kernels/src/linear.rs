//! Quantized matrix product with a constant weight: `y[m][n] = x[m][:] . W[:][n] + b[n]`, the
//! ONNX `MatMul(DQ(Q(x)), DQ(W))` (+ bias) of every transformer projection.
//!
//! The activation rows are quantized once per call (u8, K padded to a multiple of 4) and
//! broadcast 4 bytes at a time; the weight is packed at load into panels of 64 columns, each
//! k-group of a panel one run of 4 x 64 bytes.
//!
//! AVX2 packs panels of 32 columns (4 ymm vectors), the same layout at half the width.
//!
//! NEON (`sdot`) packs panels of 16 columns (4 registers) and pads K to a multiple of 16, so
//! that one 16-byte load of an activation row holds 4 k-groups whose lanes `sdot` broadcasts
//! in turn; the activations are signed codes there (see `quantize`).

use crate::aligned::{Aligned64, SharedScratch};
use crate::isa::Isa;
use crate::norm::LayerNorm;
#[cfg(target_arch = "x86_64")]
use crate::parallel::Shared;
use crate::parallel::{self, SharedMut};
use crate::quantize::{quantize_slice, ActivationQuant};
use crate::{err, Result};

/// Rows per register block of the AVX-512 kernel.
pub const MR: usize = 6;
/// 16-lane vectors of columns per register block of the AVX-512 kernel.
pub const NV: usize = 4;
/// Columns per panel of the AVX-512 kernel (and of the unused packing of the reference).
pub const NR: usize = 16 * NV;

/// 8-lane vectors of columns per panel of the AVX2 + AVX-VNNI kernel (32 columns).
pub const AVX2_NV: usize = 4;
/// Columns per panel of the AVX2 + AVX-VNNI kernel.
pub const AVX2_NR: usize = 8 * AVX2_NV;
/// Rows per register block of the AVX2 + AVX-VNNI kernel: 2 x 4 accumulators, the 4 weight
/// vectors and a broadcast fit the 16 ymm registers without spilling (3 rows spill, and ran
/// ~35% slower).
pub const AVX2_VNNI_MR: usize = 2;
/// The AVX2 kernel without VNNI works on 16-bit words (two k per 32-bit word, see `avx2`):
/// 4 rows x 3 vectors of 8 columns are 12 accumulators, with the 3 weight vectors and the
/// broadcast 16 ymm registers.
pub const AVX2_WORDS_MR: usize = 6;
pub const AVX2_WORDS_NV: usize = 2;
pub const AVX2_WORDS_NR: usize = 8 * AVX2_WORDS_NV;

/// Rows and columns per register block of the AMX kernel (2 x 2 tiles of 16 x 16).
pub const AMX_BLOCK: usize = 32;

/// (columns per panel, K alignment) of `isa`'s packed weight.
fn packing(isa: Isa) -> (usize, usize) {
    match isa {
        #[cfg(target_arch = "aarch64")]
        Isa::NeonDotprod | Isa::Neon => (crate::neon::LINEAR_NR, crate::neon::LINEAR_K_ALIGN),
        // Two 16-column B tiles; K in whole 64-byte tile rows.
        Isa::Amx => (AMX_BLOCK, crate::amx::ROW_BYTES),
        Isa::Avx2Vnni => (AVX2_NR, 4),
        // Two k per 32-bit word of 16-bit values.
        Isa::Avx2 => (AVX2_WORDS_NR, 2),
        _ => (NR, 4),
    }
}

/// Bytes of packed weight per (k-group, column): four bytes, or in the AVX2 family without
/// VNNI a pair (two k), sign-extended to 16 bits as the kernel loads it.
pub(crate) fn weight_word_bytes(isa: Isa) -> usize {
    if isa == Isa::Avx2 {
        2
    } else {
        4
    }
}

/// Bytes per activation code and k per 4-byte group: 16-bit codes, two k per word, in the
/// widened AVX2 family; bytes, four k per word, elsewhere.
pub(crate) fn code_layout(isa: Isa) -> (usize, usize) {
    if isa == Isa::Avx2 {
        (2, 2)
    } else {
        (1, 4)
    }
}

#[derive(Debug, Clone)]
pub struct QLinear {
    pub(crate) k: usize,
    pub(crate) n: usize,
    /// K rounded up to the kernel's alignment (4 or 16).
    pub(crate) kp: usize,
    /// Columns per packed panel.
    pub(crate) nr: usize,
    pub(crate) act: ActivationQuant,
    pub(crate) isa: Isa,
    /// [K][N] for the reference path (the portable family); empty for the vector families.
    pub(crate) weights: Vec<i8>,
    /// [panel][k-group][nr][4]; AMX: [16-column block][k-step][16 k-groups][16][4], one B tile
    /// per (block, k-step).
    pub(crate) packed: Aligned64,
    /// Per column, padded to whole panels: zero-point corrections, scales, bias.
    pub(crate) corrections: Vec<i32>,
    pub(crate) scales: Vec<f32>,
    pub(crate) bias: Vec<f32>,
    /// GELU after the bias (a transformer MLP's fc1): in the AMX and AVX-512 epilogues, as a
    /// pass over the output elsewhere.
    pub(crate) gelu: bool,
    /// The quantized rows of the last call, reused by the next one.
    pub(crate) rows: SharedScratch,
    /// No weight code is -128 (see `QConv2d::pairs_fit_i16`).
    pub(crate) pairs_fit_i16: bool,
    /// AVX2 without VNNI and weights within +-32: AVX-VNNI's byte layout with the paired
    /// `vpmaddubsw` step (see `QConv2d::byte_step`).
    pub(crate) byte_step: bool,
    /// Every weight code within +-32 (see `QConv2d::six_bit_weights`).
    pub(crate) six_bit_weights: bool,
    /// A layer norm of each input row, done while the row is quantized (a transformer's
    /// `fc1(norm2(x))`: the normalised tensor is never written).
    pub(crate) input_norm: Option<LayerNorm>,
}

/// `out += residual` (after the kernel, where the epilogue does not add it).
fn add_in_place(out: &mut [f32], residual: Option<&[f32]>) {
    if let Some(r) = residual {
        for (o, &r) in out.iter_mut().zip(r) {
            *o += r;
        }
    }
}

impl QLinear {
    /// Applies the exact GELU to the output: the activation that followed the product.
    pub fn with_gelu(mut self, gelu: bool) -> Self {
        self.gelu = gelu;
        self
    }

    /// Normalises each input row by `norm` (over K) before quantizing it, on this product's
    /// kernel family.
    pub fn with_input_layer_norm(mut self, mut norm: LayerNorm) -> Result<Self> {
        if norm.cols != self.k {
            return err(format!(
                "a layer norm over {} columns cannot feed a product with K = {}",
                norm.cols, self.k
            ));
        }
        norm.isa = self.isa;
        self.input_norm = Some(norm);
        Ok(self)
    }

    /// What this product's family fuses into its epilogue (see `Isa::matmul_epilogue`).
    pub fn epilogue(&self) -> crate::isa::Epilogue {
        self.isa.matmul_epilogue()
    }

    /// `weights` is [K][N] int8 (symmetric); `weight_scales` has N entries or one.
    pub fn new(
        k: usize,
        n: usize,
        act: ActivationQuant,
        weights: Vec<i8>,
        weight_scales: &[f32],
        bias: Option<&[f32]>,
        isa: Isa,
    ) -> Result<Self> {
        act.check()?;
        if act.is_wide() {
            return err("16-bit activations run on convolutions only, not matrix products");
        }
        if !isa.is_supported() {
            return err(format!("the {} kernels do not run on this CPU", isa.name()));
        }
        if k == 0 || n == 0 {
            return err(format!("empty matrix product {k}x{n}"));
        }
        if weights.len() != k * n {
            return err(format!("weight has {} values, expected {k}x{n}", weights.len()));
        }
        // AMX needs K of at least two tile rows to beat AVX-512 (one k-step leaves the product
        // dominated by the tile store and epilogue).
        let isa =
            if isa == Isa::Amx && k < 2 * crate::amx::ROW_BYTES { Isa::Avx512Vnni } else { isa };
        let six_bit_weights = crate::conv::fits_byte_step(&weights);
        let byte_step = isa == Isa::Avx2 && six_bit_weights;
        let layout = if byte_step { Isa::Avx2Vnni } else { isa };
        let (nr, k_align) = packing(layout);
        let kp = k.div_ceil(k_align) * k_align;
        let panels = n.div_ceil(nr);
        let mut scales = crate::conv::expand_scales(weight_scales, n, act.scale, "weight scale")?;
        scales.resize(panels * nr, 0.0);
        let mut bias = match bias {
            Some(b) if b.len() == n => b.to_vec(),
            Some(b) => return err(format!("bias has {} values, expected {n}", b.len())),
            None => vec![0.0; n],
        };
        bias.resize(panels * nr, 0.0);
        let group_k = code_layout(layout).1;
        let kgroups = kp / group_k;
        let word_bytes = weight_word_bytes(layout);
        let mut packed = vec![0u8; panels * kgroups * nr * word_bytes];
        let mut corrections = vec![0i32; panels * nr];
        for kk in 0..k {
            for col in 0..n {
                let w = weights[kk * n + col];
                corrections[col] += w as i32;
                if isa == Isa::Amx {
                    let ksteps = kp / crate::amx::ROW_BYTES;
                    let (b, c, s, g) = (
                        col / 16,
                        col % 16,
                        kk / crate::amx::ROW_BYTES,
                        kk % crate::amx::ROW_BYTES / 4,
                    );
                    packed[((b * ksteps + s) * 16 + g) * 64 + c * 4 + kk % 4] = w as u8;
                } else {
                    let (p, c) = (col / nr, col % nr);
                    packed[((p * kgroups + kk / group_k) * nr + c) * word_bytes + kk % group_k] =
                        w as u8;
                }
            }
        }
        let pairs_fit_i16 = !weights.contains(&i8::MIN);
        let zero_point = act.kernel_zero_point(layout);
        for c in corrections.iter_mut() {
            *c *= zero_point;
        }
        // One copy of the weights stays: the packed panels for a vector family, the plain
        // matrix for the reference (a hybrid's linear layers hold ~85 MB of int8 weights).
        let (weights, packed) = if isa.is_fast() {
            (Vec::new(), Aligned64::from(&packed[..]))
        } else {
            (weights, Aligned64::default())
        };
        Ok(QLinear {
            k,
            n,
            kp,
            nr,
            act,
            isa,
            weights,
            packed,
            corrections,
            scales,
            bias,
            gelu: false,
            rows: SharedScratch::default(),
            pairs_fit_i16,
            byte_step,
            six_bit_weights,
            input_norm: None,
        })
    }

    pub fn k(&self) -> usize {
        self.k
    }

    pub fn n(&self) -> usize {
        self.n
    }

    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// The family's kernel, then what it fuses: `_gelu` in the epilogue, `_then_gelu` as a pass.
    pub fn kernel_name(&self) -> String {
        let gelu = match (self.gelu, self.epilogue().gelu) {
            (false, _) => "",
            (true, true) => "_gelu",
            (true, false) => "_then_gelu",
        };
        let norm = if self.input_norm.is_some() { "_on_layer_norm" } else { "" };
        format!("{}{gelu}{norm}", self.family_kernel_name())
    }

    fn family_kernel_name(&self) -> String {
        match self.isa {
            Isa::Amx => format!("amx_i8_matmul_{AMX_BLOCK}x{AMX_BLOCK}"),
            Isa::Avx512Vnni => format!("avx512vnni_i8_matmul_{MR}x{NR}"),
            Isa::Avx2Vnni => format!("avx2vnni_i8_matmul_{AVX2_VNNI_MR}x{AVX2_NR}"),
            Isa::Avx2 if self.byte_step => {
                format!("avx2_i8_matmul_{AVX2_VNNI_MR}x{AVX2_NR}_bytes")
            }
            Isa::Avx2 => format!("avx2_i8_matmul_{AVX2_WORDS_MR}x{AVX2_WORDS_NR}"),
            Isa::NeonDotprod => format!("neon_dotprod_i8_matmul_4x{}", self.nr),
            Isa::Neon => {
                let run = match (self.six_bit_weights, self.pairs_fit_i16) {
                    (true, _) => "_w6",
                    (false, true) => "",
                    (false, false) => "_unpaired",
                };
                format!("neon_i8_matmul_4x{}{run}", self.nr)
            }
            Isa::Portable => "portable_i8_matmul".into(),
        }
    }

    /// `x` is [M][K] row-major, `out` [M][N].
    pub fn run(&self, x: &[f32], m: usize, out: &mut [f32], threads: usize) -> Result<()> {
        self.run_adding(x, m, None, out, threads)
    }

    /// As `run`, plus `residual` ([M][N]) added to the output in the epilogue: a transformer's
    /// `x + proj(...)` without a separate pass over the three tensors.
    pub fn run_adding(
        &self,
        x: &[f32],
        m: usize,
        residual: Option<&[f32]>,
        out: &mut [f32],
        threads: usize,
    ) -> Result<()> {
        if x.len() != m * self.k {
            return err(format!("input has {} values, expected {m}x{}", x.len(), self.k));
        }
        if out.len() != m * self.n {
            return err(format!("output has {} values, expected {m}x{}", out.len(), self.n));
        }
        if let Some(r) = residual.filter(|r| r.len() != m * self.n) {
            return err(format!("residual has {} values, expected {m}x{}", r.len(), self.n));
        }
        if m == 0 {
            return Ok(());
        }
        if !self.isa.is_fast() {
            self.run_reference(x, m, out);
            add_in_place(out, residual);
            return Ok(());
        }
        // AMX loads whole 16-row tiles: the rows past m exist and are never stored. K's padding
        // is never written, so it keeps the zeros the buffer is filled with.
        let allocated = if self.isa == Isa::Amx { m.div_ceil(AMX_BLOCK) * AMX_BLOCK } else { m };
        let len = allocated * self.row_bytes();
        self.rows.with(len, &[[0; 4]], |reused| {
            self.run_quantized(x, m, residual, out, threads, reused)
        });
        Ok(())
    }

    fn run_quantized(
        &self,
        x: &[f32],
        m: usize,
        residual: Option<&[f32]>,
        out: &mut [f32],
        threads: usize,
        reused: &mut Aligned64,
    ) {
        let rows = self.quantized_rows(x, m, threads, reused);
        let dst = SharedMut(out.as_mut_ptr());
        #[cfg(target_arch = "x86_64")]
        let res = Shared::of(residual);
        // SAFETY (every arm): the ISA was detected (for AMX, also granted) when the kernel was
        // built; the buffers were sized above and in quantized_rows (AMX: whole 32-row blocks);
        // items write disjoint (row block, panel) regions.
        match self.isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Amx => self.for_each_item(m, AMX_BLOCK, threads, |p, b| unsafe {
                self.panel_amx(rows, m, p, b, res, dst)
            }),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512Vnni => self.for_each_item(m, MR, threads, |p, b| unsafe {
                self.panel_avx512(rows, m, p, b, res, dst)
            }),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2Vnni => self.for_each_item(m, AVX2_VNNI_MR, threads, |p, b| unsafe {
                self.panel_avx2_vnni(rows, m, p, b, res, dst)
            }),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 if self.byte_step => {
                self.for_each_item(m, AVX2_VNNI_MR, threads, |p, b| unsafe {
                    self.panel_avx2_byte_step(rows, m, p, b, res, dst)
                })
            }
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => self.for_each_item(m, AVX2_WORDS_MR, threads, |p, b| unsafe {
                self.panel_avx2_words(rows, m, p, b, res, dst)
            }),
            #[cfg(target_arch = "aarch64")]
            Isa::NeonDotprod => {
                self.for_each_item(m, crate::neon::LINEAR_MR, threads, |p, b| unsafe {
                    self.panel_neon_dotprod(rows, m, p, b, dst)
                })
            }
            #[cfg(target_arch = "aarch64")]
            Isa::Neon => self.for_each_item(m, crate::neon::LINEAR_MR, threads, |p, b| unsafe {
                self.panel_neon_widening(rows, m, p, b, dst)
            }),
            _ => {
                self.run_reference(x, m, out);
                add_in_place(out, residual);
                return;
            }
        }
        // (Unreachable on targets with no integer family: armv7 has only the arm above.)
        #[cfg_attr(
            not(any(target_arch = "x86_64", target_arch = "aarch64")),
            allow(unreachable_code)
        )]
        let fused = self.epilogue();
        if self.gelu && !fused.gelu {
            crate::gelu::gelu_in_place(out, threads, self.isa);
        }
        if !fused.residual {
            add_in_place(out, residual);
        }
    }

    /// The activation rows as codes in the kernel's operand domain, each padded to `kp` bytes
    /// (the padding meets zero weights), quantized in row runs over the pool: a serial pass
    /// here took a third of a ViT projection on one thread and more on two.
    fn quantized_rows<'a>(
        &self,
        x: &[f32],
        m: usize,
        threads: usize,
        reused: &'a mut Aligned64,
    ) -> &'a [u8] {
        let row_bytes = self.row_bytes();
        debug_assert_eq!(reused.len() % row_bytes, 0);
        // Runs of at least 16 K floats, so that small products do not pay for the pool.
        let rows_per_task = (16384 / self.k).max(1).max(m.div_ceil(threads.max(1) * 4));
        let dst = SharedMut(reused.as_mut_ptr());
        parallel::for_each(m.div_ceil(rows_per_task), threads, |task| {
            let mut normalized = vec![0f32; if self.input_norm.is_some() { self.k } else { 0 }];
            for r in task * rows_per_task..((task + 1) * rows_per_task).min(m) {
                let src = &x[r * self.k..(r + 1) * self.k];
                let src = match &self.input_norm {
                    Some(norm) => {
                        norm.normalize_rows(src, &mut normalized);
                        &normalized[..]
                    }
                    None => src,
                };
                #[cfg(target_arch = "x86_64")]
                if self.layout() == Isa::Avx2 {
                    // SAFETY: row r owns 16-bit codes [r kp, r kp + k) of the buffer, sized above;
                    // AVX2 + FMA were checked at construction.
                    unsafe {
                        crate::avx2::quantize_slice_words(
                            &self.act,
                            src,
                            dst.ptr().add(r * row_bytes) as *mut u16,
                        )
                    };
                    continue;
                }
                // SAFETY: row r owns bytes [r kp, r kp + k) of the buffer, sized above.
                let row =
                    unsafe { std::slice::from_raw_parts_mut(dst.ptr().add(r * row_bytes), self.k) };
                quantize_slice(&self.act, src, row, self.layout());
            }
        });
        reused
    }

    /// Calls `f(panel, row blocks)` over the pool: enough items for every thread to stay busy,
    /// each one panel x a run of blocks of `mr` rows, so items write disjoint regions.
    pub(crate) fn for_each_item(
        &self,
        m: usize,
        mr: usize,
        threads: usize,
        f: impl Fn(usize, std::ops::Range<usize>) + Sync + Send,
    ) {
        let panels = self.n.div_ceil(self.nr);
        let blocks = m.div_ceil(mr);
        let row_chunks = blocks.min((threads.max(1) * 4).div_ceil(panels)).max(1);
        let blocks_per_chunk = blocks.div_ceil(row_chunks);
        parallel::for_each(panels * row_chunks, threads, |item| {
            let (panel, chunk) = (item / row_chunks, item % row_chunks);
            let first = chunk * blocks_per_chunk;
            let last = (first + blocks_per_chunk).min(blocks);
            f(panel, first..last);
        });
    }

    /// Bytes per quantized activation row: K padded, in bytes or 16-bit codes.
    pub(crate) fn row_bytes(&self) -> usize {
        self.kp * code_layout(self.layout()).0
    }

    /// The family whose operand layout the product uses (see `QConv2d::layout`).
    pub(crate) fn layout(&self) -> Isa {
        if self.byte_step {
            Isa::Avx2Vnni
        } else {
            self.isa
        }
    }
}
