//! Activation quantization: f32 -> the u8 operand of the kernels.
//!
//! `vpdpbusd` multiplies unsigned by signed bytes, so activations always travel as u8: an int8
//! tensor with zero point z is the same tensor shifted by +128 with zero point z + 128. The
//! shift is exact and is undone by the zero-point correction.

/// `q = clamp(round_half_even(x / scale) + zero_point, 0, 255)` in the u8 domain (ONNX
/// QuantizeLinear, after the shift described above).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActivationQuant {
    pub scale: f32,
    /// Zero point in the u8 domain.
    pub zero_point: i32,
}

impl ActivationQuant {
    /// An ONNX int8 activation (`QuantizeLinear` with an int8 zero point).
    pub fn int8(scale: f32, zero_point: i8) -> Self {
        ActivationQuant { scale, zero_point: zero_point as i32 + 128 }
    }

    /// An ONNX uint8 activation.
    pub fn uint8(scale: f32, zero_point: u8) -> Self {
        ActivationQuant { scale, zero_point: zero_point as i32 }
    }

    pub fn check(&self) -> crate::Result<()> {
        if !(self.scale.is_finite() && self.scale > 0.0) {
            return crate::err(format!("activation scale {} is not a positive finite number", self.scale));
        }
        Ok(())
    }

    #[inline]
    pub fn quantize(&self, x: f32) -> u8 {
        ((x / self.scale).round_ties_even() + self.zero_point as f32).clamp(0.0, 255.0) as u8
    }

    /// The u8 value that a float 0 (padding) becomes.
    pub fn zero(&self) -> u8 {
        self.zero_point.clamp(0, 255) as u8
    }
}

/// Quantizes `src` into `dst` (same length), vectorised where the CPU allows.
pub fn quantize_slice(q: &ActivationQuant, src: &[f32], dst: &mut [u8], isa: crate::Isa) {
    debug_assert_eq!(src.len(), dst.len());
    #[cfg(target_arch = "x86_64")]
    if isa == crate::Isa::Avx512Vnni {
        // SAFETY: the ISA was detected at run time.
        unsafe { crate::avx512::quantize_slice(q, src, dst) };
        return;
    }
    let _ = isa;
    for (d, &s) in dst.iter_mut().zip(src) {
        *d = q.quantize(s);
    }
}
