//! The domain-transform edge-preserving filter of Gastal & Oliveira, "Domain Transform for
//! Edge-Aware Image and Video Processing", SIGGRAPH 2011, in the two forms OpenCV's photo module
//! uses for the MonoFormer paper's texture-shifted sets: normalised convolution (box kernel in the
//! transformed domain, three iterations, for `stylization`) and the bare window counts of the
//! first iteration (for `pencilSketch`).
//!
//! The transform is computed once from the *original* image: `dist_x` is the L1 colour distance to
//! the left neighbour (0 in column 0), `horiz = 1 + (sigma_s / sigma_r) dist_x`, and `ct_H` its
//! running sum along each row; `ct_V` likewise down each column. Iteration `i` of `N = 3` uses
//! `sigma_h_i = sigma_s sqrt(3) 2^(N-(i+1)) / sqrt(4^N - 1)` and box radius `r = sqrt(3) sigma_h_i`.
//! A window `[L_j, U_j)` holds the samples whose transformed coordinate lies in
//! `(ct_j - r, ct_j + r]`; both ends only move forward with `j`, so a two-pointer sweep finds them
//! in O(n) and prefix sums give each mean in O(1). Arithmetic is f32 as in OpenCV, and channels are
//! kept in OpenCV's BGR order so that every channel sum runs in the same order as the reference.

use image::RgbImage;

use crate::{Error, Result};

/// Iterations of the normalised-convolution filter (OpenCV's and the paper's `N = 3`).
pub const ITERATIONS: usize = 3;

/// A 3-channel f32 image, interleaved and row-major. [`Image3::from_rgb8`] stores the channels in
/// BGR order, as OpenCV holds a decoded image; the filter itself treats channels alike.
#[derive(Clone, Debug, PartialEq)]
pub struct Image3 {
    width: usize,
    height: usize,
    data: Vec<f32>,
}

impl Image3 {
    /// Wraps interleaved 3-channel data of `width * height * 3` values.
    pub fn new(width: usize, height: usize, data: Vec<f32>) -> Result<Self> {
        let expected = width
            .checked_mul(height)
            .and_then(|n| n.checked_mul(3))
            .ok_or_else(|| Error::Invalid(format!("image size {width}x{height} overflows")))?;
        if data.len() != expected {
            return Err(Error::Invalid(format!(
                "a {width}x{height} 3-channel image needs {expected} values, got {}",
                data.len()
            )));
        }
        Ok(Self { width, height, data })
    }

    /// RGB u8 pixels to BGR f32 in [0, 1] (`u8 * (1/255)`, as OpenCV's `convertTo`).
    pub fn from_rgb8(img: &RgbImage) -> Self {
        let scale = 1.0f32 / 255.0;
        let mut data = Vec::with_capacity(img.as_raw().len());
        for p in img.pixels() {
            let [r, g, b] = p.0;
            data.extend_from_slice(&[b as f32 * scale, g as f32 * scale, r as f32 * scale]);
        }
        Self { width: img.width() as usize, height: img.height() as usize, data }
    }

    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    /// Interleaved values, row-major.
    pub fn data(&self) -> &[f32] {
        &self.data
    }

    /// Channel `c` of pixel (`x`, `y`).
    pub fn get(&self, x: usize, y: usize, c: usize) -> f32 {
        self.data[(y * self.width + x) * 3 + c]
    }

    /// The transposed image (`width` and `height` swapped).
    pub fn transpose(&self) -> Self {
        let (w, h) = (self.width, self.height);
        let mut data = vec![0.0f32; self.data.len()];
        for y in 0..h {
            for x in 0..w {
                let s = (y * w + x) * 3;
                let d = (x * h + y) * 3;
                data[d..d + 3].copy_from_slice(&self.data[s..s + 3]);
            }
        }
        Self { width: h, height: w, data }
    }
}

/// `sigma_h_i = sigma_s sqrt(3) 2^(n-(i+1)) / sqrt(4^n - 1)`: the spatial sigma of iteration `i`
/// of `n`, chosen so that the iterations' variances add up to `sigma_s^2`.
pub fn iteration_sigma(sigma_s: f32, i: usize, n: usize) -> f32 {
    let n = n as f64;
    let i = i as f64;
    (sigma_s as f64 * 3f64.sqrt() * 2f64.powf(n - (i + 1.0)) / (4f64.powf(n) - 1.0).sqrt()) as f32
}

/// Box radius `sqrt(3) sigma_h_i` of iteration `i` of `n` (a box of that half-width has
/// standard deviation `sigma_h_i`).
pub fn iteration_radius(sigma_s: f32, i: usize, n: usize) -> f32 {
    (3f64.sqrt() as f32) * iteration_sigma(sigma_s, i, n)
}

/// The domain transform of one image: cumulative transformed coordinates along rows (`ct_H`)
/// and down columns (`ct_V`), from the original image only.
#[derive(Clone, Debug)]
pub struct DomainTransform {
    width: usize,
    height: usize,
    /// `ct_H`, row-major (`height` rows of `width`).
    ct_h: Vec<f32>,
    /// `ct_V`, column-major (`width` columns of `height`), i.e. the transposed layout the
    /// vertical pass walks.
    ct_v_t: Vec<f32>,
}

impl DomainTransform {
    /// `horiz = 1 + (sigma_s/sigma_r) dist_x`, `vert = 1 + (sigma_s/sigma_r) dist_y` and their
    /// running sums.
    pub fn new(img: &Image3, sigma_s: f32, sigma_r: f32) -> Self {
        let (w, h) = (img.width, img.height);
        let ratio = sigma_s / sigma_r;
        let px = |x: usize, y: usize| -> &[f32] {
            let s = (y * w + x) * 3;
            &img.data[s..s + 3]
        };
        let l1 = |a: &[f32], b: &[f32]| -> f32 {
            let mut d = 0.0f32;
            for c in 0..3 {
                d += (a[c] - b[c]).abs();
            }
            d
        };
        let mut ct_h = vec![0.0f32; w * h];
        for y in 0..h {
            let mut acc = 0.0f32;
            for x in 0..w {
                let dist = if x == 0 { 0.0 } else { l1(px(x, y), px(x - 1, y)) };
                acc += 1.0 + ratio * dist;
                ct_h[y * w + x] = acc;
            }
        }
        let mut ct_v_t = vec![0.0f32; w * h];
        for x in 0..w {
            let mut acc = 0.0f32;
            for y in 0..h {
                let dist = if y == 0 { 0.0 } else { l1(px(x, y), px(x, y - 1)) };
                acc += 1.0 + ratio * dist;
                ct_v_t[x * h + y] = acc;
            }
        }
        Self { width: w, height: h, ct_h, ct_v_t }
    }

    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    /// `ct_H` of row `y` (`width` values, non-decreasing).
    pub fn ct_h_row(&self, y: usize) -> &[f32] {
        &self.ct_h[y * self.width..(y + 1) * self.width]
    }

    /// `ct_V` of column `x` (`height` values, non-decreasing).
    pub fn ct_v_col(&self, x: usize) -> &[f32] {
        &self.ct_v_t[x * self.height..(x + 1) * self.height]
    }
}

/// Window ends for every sample of one line: `lower[j]` = first `k` with `ct[k] > ct[j] - r`,
/// `upper[j]` = first `k` with `ct[k] > ct[j] + r` (`ct.len()` if none). `ct` must be
/// non-decreasing (a running sum of values >= 1 is). Both ends are monotone in `j`, so one sweep
/// of two pointers finds them all in O(n). Should f32 rounding ever leave sample `j` outside its
/// own window (a radius far below the coordinates' precision), the window is widened to hold it,
/// so no window is empty.
pub fn window_bounds(ct: &[f32], r: f32, lower: &mut [usize], upper: &mut [usize]) {
    let n = ct.len().min(lower.len()).min(upper.len());
    let (mut l, mut u) = (0usize, 0usize);
    for j in 0..n {
        let lo = ct[j] - r;
        let hi = ct[j] + r;
        while l < n && ct[l] <= lo {
            l += 1;
        }
        while u < n && ct[u] <= hi {
            u += 1;
        }
        lower[j] = l.min(j);
        upper[j] = u.max(j + 1);
    }
}

/// One normalised-convolution pass along the rows of `img` (a box of radius `r` in the
/// transformed domain given per row by `ct_row(y)`), in place.
fn nc_pass_rows<'a>(img: &mut Image3, ct_row: impl Fn(usize) -> &'a [f32], r: f32) {
    let w = img.width;
    let mut lower = vec![0usize; w];
    let mut upper = vec![0usize; w];
    let mut prefix = vec![0.0f32; (w + 1) * 3];
    for y in 0..img.height {
        window_bounds(ct_row(y), r, &mut lower, &mut upper);
        let row = &mut img.data[y * w * 3..(y + 1) * w * 3];
        let mut acc = [0.0f32; 3];
        for x in 0..w {
            for c in 0..3 {
                acc[c] += row[x * 3 + c];
                prefix[(x + 1) * 3 + c] = acc[c];
            }
        }
        for x in 0..w {
            let (l, u) = (lower[x], upper[x]);
            let count = (u - l) as f32;
            for c in 0..3 {
                row[x * 3 + c] = (prefix[u * 3 + c] - prefix[l * 3 + c]) / count;
            }
        }
    }
}

/// The normalised-convolution domain-transform filter (OpenCV's `NORMCONV_FILTER`):
/// [`ITERATIONS`] rounds of a horizontal pass with `ct_H` and a vertical pass with `ct_V`, the
/// radius shrinking each round. `sigma_s` is in pixels, `sigma_r` in the [0, 1] value range.
pub fn filter(img: &Image3, sigma_s: f32, sigma_r: f32) -> Image3 {
    let dt = DomainTransform::new(img, sigma_s, sigma_r);
    filter_with(img, &dt, sigma_s)
}

/// [`filter`] with a transform computed beforehand (from the original image).
pub fn filter_with(img: &Image3, dt: &DomainTransform, sigma_s: f32) -> Image3 {
    let mut out = img.clone();
    if img.width == 0 || img.height == 0 {
        return out;
    }
    for i in 0..ITERATIONS {
        let r = iteration_radius(sigma_s, i, ITERATIONS);
        nc_pass_rows(&mut out, |y| dt.ct_h_row(y), r);
        let mut t = out.transpose();
        nc_pass_rows(&mut t, |x| dt.ct_v_col(x), r);
        out = t.transpose();
    }
    out
}

/// Window sizes of the first (widest) box iteration, as `pencilSketch` uses them:
/// `(pen_x, pen_y)`, row-major, with `pen_x = U - L` along each row (with `ct_H`) and
/// `pen_y = U - L` down each column (with `ct_V`). Long windows mean a flat neighbourhood.
pub fn window_counts(dt: &DomainTransform, sigma_s: f32) -> (Vec<f32>, Vec<f32>) {
    let (w, h) = (dt.width, dt.height);
    let r = iteration_radius(sigma_s, 0, ITERATIONS);
    let mut pen_x = vec![0.0f32; w * h];
    let mut pen_y = vec![0.0f32; w * h];
    let mut lower = vec![0usize; w.max(h)];
    let mut upper = vec![0usize; w.max(h)];
    for y in 0..h {
        window_bounds(dt.ct_h_row(y), r, &mut lower[..w], &mut upper[..w]);
        for x in 0..w {
            pen_x[y * w + x] = (upper[x] - lower[x]) as f32;
        }
    }
    for x in 0..w {
        window_bounds(dt.ct_v_col(x), r, &mut lower[..h], &mut upper[..h]);
        for y in 0..h {
            pen_y[y * w + x] = (upper[y] - lower[y]) as f32;
        }
    }
    (pen_x, pen_y)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn brute_bounds(ct: &[f32], r: f32) -> (Vec<usize>, Vec<usize>) {
        let n = ct.len();
        let mut lo = Vec::with_capacity(n);
        let mut up = Vec::with_capacity(n);
        for j in 0..n {
            lo.push((0..n).find(|&k| ct[k] > ct[j] - r).unwrap_or(n));
            up.push((0..n).find(|&k| ct[k] > ct[j] + r).unwrap_or(n));
        }
        (lo, up)
    }

    /// Mean of the samples whose coordinate lies in (ct_j - r, ct_j + r], by direct sum.
    fn brute_box(x: &[f32], ct: &[f32], r: f32) -> Vec<f32> {
        (0..x.len())
            .map(|j| {
                let (mut s, mut n) = (0.0f64, 0usize);
                for k in 0..x.len() {
                    if ct[k] > ct[j] - r && ct[k] <= ct[j] + r {
                        s += x[k] as f64;
                        n += 1;
                    }
                }
                (s / n as f64) as f32
            })
            .collect()
    }

    #[test]
    fn window_search_matches_brute_force_on_random_signals() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        for trial in 0..300 {
            let n = rng.gen_range(1..400);
            let ratio = [1.0f32, 133.3, 857.1][trial % 3];
            let x: Vec<f32> = (0..n).map(|_| rng.gen::<f32>()).collect();
            // Piecewise-flat signals with steps, like image rows.
            let x: Vec<f32> = x
                .iter()
                .enumerate()
                .map(|(i, v)| if (i / 17) % 2 == 0 { *v * 0.05 } else { *v })
                .collect();
            let mut ct = Vec::with_capacity(n);
            let mut acc = 0.0f32;
            for i in 0..n {
                let d = if i == 0 { 0.0 } else { (x[i] - x[i - 1]).abs() };
                acc += 1.0 + ratio * d;
                ct.push(acc);
            }
            let r = rng.gen_range(0.5f32..120.0);
            let (mut lo, mut up) = (vec![0; n], vec![0; n]);
            window_bounds(&ct, r, &mut lo, &mut up);
            let (blo, bup) = brute_bounds(&ct, r);
            assert_eq!(lo, blo, "lower, trial {trial}");
            assert_eq!(up, bup, "upper, trial {trial}");

            // One NC pass over a 1-row image equals the direct box mean.
            let img = Image3::new(n, 1, x.iter().flat_map(|v| [*v, *v, *v]).collect()).unwrap();
            let mut out = img.clone();
            nc_pass_rows(&mut out, |_| &ct[..], r);
            let want = brute_box(&x, &ct, r);
            for (j, w) in want.iter().enumerate() {
                assert!((out.get(j, 0, 0) - w).abs() < 1e-4, "box mean, trial {trial}, j {j}");
            }
        }
    }

    #[test]
    fn window_always_holds_its_own_sample() {
        let ct = [1.0e8f32, 1.0e8, 1.0e8 + 8.0];
        let (mut lo, mut up) = ([0; 3], [0; 3]);
        window_bounds(&ct, 1.0e-3, &mut lo, &mut up);
        for j in 0..3 {
            assert!(lo[j] <= j && up[j] > j);
        }
    }

    #[test]
    fn iteration_schedule_matches_the_formula() {
        let s = iteration_sigma(60.0, 0, 3);
        assert!((s - 60.0 * 3f32.sqrt() * 4.0 / 63f32.sqrt()).abs() < 1e-4);
        // Variances add up to sigma_s^2.
        let v: f32 = (0..3).map(|i| iteration_sigma(60.0, i, 3).powi(2)).sum();
        assert!((v - 3600.0).abs() < 0.05, "{v}");
        assert!(
            (iteration_radius(60.0, 2, 3) - 3f32.sqrt() * iteration_sigma(60.0, 2, 3)).abs() < 1e-5
        );
    }

    #[test]
    fn flat_image_stays_flat_and_step_stays_sharp() {
        let (w, h) = (64usize, 20usize);
        let flat = Image3::new(w, h, [0.2f32, 0.5, 0.7].repeat(w * h)).unwrap();
        let out = filter(&flat, 60.0, 0.45);
        for (a, b) in out.data().iter().zip(flat.data()) {
            assert!((a - b).abs() < 1e-5);
        }

        let mut data = Vec::with_capacity(w * h * 3);
        for _y in 0..h {
            for x in 0..w {
                let v = if x < w / 2 { 0.1f32 } else { 0.9 };
                data.extend_from_slice(&[v, v, v]);
            }
        }
        let step = Image3::new(w, h, data).unwrap();
        let out = filter(&step, 60.0, 0.45);
        for y in 0..h {
            assert!((out.get(w / 2 - 1, y, 1) - 0.1).abs() < 1e-4);
            assert!((out.get(w / 2, y, 1) - 0.9).abs() < 1e-4);
        }
    }

    #[test]
    fn transpose_round_trips() {
        let img = Image3::new(3, 2, (0..18).map(|v| v as f32).collect()).unwrap();
        let t = img.transpose();
        assert_eq!((t.width(), t.height()), (2, 3));
        assert_eq!(t.get(1, 2, 1), img.get(2, 1, 1));
        assert_eq!(t.transpose(), img);
        assert!(Image3::new(3, 2, vec![0.0; 17]).is_err());
    }
}
