//! Convolution with 16-bit weights (ONNX Runtime's `QInt16` weights, and the layers that
//! `calibrate --max-drift` lifts to 16 bits instead of keeping them float), on the int8 kernels.
//!
//! Each code splits into two int8 planes, q = 256 h + l, and both planes run as one int8
//! convolution over twice the output channels: the same blocked input (one quantization, one
//! fused up-sample), every family's kernel unchanged. The output is combined in f32,
//! y = s (256 A_h + A_l) + bias, each i32 sum exact as before. The balanced split (h rounded,
//! l in [-128, 127]) exists for codes up to 32639; a code above that (h would be 128) takes
//! l = q - 256 h in [0, 255], stored as l - 128, and one extra channel of ones gives back
//! 128 x the window's code sum, shared by every output channel.

use std::cell::RefCell;

use crate::conv::{Conv2dGeometry, QConv2d};
use crate::parallel::{self, SharedMut};
use crate::resize::Bilinear;
use crate::{err, ActivationQuant, Isa, Result};

/// Largest code with a balanced split: 127 x 256 + 127.
pub const BALANCED_MAX: i16 = 32639;

thread_local! {
    /// Per-thread output of the plane channels, reused across calls (no page faults per call).
    static PLANES: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// One convolution with int16 weights, packed as two int8 planes for the kernel.
#[derive(Debug, Clone)]
pub struct QConv2dW16 {
    /// Over 2 x Co channels (high planes, then low planes) and, with `offset`, a channel of ones.
    planes: QConv2d,
    geo: Conv2dGeometry,
    /// With the channel of ones: 128 x activation scale x weight scale per output channel.
    offset: Option<Vec<f32>>,
    relu: bool,
}

impl QConv2dW16 {
    /// `weights` is [Co][Ci][kh][kw] int16 (symmetric: zero point 0); `weight_scales` has one
    /// entry per output channel or one for all.
    pub fn new(
        geo: Conv2dGeometry,
        act: ActivationQuant,
        weights: &[i16],
        weight_scales: &[f32],
        bias: Option<&[f32]>,
        isa: Isa,
    ) -> Result<Self> {
        let co = geo.out_channels;
        let per_channel = geo.in_channels * geo.kernel[0] * geo.kernel[1];
        if co == 0 || weights.len() != co * per_channel {
            return err(format!(
                "16-bit weight has {} values, expected {co}x{}x{}x{}",
                weights.len(),
                geo.in_channels,
                geo.kernel[0],
                geo.kernel[1]
            ));
        }
        let scales = match weight_scales.len() {
            1 => vec![weight_scales[0]; co],
            n if n == co => weight_scales.to_vec(),
            n => return err(format!("weight scale has {n} values, expected 1 or {co}")),
        };
        let offset = weights.iter().any(|&q| q > BALANCED_MAX);
        let (high, low) = split(weights, offset);
        let mut packed = high;
        packed.extend_from_slice(&low);
        let mut plane_scales: Vec<f32> = scales.iter().map(|s| s * 256.0).collect();
        plane_scales.extend_from_slice(&scales);
        let mut plane_bias = match bias {
            Some(b) if b.len() == co => b.to_vec(),
            Some(b) => return err(format!("bias has {} values, expected {co}", b.len())),
            None => vec![0.0; co],
        };
        plane_bias.resize(2 * co, 0.0);
        if offset {
            packed.extend(std::iter::repeat_n(1i8, per_channel));
            plane_scales.push(1.0);
            plane_bias.push(0.0);
        }
        let planes_geo = Conv2dGeometry { out_channels: plane_bias.len(), ..geo.clone() };
        let planes = QConv2d::new(planes_geo, act, packed, &plane_scales, Some(&plane_bias), isa)?;
        Ok(QConv2dW16 {
            planes,
            geo,
            offset: offset.then(|| scales.iter().map(|s| 128.0 * s).collect()),
            relu: false,
        })
    }

    /// As [`QConv2d::with_input_relu`].
    pub fn with_input_relu(mut self, relu: bool) -> Self {
        self.planes = self.planes.with_input_relu(relu);
        self
    }

    /// As [`QConv2d::with_input_resize`]: the up-sample is made once for both planes.
    pub fn with_input_resize(mut self, resize: Bilinear) -> Result<Self> {
        self.planes = self.planes.with_input_resize(resize)?;
        Ok(self)
    }

    /// max(0, y) after the planes are combined.
    pub fn with_relu(mut self, relu: bool) -> Self {
        self.relu = relu;
        self
    }

    pub fn input_hw(&self) -> (usize, usize) {
        self.planes.input_hw()
    }

    pub fn geometry(&self) -> &Conv2dGeometry {
        &self.geo
    }

    pub fn output_hw(&self) -> (usize, usize) {
        self.planes.output_hw()
    }

    pub fn isa(&self) -> Isa {
        self.planes.isa()
    }

    /// The int8 kernel's name with `_w16` (and `_ones` for the offset channel).
    pub fn kernel_name(&self) -> String {
        let offset = if self.offset.is_some() { "_ones" } else { "" };
        let relu = if self.relu { "_relu" } else { "" };
        format!("{}_w16{offset}{relu}", self.planes.kernel_name())
    }

    /// Runs on a [Ci][H][W] input (H x W: `input_hw`) into a [Co][Ho][Wo] output.
    pub fn run(&self, input: &[f32], output: &mut [f32], threads: usize) -> Result<()> {
        let (ho, wo) = self.output_hw();
        let (co, plane) = (self.geo.out_channels, ho * wo);
        if output.len() != co * plane {
            return err(format!("output has {} values, expected {co}x{ho}x{wo}", output.len()));
        }
        let len = self.planes.geometry().out_channels * plane;
        PLANES.with(|cell| match cell.try_borrow_mut() {
            Ok(mut held) => {
                held.resize(len, 0.0);
                self.planes.run(input, &mut held, threads)?;
                self.combine(&held, output, threads);
                Ok(())
            }
            Err(_) => {
                let mut fresh = vec![0.0; len];
                self.planes.run(input, &mut fresh, threads)?;
                self.combine(&fresh, output, threads);
                Ok(())
            }
        })
    }

    /// y = high + low (+ 128 s x ones), then the Relu, one output channel per task.
    fn combine(&self, planes: &[f32], output: &mut [f32], threads: usize) {
        let co = self.geo.out_channels;
        let plane = output.len() / co;
        let (high, rest) = planes.split_at(co * plane);
        let (low, ones) = rest.split_at(co * plane);
        let out = SharedMut(output.as_mut_ptr());
        parallel::for_each(co, threads, |c| {
            // SAFETY: task c owns output plane c.
            let y = unsafe { std::slice::from_raw_parts_mut(out.ptr().add(c * plane), plane) };
            let (h, l) = (&high[c * plane..][..plane], &low[c * plane..][..plane]);
            match &self.offset {
                Some(scales) => {
                    let s = scales[c];
                    for (((y, &h), &l), &one) in y.iter_mut().zip(h).zip(l).zip(ones) {
                        // (Not mul_add: without FMA in the baseline that is a libm call.)
                        *y = one * s + (h + l);
                    }
                }
                None => {
                    for ((y, &h), &l) in y.iter_mut().zip(h).zip(l) {
                        *y = h + l;
                    }
                }
            }
            if self.relu {
                y.iter_mut().for_each(|v| *v = v.max(0.0));
            }
        });
    }
}

/// The two int8 planes of `weights`: balanced (q = 256 h + l, l in [-128, 127]), or with
/// `offset` q = 256 h + (l + 128), l + 128 in [0, 255].
fn split(weights: &[i16], offset: bool) -> (Vec<i8>, Vec<i8>) {
    weights
        .iter()
        .map(|&q| {
            let q = q as i32;
            let h = if offset { q.div_euclid(256) } else { (q + 128).div_euclid(256) };
            let l = q - 256 * h - if offset { 128 } else { 0 };
            debug_assert!((-128..=127).contains(&h) && (-128..=127).contains(&l));
            (h as i8, l as i8)
        })
        .unzip()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_splits_give_back_every_code() {
        let all: Vec<i16> = (i16::MIN..=i16::MAX).collect();
        let (h, l) = split(&all, true);
        for ((&q, &h), &l) in all.iter().zip(&h).zip(&l) {
            assert_eq!(256 * h as i32 + l as i32 + 128, q as i32, "offset split of {q}");
        }
        let balanced: Vec<i16> = (i16::MIN..=BALANCED_MAX).collect();
        let (h, l) = split(&balanced, false);
        for ((&q, &h), &l) in balanced.iter().zip(&h).zip(&l) {
            assert_eq!(256 * h as i32 + l as i32, q as i32, "balanced split of {q}");
        }
    }
}
