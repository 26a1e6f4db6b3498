//! Network output -> depth products: metric depth, KITTI 16-bit depth PNGs, colour previews.
//!
//! MonoFormer predicts inverse depth (disparity-like, larger = nearer). Outputs follow the two
//! conventions evaluation and people expect: the KITTI depth PNG (uint16, metres x 256, 0 =
//! invalid) and the Monodepth2 preview (magma colour map of inverse depth, stretched from the
//! minimum to the 95th percentile so a few very near pixels do not wash the image out).

use std::io::Cursor;
use std::path::Path;

use image::{ImageBuffer, ImageFormat, Luma, RgbImage};

use crate::atomic::write_atomic;
use crate::preprocess::resize_bilinear_f32;
use crate::{Error, Result};

/// A 16-bit single-channel image, the KITTI depth PNG layout.
pub type DepthPng16 = ImageBuffer<Luma<u16>, Vec<u16>>;

/// Smallest inverse depth used when converting to depth; caps depth at 10^6 m instead of
/// dividing by zero (or by a slightly negative network output).
pub const MIN_INVERSE: f32 = 1e-6;

/// KITTI stores depth in metres times this factor.
pub const KITTI_DEPTH_SCALE: f32 = 256.0;

/// Percentile of inverse depth mapped to the top of the colour map (Monodepth2 convention).
const COLOR_VMAX_PERCENTILE: f64 = 95.0;

/// An inverse-depth map as the network produced it.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthMap {
    pub width: usize,
    pub height: usize,
    /// Inverse depth (1/metres for metric models), row-major `height x width`.
    pub inverse: Vec<f32>,
}

impl DepthMap {
    /// Checks that `inverse` holds `width * height` values.
    pub fn new(width: usize, height: usize, inverse: Vec<f32>) -> Result<Self> {
        let map = DepthMap { width, height, inverse };
        map.check()?;
        Ok(map)
    }

    /// Fails when the buffer length does not match the dimensions (the fields are public, so a
    /// hand-built map can be inconsistent).
    pub fn check(&self) -> Result<()> {
        let want = self.width * self.height;
        if self.inverse.len() != want {
            return Err(Error::bad_frame(
                format!("depth map {}x{}", self.width, self.height),
                format!("has {} values, expected {want}", self.inverse.len()),
            ));
        }
        Ok(())
    }

    /// Depth, `1 / max(inverse, 1e-6)`; NaN stays NaN so it can be told from "far".
    pub fn depth(&self) -> Vec<f32> {
        self.inverse.iter().map(|&v| depth_of(v)).collect()
    }

    /// The KITTI depth PNG: depth in metres x 256, rounded, clamped to 65535; 0 (KITTI's
    /// "no value") where depth is not finite. Missing values of an inconsistent map are 0 too.
    pub fn to_kitti_png16(&self) -> DepthPng16 {
        ImageBuffer::from_fn(self.width as u32, self.height as u32, |x, y| {
            let i = y as usize * self.width + x as usize;
            Luma([self.inverse.get(i).map_or(0, |&v| kitti_value(v))])
        })
    }

    /// A colour preview of inverse depth, near = bright (magma). Normalised from the minimum to
    /// the 95th percentile of the finite values; values above are saturated. Non-finite values
    /// are black; a constant map is uniformly the darkest colour.
    pub fn colorize(&self) -> RgbImage {
        let (vmin, vmax) = self.color_range().unwrap_or((0.0, 0.0));
        let range = vmax - vmin;
        RgbImage::from_fn(self.width as u32, self.height as u32, |x, y| {
            let i = y as usize * self.width + x as usize;
            match self.inverse.get(i) {
                Some(&v) if v.is_finite() => {
                    // A zero (or, with huge values, non-finite) range means "no contrast": t = 0.
                    let t = if range > 0.0 && range.is_finite() { (v - vmin) / range } else { 0.0 };
                    image::Rgb(magma(t))
                }
                _ => image::Rgb([0, 0, 0]),
            }
        })
    }

    /// The inverse-depth values [`DepthMap::colorize`] maps to the bottom and the top of the
    /// colour map (minimum, 95th percentile of the finite values); `None` without finite values.
    /// A scale bar labels its ends with their depths.
    pub fn color_range(&self) -> Option<(f32, f32)> {
        let mut finite: Vec<f32> = self.inverse.iter().copied().filter(|v| v.is_finite()).collect();
        let lo = finite.iter().copied().reduce(f32::min)?;
        let hi = percentile_unsorted(&mut finite, COLOR_VMAX_PERCENTILE)?;
        Some((lo, hi))
    }

    /// Bilinear resize (half-pixel centres, as in [`resize_bilinear_f32`]) of the inverse depth,
    /// e.g. from model resolution back to the frame's. Inverse depth rather than depth is
    /// interpolated, as Monodepth2 does, so far pixels do not dominate their neighbours.
    pub fn resized(&self, width: usize, height: usize) -> Result<DepthMap> {
        self.check()?;
        let inverse = resize_bilinear_f32(&self.inverse, self.width, self.height, 1, width, height);
        Ok(DepthMap { width, height, inverse })
    }
}

fn depth_of(inverse: f32) -> f32 {
    if inverse.is_nan() {
        f32::NAN
    } else {
        1.0 / inverse.max(MIN_INVERSE)
    }
}

fn kitti_value(inverse: f32) -> u16 {
    let d = depth_of(inverse);
    if !d.is_finite() {
        return 0;
    }
    (d * KITTI_DEPTH_SCALE).round().clamp(0.0, u16::MAX as f32) as u16
}

/// numpy-style linear percentile without sorting the whole map: two selections, O(n).
fn percentile_unsorted(values: &mut [f32], q: f64) -> Option<f32> {
    let last = values.len().checked_sub(1)?;
    let rank = q.clamp(0.0, 100.0) / 100.0 * last as f64;
    let lo = rank.floor() as usize;
    let frac = (rank - lo as f64) as f32;
    let (_, &mut lo_v, above) = values.select_nth_unstable_by(lo, f32::total_cmp);
    let hi_v =
        if frac > 0.0 { above.iter().copied().reduce(f32::min).unwrap_or(lo_v) } else { lo_v };
    Some(lo_v + (hi_v - lo_v) * frac)
}

/// matplotlib's "magma" sampled at t = 0, 1/16, ..., 1 (0..255 units). Linear interpolation
/// between these 17 samples stays within about 2.5 levels of the 256-entry original.
const MAGMA_KNOTS: [[f32; 3]; 17] = [
    [0.4, 0.1, 3.5],
    [10.1, 7.9, 34.0],
    [28.8, 16.7, 70.6],
    [54.0, 15.8, 106.8],
    [80.7, 18.3, 123.8],
    [105.8, 28.2, 128.7],
    [130.8, 37.8, 129.5],
    [156.5, 46.4, 127.1],
    [182.7, 54.8, 121.2],
    [208.3, 65.3, 111.3],
    [230.6, 81.5, 99.0],
    [245.0, 106.7, 91.7],
    [251.6, 136.6, 97.5],
    [254.0, 166.7, 113.8],
    [254.2, 196.2, 136.4],
    [253.1, 225.5, 163.2],
    [251.7, 252.8, 191.1],
];

/// The magma colour map at `t` in [0, 1] (clamped; NaN counts as 0). Perceptually uniform and
/// monotonic in lightness, so brightness reads as nearness.
pub fn magma(t: f32) -> [u8; 3] {
    let t = if t.is_nan() { 0.0 } else { t.clamp(0.0, 1.0) };
    let segments = (MAGMA_KNOTS.len() - 1) as f32;
    let pos = t * segments;
    let i = (pos.floor() as usize).min(MAGMA_KNOTS.len() - 2);
    let f = pos - i as f32;
    let (a, b) = (MAGMA_KNOTS[i], MAGMA_KNOTS[i + 1]);
    [0, 1, 2].map(|c| (a[c] + (b[c] - a[c]) * f).round().clamp(0.0, 255.0) as u8)
}

fn encode_png<P, C>(path: &Path, img: &ImageBuffer<P, C>) -> Result<Vec<u8>>
where
    P: image::PixelWithColorType,
    [P::Subpixel]: image::EncodableLayout,
    C: std::ops::Deref<Target = [P::Subpixel]>,
{
    let mut bytes = Cursor::new(Vec::new());
    img.write_to(&mut bytes, ImageFormat::Png)
        .map_err(|e| Error::io(path, std::io::Error::other(format!("cannot encode PNG: {e}"))))?;
    Ok(bytes.into_inner())
}

/// Writes a 16-bit greyscale PNG (e.g. [`DepthMap::to_kitti_png16`]) atomically.
pub fn save_png16(path: impl AsRef<Path>, img: &DepthPng16) -> Result<()> {
    let path = path.as_ref();
    Ok(write_atomic(path, &encode_png(path, img)?)?)
}

/// Writes an 8-bit RGB PNG (e.g. [`DepthMap::colorize`]) atomically.
pub fn save_rgb_png(path: impl AsRef<Path>, img: &RgbImage) -> Result<()> {
    let path = path.as_ref();
    Ok(write_atomic(path, &encode_png(path, img)?)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn postprocess_depth_and_kitti_values() {
        let inv = vec![1.0, 0.5, 0.1, 0.0, f32::NAN, f32::INFINITY, -1.0, 1.0 / 80.0];
        let map = DepthMap::new(4, 2, inv).unwrap();
        let d = map.depth();
        assert_eq!(&d[..4], &[1.0, 2.0, 10.0, 1e6]);
        assert!(d[4].is_nan());
        assert_eq!(d[5], 0.0);
        assert_eq!(d[6], 1e6);
        let png = map.to_kitti_png16();
        assert_eq!(png.dimensions(), (4, 2));
        assert_eq!(png.as_raw(), &[256, 512, 2560, 65535, 0, 0, 65535, 20480]);
    }

    #[test]
    fn postprocess_png16_round_trip_through_real_file() {
        let dir = tempfile::tempdir().unwrap();
        // Depths chosen to hit rounding (1.001 m x 256 = 256.256 -> 256), the top of the range
        // and beyond it.
        let depths = [1.0f32, 1.001, 3.5, 80.0, 255.99, 300.0, 0.004, 12.345];
        let map = DepthMap::new(2, 4, depths.iter().map(|d| 1.0 / d).collect()).unwrap();
        let want: Vec<u16> = vec![256, 256, 896, 20480, 65533, 65535, 1, 3160];
        let png = map.to_kitti_png16();
        assert_eq!(png.as_raw(), &want);
        let path = dir.path().join("depth.png");
        save_png16(&path, &png).unwrap();
        let back = image::open(&path).unwrap();
        assert!(matches!(back, image::DynamicImage::ImageLuma16(_)), "stored as 16-bit grey");
        let back = back.into_luma16();
        assert_eq!(back.dimensions(), (2, 4));
        assert_eq!(back.as_raw(), &want);
        // Decoded back to metres within KITTI's 1/256 m resolution.
        for (v, d) in back.as_raw().iter().zip(depths) {
            let m = *v as f32 / KITTI_DEPTH_SCALE;
            assert!(d > 255.0 || (m - d).abs() <= 0.5 / 256.0 + 1e-4, "{d} -> {m}");
        }
    }

    #[test]
    fn postprocess_colormap_endpoints_and_monotonic_lightness() {
        // matplotlib magma(0.0), (0.5), (1.0), rounded to 8 bits.
        assert_eq!(magma(0.0), [0, 0, 4]);
        assert_eq!(magma(0.5), [183, 55, 121]);
        assert_eq!(magma(1.0), [252, 253, 191]);
        assert_eq!(magma(-3.0), magma(0.0));
        assert_eq!(magma(7.0), magma(1.0));
        assert_eq!(magma(f32::NAN), magma(0.0));
        // matplotlib magma(0.1) = (20, 14, 54), magma(0.75) = (252, 137, 97), magma(0.9) = (254, 207, 146)
        for (t, want) in [(0.1, [20, 14, 54]), (0.75, [252, 137, 97]), (0.9, [254, 207, 146])] {
            let got = magma(t);
            for c in 0..3 {
                assert!((got[c] as i32 - want[c]).abs() <= 3, "t={t}: {got:?} vs {want:?}");
            }
        }
        let luma = |p: [u8; 3]| 0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32;
        let mut prev = -1.0;
        for i in 0..=64 {
            let l = luma(magma(i as f32 / 64.0));
            assert!(l >= prev, "lightness drops at t={}", i as f32 / 64.0);
            prev = l;
        }
    }

    #[test]
    fn postprocess_colorize_normalises_min_to_p95() {
        // 0.00, 0.01, ..., 0.99: vmin = 0, numpy p95 = 0.9405.
        let map = DepthMap::new(10, 10, (0..100).map(|i| i as f32 / 100.0).collect()).unwrap();
        let img = map.colorize();
        assert_eq!(img.dimensions(), (10, 10));
        assert_eq!(img.get_pixel(0, 0).0, magma(0.0), "minimum is the darkest");
        assert_eq!(img.get_pixel(9, 9).0, magma(1.0), "above p95 saturates");
        assert_eq!(img.get_pixel(5, 9).0, magma(1.0));
        let mut vals: Vec<f32> = map.inverse.clone();
        let p95 = percentile_unsorted(&mut vals, 95.0).unwrap();
        assert!((p95 - 0.9405).abs() < 1e-6, "{p95}");
        // 0.47 / 0.9405 = 0.4997..., the middle of the map.
        assert_eq!(img.get_pixel(7, 4).0, magma(map.inverse[47] / p95));
        assert_eq!(magma(map.inverse[47] / p95), [183, 55, 121]);
    }

    #[test]
    fn postprocess_colorize_constant_zero_and_nan_maps() {
        for v in [0.0f32, 0.25, 1e30] {
            let img = DepthMap::new(3, 2, vec![v; 6]).unwrap().colorize();
            assert!(img.pixels().all(|p| p.0 == magma(0.0)), "constant {v}");
        }
        let mut inv = vec![0.5f32; 6];
        inv[1] = f32::NAN;
        inv[2] = f32::INFINITY;
        inv[3] = 1.0;
        let img = DepthMap::new(3, 2, inv).unwrap().colorize();
        assert_eq!(img.get_pixel(1, 0).0, [0, 0, 0]);
        assert_eq!(img.get_pixel(2, 0).0, [0, 0, 0]);
        assert_eq!(img.get_pixel(0, 0).0, magma(0.0));
        assert_eq!(img.get_pixel(0, 1).0, magma(1.0));
        let all_nan = DepthMap::new(2, 2, vec![f32::NAN; 4]).unwrap();
        assert!(all_nan.colorize().pixels().all(|p| p.0 == [0, 0, 0]));
        assert!(all_nan.to_kitti_png16().pixels().all(|p| p.0 == [0]));
        // Extreme finite values: the range overflows to infinity; still no NaN colours.
        let img = DepthMap::new(2, 1, vec![-f32::MAX, f32::MAX]).unwrap().colorize();
        assert_eq!(img.get_pixel(0, 0).0, magma(0.0));
    }

    #[test]
    fn postprocess_rgb_png_round_trip_and_errors() {
        let dir = tempfile::tempdir().unwrap();
        let map = DepthMap::new(5, 3, (0..15).map(|i| i as f32).collect()).unwrap();
        let img = map.colorize();
        let path = dir.path().join("preview.png");
        save_rgb_png(&path, &img).unwrap();
        assert_eq!(image::open(&path).unwrap().into_rgb8(), img);

        let missing = dir.path().join("no_such_dir").join("x.png");
        let err = save_rgb_png(&missing, &img).unwrap_err();
        assert!(err.to_string().contains("no_such_dir"), "{err}");
    }

    #[test]
    fn postprocess_new_checks_length_and_resized() {
        let err = DepthMap::new(4, 4, vec![0.0; 15]).unwrap_err();
        assert!(err.to_string().contains("4x4") && err.to_string().contains("15"), "{err}");
        let map = DepthMap::new(2, 2, vec![0.0, 1.0, 2.0, 3.0]).unwrap();
        let big = map.resized(4, 4).unwrap();
        assert_eq!((big.width, big.height), (4, 4));
        assert_eq!(&big.inverse[..4], &[0.0, 0.25, 0.75, 1.0]);
        let bad = DepthMap { width: 3, height: 3, inverse: vec![1.0] };
        assert!(bad.resized(2, 2).is_err());
        assert_eq!(bad.to_kitti_png16().as_raw(), &[256, 0, 0, 0, 0, 0, 0, 0, 0]);
    }
}
