//! Non-photorealistic renderings built on the domain transform, ported from the published
//! description of OpenCV's `stylization` and `pencilSketch` (photo module), which the MonoFormer
//! paper's appendix uses for its watercolor and pencil-sketch robustness sets.
//!
//! - stylization: normalised-convolution filter, then per channel a 3x3 Sobel `dx`, `dy` of the
//!   filtered image (reflect-101 border); `mag = 1 - sum_c sqrt(dx^2 + dy^2)`; each filtered
//!   channel times `mag`, times 255, rounded and saturated to u8. Strong edges become dark lines
//!   over flattened colour.
//! - pencilSketch (grey output): `shade * (pen_x + pen_y)` with the first box iteration's window
//!   sizes along rows and columns, times 255, saturated: flat regions white, texture dark.

use image::{GrayImage, Luma, Rgb, RgbImage};

use super::domain_transform::{self, DomainTransform, Image3};

/// f32 in [0, 1] to u8 as OpenCV's `convertTo(.., 255)`: scale, round half to even, saturate.
fn to_u8(v: f32) -> u8 {
    let s = (v * 255.0).round_ties_even();
    if s.is_nan() {
        0
    } else {
        s.clamp(0.0, 255.0) as u8
    }
}

/// Reflect-101 border index (`-1 -> 1`, `n -> n - 2`), the default border of OpenCV's Sobel.
fn reflect101(i: isize, n: usize) -> usize {
    if n <= 1 {
        return 0;
    }
    let n = n as isize;
    let mut i = i;
    if i < 0 {
        i = -i;
    }
    if i >= n {
        i = 2 * (n - 1) - i;
    }
    i.clamp(0, n - 1) as usize
}

/// `1 - sum_c |grad_c|` with the 3x3 Sobel gradient of each channel, row-major.
fn edge_attenuation(img: &Image3) -> Vec<f32> {
    let (w, h) = (img.width(), img.height());
    let mut mag = vec![0.0f32; w * h];
    for y in 0..h {
        let ys = [reflect101(y as isize - 1, h), y, reflect101(y as isize + 1, h)];
        for x in 0..w {
            let xs = [reflect101(x as isize - 1, w), x, reflect101(x as isize + 1, w)];
            let mut sum = 0.0f32;
            for c in 0..3 {
                let p = |i: usize, j: usize| img.get(xs[i], ys[j], c);
                let dx = (p(2, 0) - p(0, 0)) + 2.0 * (p(2, 1) - p(0, 1)) + (p(2, 2) - p(0, 2));
                let dy = (p(0, 2) - p(0, 0)) + 2.0 * (p(1, 2) - p(1, 0)) + (p(2, 2) - p(2, 0));
                sum += (dx * dx + dy * dy).sqrt();
            }
            mag[y * w + x] = 1.0 - sum;
        }
    }
    mag
}

/// Stylization of an RGB image, assuming valid parameters (`sigma_s`, `sigma_r` > 0).
pub(crate) fn stylize(img: &RgbImage, sigma_s: f32, sigma_r: f32) -> RgbImage {
    let (w, h) = img.dimensions();
    let src = Image3::from_rgb8(img);
    let filtered = domain_transform::filter(&src, sigma_s, sigma_r);
    let mag = edge_attenuation(&filtered);
    let data = filtered.data();
    RgbImage::from_fn(w, h, |x, y| {
        let i = y as usize * w as usize + x as usize;
        let m = mag[i];
        // Image3 holds BGR.
        let (b, g, r) = (data[i * 3], data[i * 3 + 1], data[i * 3 + 2]);
        Rgb([to_u8(r * m), to_u8(g * m), to_u8(b * m)])
    })
}

/// Grey pencil sketch of an RGB image, assuming valid parameters.
pub(crate) fn sketch(img: &RgbImage, sigma_s: f32, sigma_r: f32, shade: f32) -> GrayImage {
    let (w, h) = img.dimensions();
    let src = Image3::from_rgb8(img);
    let dt = DomainTransform::new(&src, sigma_s, sigma_r);
    let (pen_x, pen_y) = domain_transform::window_counts(&dt, sigma_s);
    GrayImage::from_fn(w, h, |x, y| {
        let i = y as usize * w as usize + x as usize;
        Luma([to_u8(shade * (pen_x[i] + pen_y[i]))])
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rounding_and_borders_follow_opencv() {
        assert_eq!(to_u8(0.2), 51);
        assert_eq!(to_u8(f32::NAN), 0);
        assert_eq!(to_u8(-3.0), 0);
        assert_eq!(to_u8(7.0), 255);
        assert_eq!(reflect101(-1, 5), 1);
        assert_eq!(reflect101(5, 5), 3);
        assert_eq!(reflect101(-1, 1), 0);
        assert_eq!(reflect101(1, 1), 0);
    }

    #[test]
    fn flat_image_has_no_edges() {
        let img = Image3::new(5, 4, [0.3f32, 0.6, 0.9].repeat(20)).unwrap();
        assert!(edge_attenuation(&img).iter().all(|m| (*m - 1.0).abs() < 1e-6));
    }
}
