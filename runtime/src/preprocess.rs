//! Frame -> network input: resize, scale to [0, 1], normalise, lay out as NCHW.
//!
//! The resize must match what the network saw in training, or depth quality silently drops:
//! MonoFormer-style models are trained with PyTorch / OpenCV bilinear resizing, which samples at
//! half-pixel centres (`align_corners=False`, `INTER_LINEAR`) without antialiasing. That exact
//! convention is implemented here, and exposed so evaluation resizes predictions the same way.

use image::RgbImage;

/// ImageNet channel means (RGB, on [0, 1] values), the usual normalisation of ImageNet-pretrained
/// encoders.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations (RGB, on [0, 1] values).
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// How frames are turned into the network's `1x3xHxW` input.
#[derive(Debug, Clone, PartialEq)]
pub struct Preprocess {
    /// Network input width W.
    pub width: usize,
    /// Network input height H.
    pub height: usize,
    /// Per-channel (RGB) mean, subtracted from values on [0, 1].
    pub mean: [f32; 3],
    /// Per-channel (RGB) standard deviation, divided by after the mean. Must not be zero.
    pub std: [f32; 3],
}

impl Preprocess {
    /// A `width x height` input with ImageNet normalisation.
    pub fn imagenet(width: usize, height: usize) -> Self {
        Preprocess { width, height, mean: IMAGENET_MEAN, std: IMAGENET_STD }
    }

    /// The input tensor shape, `[1, 3, height, width]`.
    pub fn input_shape(&self) -> [usize; 4] {
        [1, 3, self.height, self.width]
    }

    /// Resizes `rgb` bilinearly to `width x height` (half-pixel centres), scales to [0, 1],
    /// applies `(x - mean) / std` per channel and returns the planar `1x3xHxW` tensor data:
    /// all of R (row-major), then all of G, then all of B.
    ///
    /// An empty (0-pixel) image gives a tensor of `(0 - mean) / std`, i.e. black.
    pub fn to_nchw(&self, rgb: &RgbImage) -> Vec<f32> {
        let (sw, sh) = (rgb.width() as usize, rgb.height() as usize);
        // Resizing is linear with weights summing to one, so it commutes with the per-channel
        // affine scaling: resize the [0, 1] values, normalise afterwards.
        let unit: Vec<f32> = rgb.as_raw().iter().map(|&v| v as f32 / 255.0).collect();
        let resized = resize_bilinear_f32(&unit, sw, sh, 3, self.width, self.height);
        let plane = self.width * self.height;
        let mut out = vec![0.0f32; 3 * plane];
        for c in 0..3 {
            let (mean, inv_std) = (self.mean[c], 1.0 / self.std[c]);
            let dst = &mut out[c * plane..(c + 1) * plane];
            for (d, px) in dst.iter_mut().zip(resized.chunks_exact(3)) {
                *d = (px[c] - mean) * inv_std;
            }
        }
        out
    }
}

/// One output coordinate's two source samples and the weight of the second.
#[derive(Debug, Clone, Copy)]
struct Tap {
    i0: usize,
    i1: usize,
    w1: f32,
}

/// Source sample positions for each of `out` outputs along an axis of `len` inputs, with
/// half-pixel centres: `src = (dst + 0.5) * len / out - 0.5`, clamped to `[0, len - 1]`.
fn taps(len: usize, out: usize) -> Vec<Tap> {
    let scale = len as f64 / out as f64;
    let last = len - 1;
    (0..out)
        .map(|d| {
            let s = ((d as f64 + 0.5) * scale - 0.5).clamp(0.0, last as f64);
            let i0 = s.floor() as usize;
            Tap { i0, i1: (i0 + 1).min(last), w1: (s - i0 as f64) as f32 }
        })
        .collect()
}

/// Bilinear resize of an interleaved (HWC, row-major) `sw x sh` image with `channels` values per
/// pixel to `dw x dh`, with half-pixel centres and edge clamping: the PyTorch
/// `interpolate(mode="bilinear", align_corners=False)` / OpenCV `INTER_LINEAR` convention, no
/// antialiasing. With `channels == 1` this is a plain row-major `HxW` map (e.g. a depth map).
///
/// An empty source gives zeros; an empty destination gives an empty vector.
///
/// # Panics
/// If `src.len() != sw * sh * channels`: the caller passed the wrong dimensions.
pub fn resize_bilinear_f32(
    src: &[f32],
    sw: usize,
    sh: usize,
    channels: usize,
    dw: usize,
    dh: usize,
) -> Vec<f32> {
    assert_eq!(
        src.len(),
        sw * sh * channels,
        "resize_bilinear_f32: buffer has {} values, {sw}x{sh}x{channels} needs {}",
        src.len(),
        sw * sh * channels
    );
    let out_len = dw * dh * channels;
    if out_len == 0 {
        return Vec::new();
    }
    if sw == 0 || sh == 0 {
        return vec![0.0; out_len];
    }
    if (sw, sh) == (dw, dh) {
        // Half-pixel mapping at scale 1 is the identity; skip the arithmetic (and its rounding).
        return src.to_vec();
    }
    let xs = taps(sw, dw);
    let ys = taps(sh, dh);
    let row = sw * channels;
    let mut out = Vec::with_capacity(out_len);
    for ty in &ys {
        let (r0, r1) = (&src[ty.i0 * row..][..row], &src[ty.i1 * row..][..row]);
        let wy = ty.w1;
        for tx in &xs {
            let (a, b) = (tx.i0 * channels, tx.i1 * channels);
            let wx = tx.w1;
            for c in 0..channels {
                let top = r0[a + c] + (r0[b + c] - r0[a + c]) * wx;
                let bottom = r1[a + c] + (r1[b + c] - r1[a + c]) * wx;
                out.push(top + (bottom - top) * wy);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Rgb;

    fn assert_all_close(got: &[f32], want: &[f32], tol: f32) {
        assert_eq!(got.len(), want.len(), "length");
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!(
                (g - w).abs() <= tol,
                "index {i}: got {g}, want {w}\n got: {got:?}\nwant: {want:?}"
            );
        }
    }

    #[test]
    fn preprocess_resize_2x2_to_4x4_half_pixel() {
        // Hand-computed: output x in 0..4 samples source x = -0.25 (clamped to 0), 0.25, 0.75,
        // 1.25 (clamped to 1); the same for y. This is PyTorch's align_corners=False result.
        let src = [0.0, 1.0, 2.0, 3.0];
        let got = resize_bilinear_f32(&src, 2, 2, 1, 4, 4);
        #[rustfmt::skip]
        let want = [
            0.0, 0.25, 0.75, 1.0,
            0.5, 0.75, 1.25, 1.5,
            1.5, 1.75, 2.25, 2.5,
            2.0, 2.25, 2.75, 3.0,
        ];
        assert_all_close(&got, &want, 1e-6);
    }

    #[test]
    fn preprocess_resize_downscale_and_fractional_scale() {
        // 4 -> 2: samples at 0.5 and 2.5, the mean of each pair (no antialiasing beyond that).
        assert_all_close(
            &resize_bilinear_f32(&[0.0, 1.0, 2.0, 3.0], 4, 1, 1, 2, 1),
            &[0.5, 2.5],
            1e-6,
        );
        // 3 -> 2: scale 1.5, samples at 0.25 and 1.75.
        assert_all_close(
            &resize_bilinear_f32(&[0.0, 10.0, 20.0], 3, 1, 1, 2, 1),
            &[2.5, 17.5],
            1e-5,
        );
        // 1 -> 3 vertically: a single row is replicated.
        assert_all_close(
            &resize_bilinear_f32(&[7.0, 8.0], 2, 1, 1, 2, 3),
            &[7.0, 8.0, 7.0, 8.0, 7.0, 8.0],
            0.0,
        );
    }

    #[test]
    fn preprocess_resize_identity_and_constant() {
        let src: Vec<f32> = (0..5 * 3 * 2).map(|v| v as f32 * 0.37).collect();
        assert_eq!(resize_bilinear_f32(&src, 5, 3, 2, 5, 3), src);
        let constant = vec![0.625f32; 5 * 3 * 3];
        for (dw, dh) in [(7, 11), (2, 1), (1, 1), (13, 3)] {
            let out = resize_bilinear_f32(&constant, 5, 3, 3, dw, dh);
            assert_all_close(&out, &vec![0.625; dw * dh * 3], 1e-6);
        }
    }

    #[test]
    fn preprocess_resize_interleaved_channels_are_independent() {
        // Channel 1 is 10x channel 0, channel 2 is constant; linearity must keep that.
        let src: Vec<f32> = (0..4 * 3).flat_map(|i| [i as f32, 10.0 * i as f32, -1.0]).collect();
        let out = resize_bilinear_f32(&src, 4, 3, 3, 7, 5);
        for px in out.chunks_exact(3) {
            assert!((px[1] - 10.0 * px[0]).abs() < 1e-4, "{px:?}");
            assert_eq!(px[2], -1.0);
        }
        let single: Vec<f32> = src.chunks_exact(3).map(|p| p[0]).collect();
        let out1 = resize_bilinear_f32(&single, 4, 3, 1, 7, 5);
        let out0: Vec<f32> = out.chunks_exact(3).map(|p| p[0]).collect();
        assert_all_close(&out0, &out1, 1e-6);
    }

    #[test]
    fn preprocess_resize_empty_inputs() {
        assert!(resize_bilinear_f32(&[1.0, 2.0], 2, 1, 1, 0, 5).is_empty());
        assert_eq!(resize_bilinear_f32(&[], 0, 0, 3, 2, 1), vec![0.0; 6]);
    }

    #[test]
    fn preprocess_nchw_layout_mean_std() {
        let img =
            RgbImage::from_fn(
                2,
                1,
                |x, _| if x == 0 { Rgb([255, 0, 51]) } else { Rgb([0, 255, 102]) },
            );
        let p = Preprocess { width: 2, height: 1, mean: [0.5, 0.5, 0.0], std: [0.5, 0.5, 0.2] };
        assert_eq!(p.input_shape(), [1, 3, 1, 2]);
        // R plane, G plane, B plane; B: 51/255 = 0.2 -> 1.0, 102/255 = 0.4 -> 2.0.
        assert_all_close(&p.to_nchw(&img), &[1.0, -1.0, -1.0, 1.0, 1.0, 2.0], 1e-5);
    }

    #[test]
    fn preprocess_imagenet_and_resize_together() {
        // A constant image at the ImageNet mean colour normalises to ~0 at any size.
        let mean_px = IMAGENET_MEAN.map(|m| (m * 255.0).round() as u8);
        let img = RgbImage::from_pixel(9, 5, Rgb(mean_px));
        let p = Preprocess::imagenet(4, 3);
        let t = p.to_nchw(&img);
        assert_eq!(t.len(), 3 * 4 * 3);
        assert!(t.iter().all(|v| v.abs() < 0.01), "{t:?}");

        // 2x2 -> 4x4 on the R channel matches the hand-computed grid, scaled and normalised.
        let img = RgbImage::from_fn(2, 2, |x, y| Rgb([((x + 2 * y) * 51) as u8, 0, 255]));
        let p = Preprocess { width: 4, height: 4, mean: [0.1, 0.0, 0.0], std: [0.5, 1.0, 1.0] };
        let t = p.to_nchw(&img);
        let grid = [
            0.0, 0.25, 0.75, 1.0, 0.5, 0.75, 1.25, 1.5, 1.5, 1.75, 2.25, 2.5, 2.0, 2.25, 2.75, 3.0,
        ];
        let want_r: Vec<f32> = grid.iter().map(|g| (g * 0.2 - 0.1) / 0.5).collect();
        assert_all_close(&t[..16], &want_r, 1e-5);
        assert_all_close(&t[16..32], &[0.0; 16], 0.0);
        assert_all_close(&t[32..], &[1.0; 16], 1e-6);
    }
}
