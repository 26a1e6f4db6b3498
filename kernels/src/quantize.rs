//! Activation quantization: f32 -> the 8-bit (or 16-bit) operand of the kernels.
//!
//! `vpdpbusd` multiplies unsigned by signed bytes, so activations always travel as u8: an int8
//! tensor with zero point z is the same tensor shifted by +128 with zero point z + 128. The
//! shift is exact and is undone by the zero-point correction.
//!
//! `sdot` (aarch64) multiplies signed by signed bytes, so the NEON kernels take the u8 code
//! minus 128 (one XOR of the top bit) and subtract (z - 128) x sum(w) instead of z x sum(w): the
//! same i32 accumulator, term for term. The alternative, `udot` with weights offset by +128,
//! would need a correction that depends on each output pixel's activation sum; this one stays a
//! per-channel constant folded at load.
//!
//! 16-bit activations (ONNX int16 QuantizeLinear, for the few layers whose 8-bit activation
//! costs most accuracy) keep their signed codes as they are: only AVX2's 16-bit word kernel and
//! the reference multiply them (see `conv`).

/// `q = clamp(round_half_even(x / scale) + zero_point, floor, ceiling)`: for 8-bit codes in the
/// u8 domain, 0..=255 (ONNX QuantizeLinear, after the shift described above); for 16-bit codes
/// the int16 range.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActivationQuant {
    pub scale: f32,
    /// Zero point in the code domain (u8 for 8-bit codes).
    pub zero_point: i32,
    /// Lowest code: the domain's lowest, or the zero point for a ReLU before the quantization
    /// (monotone, so `quantize(max(x, 0)) = max(quantize(x), zero_point)`).
    pub floor: i32,
    /// Highest code: 255, or 32767 for 16-bit codes.
    pub ceiling: i32,
}

/// The int16 code range.
const WIDE: (i32, i32) = (i16::MIN as i32, i16::MAX as i32);

impl ActivationQuant {
    /// An ONNX int8 activation (`QuantizeLinear` with an int8 zero point).
    pub fn int8(scale: f32, zero_point: i8) -> Self {
        ActivationQuant { scale, zero_point: zero_point as i32 + 128, floor: 0, ceiling: 255 }
    }

    /// An ONNX uint8 activation.
    pub fn uint8(scale: f32, zero_point: u8) -> Self {
        ActivationQuant { scale, zero_point: zero_point as i32, floor: 0, ceiling: 255 }
    }

    /// An ONNX int16 activation: signed 16-bit codes, unshifted.
    pub fn int16(scale: f32, zero_point: i16) -> Self {
        ActivationQuant { scale, zero_point: zero_point as i32, floor: WIDE.0, ceiling: WIDE.1 }
    }

    /// True for 16-bit codes.
    pub fn is_wide(&self) -> bool {
        self.ceiling > 255
    }

    /// The lowest code of the domain (before any ReLU floor).
    pub fn lowest(&self) -> i32 {
        if self.is_wide() {
            WIDE.0
        } else {
            0
        }
    }

    pub fn check(&self) -> crate::Result<()> {
        if !(self.scale.is_finite() && self.scale > 0.0) {
            return crate::err(format!(
                "activation scale {} is not a positive finite number",
                self.scale
            ));
        }
        Ok(())
    }

    /// The same quantization of `max(x, 0)`: a ReLU folded into the step after it.
    pub fn after_relu(self) -> Self {
        ActivationQuant { floor: self.zero_point.clamp(self.lowest(), self.ceiling), ..self }
    }

    /// The 8-bit code of `x`. NaN becomes the floor code, as in the vector paths.
    #[inline]
    pub fn quantize(&self, x: f32) -> u8 {
        debug_assert!(!self.is_wide(), "8-bit quantization of a 16-bit activation");
        self.code(x) as u8
    }

    /// The code of `x` in the quantization's own range (8 or 16 bits).
    #[inline]
    pub fn code(&self, x: f32) -> i32 {
        ((x / self.scale).round_ties_even() + self.zero_point as f32)
            .max(self.floor as f32)
            .min(self.ceiling as f32) as i32
    }

    /// 1 / scale, correctly rounded: the vector kernels' quotient starts from it.
    #[inline]
    pub fn reciprocal(&self) -> f32 {
        1.0 / self.scale
    }

    /// The u8 value that a float 0 (padding) becomes.
    pub fn zero(&self) -> u8 {
        self.zero_point.clamp(0, 255) as u8
    }

    /// The code that a float 0 (padding) becomes, in the quantization's own range.
    pub fn zero_code(&self) -> i32 {
        self.zero_point.clamp(self.lowest(), self.ceiling)
    }

    /// The zero point relative to the codes `isa`'s kernels multiply (see the module comment).
    pub(crate) fn kernel_zero_point(&self, isa: crate::Isa) -> i32 {
        self.zero_point - code_offset(isa) as i32
    }

    /// The padding code in `isa`'s operand domain.
    pub(crate) fn kernel_zero(&self, isa: crate::Isa) -> u8 {
        self.zero() ^ code_offset(isa)
    }
}

/// What the kernels of `isa` subtract from a u8 code (as an XOR of the top bit): 128 for the
/// signed x signed `sdot`, 0 for `vpdpbusd` and the reference.
fn code_offset(isa: crate::Isa) -> u8 {
    match isa {
        crate::Isa::NeonDotprod | crate::Isa::Neon => 0x80,
        _ => 0,
    }
}

/// Quantizes `src` into `dst` (same length) in `isa`'s operand domain, vectorised where the CPU
/// allows.
pub fn quantize_slice(q: &ActivationQuant, src: &[f32], dst: &mut [u8], isa: crate::Isa) {
    debug_assert_eq!(src.len(), dst.len());
    #[cfg(target_arch = "x86_64")]
    if matches!(isa, crate::Isa::Avx512Vnni | crate::Isa::Amx) {
        // SAFETY: the ISA was detected at run time.
        unsafe { crate::avx512::quantize_slice(q, src, dst) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if matches!(isa, crate::Isa::Avx2Vnni | crate::Isa::Avx2) {
        // SAFETY: the ISA (AVX2 + FMA at least) was detected at run time.
        unsafe { crate::avx2::quantize_slice(q, src, dst) };
        return;
    }
    #[cfg(target_arch = "aarch64")]
    if isa.is_neon() {
        // SAFETY: NEON is baseline on aarch64.
        unsafe { crate::neon::quantize_slice_signed(q, src, dst) };
        return;
    }
    let flip = code_offset(isa);
    for (d, &s) in dst.iter_mut().zip(src) {
        *d = q.quantize(s) ^ flip;
    }
}

/// `DequantizeLinear(QuantizeLinear(x))` with one scale and zero point: every value rounded to
/// its code and back, `(q - zero_point) * scale`, as the ONNX definition computes it (tract's
/// float path multiplies by 1 / scale instead of dividing, which moves values near a rounding
/// boundary to the next code).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FakeQuant {
    pub quant: ActivationQuant,
    pub isa: crate::Isa,
}

impl FakeQuant {
    pub fn new(quant: ActivationQuant, isa: crate::Isa) -> crate::Result<Self> {
        quant.check()?;
        isa.check()?;
        Ok(FakeQuant { quant, isa })
    }

    /// Runs on `x` into `y` (same length), chunks spread over `threads`.
    pub fn run(&self, x: &[f32], y: &mut [f32], threads: usize) -> crate::Result<()> {
        const CHUNK: usize = 4096;
        if x.len() != y.len() {
            return crate::err(format!(
                "quantize-dequantize: input has {} values, output {}",
                x.len(),
                y.len()
            ));
        }
        // Codes in the reference domain: the vector quantizers of x86 write plain u8 codes, and
        // the scalar one is used elsewhere (NEON's are offset for sdot).
        let isa = if self.isa.is_neon() { crate::Isa::Portable } else { self.isa };
        let (q, n) = (self.quant, x.len());
        let dst = crate::parallel::SharedMut(y.as_mut_ptr());
        if q.is_wide() {
            // 16-bit pairs stay only before float layers (products read them directly): plain
            // scalar code, which the compiler vectorises.
            crate::parallel::for_each(n.div_ceil(CHUNK), threads, |c| {
                let range = c * CHUNK..((c + 1) * CHUNK).min(n);
                // SAFETY: each chunk writes its own range of the output.
                let out = unsafe {
                    std::slice::from_raw_parts_mut(dst.ptr().add(range.start), range.len())
                };
                for (o, &v) in out.iter_mut().zip(&x[range]) {
                    *o = (q.code(v) - q.zero_point) as f32 * q.scale;
                }
            });
            return Ok(());
        }
        crate::parallel::for_each(n.div_ceil(CHUNK), threads, |c| {
            let range = c * CHUNK..((c + 1) * CHUNK).min(n);
            let mut codes = [0u8; CHUNK];
            let codes = &mut codes[..range.len()];
            quantize_slice(&q, &x[range.clone()], codes, isa);
            // SAFETY: each chunk writes its own range of the output.
            let out =
                unsafe { std::slice::from_raw_parts_mut(dst.ptr().add(range.start), range.len()) };
            for (o, &code) in out.iter_mut().zip(codes.iter()) {
                *o = (code as i32 - q.zero_point) as f32 * q.scale;
            }
        });
        Ok(())
    }
}
