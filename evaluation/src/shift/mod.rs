//! Texture-shifted inputs of the MonoFormer paper's robustness study (appendix): watercolor =
//! OpenCV `stylization(sigma_s = 60, sigma_r = 0.45)`, pencil sketch = OpenCV
//! `pencilSketch(sigma_s = 60, sigma_r = 0.07, shade_factor = 0.02)` (grey output), and neural
//! style transfer ([`style`], a trained network run through tract). [`set`] writes shifted sets.
//!
//! Both OpenCV effects are ported to Rust (no OpenCV at run time) on the domain-transform filter
//! of Gastal & Oliveira, SIGGRAPH 2011 ([`domain_transform`]). The functions take RGB and give
//! what OpenCV gives for the same pixels in BGR; `tests/shift_fidelity.rs` checks that against
//! opencv-python-headless by PSNR.

pub mod domain_transform;
mod npr;
pub mod set;
pub mod style;

use std::fmt;
use std::str::FromStr;

use image::{GrayImage, RgbImage};

use crate::{Error, Result};

/// The paper's watercolor spatial sigma (pixels).
pub const WATERCOLOR_SIGMA_S: f64 = 60.0;
/// The paper's watercolor range sigma (colour distance in [0, 1] units).
pub const WATERCOLOR_SIGMA_R: f64 = 0.45;
/// The paper's pencil-sketch spatial sigma.
pub const PENCIL_SIGMA_S: f64 = 60.0;
/// The paper's pencil-sketch range sigma.
pub const PENCIL_SIGMA_R: f64 = 0.07;
/// The paper's pencil-sketch shade factor.
pub const PENCIL_SHADE: f64 = 0.02;

/// Watercolor shift: OpenCV `stylization(img, 60, 0.45)`.
pub fn watercolor(img: &RgbImage) -> RgbImage {
    npr::stylize(img, WATERCOLOR_SIGMA_S as f32, WATERCOLOR_SIGMA_R as f32)
}

/// Pencil-sketch shift: the grey output of OpenCV `pencilSketch(img, 60, 0.07, 0.02)`.
pub fn pencil_sketch(img: &RgbImage) -> GrayImage {
    npr::sketch(img, PENCIL_SIGMA_S as f32, PENCIL_SIGMA_R as f32, PENCIL_SHADE as f32)
}

fn check_sigmas(sigma_s: f32, sigma_r: f32) -> Result<()> {
    if !(sigma_s.is_finite() && sigma_s > 0.0 && sigma_r.is_finite() && sigma_r > 0.0) {
        return Err(Error::Invalid(format!(
            "domain transform needs finite sigma_s > 0 and sigma_r > 0, got sigma_s={sigma_s}, sigma_r={sigma_r}"
        )));
    }
    Ok(())
}

/// OpenCV `stylization(img, sigma_s, sigma_r)` on an RGB image.
pub fn stylization(img: &RgbImage, sigma_s: f32, sigma_r: f32) -> Result<RgbImage> {
    check_sigmas(sigma_s, sigma_r)?;
    Ok(npr::stylize(img, sigma_s, sigma_r))
}

/// The grey output of OpenCV `pencilSketch(img, sigma_s, sigma_r, shade)` on an RGB image.
pub fn pencil_sketch_with(
    img: &RgbImage,
    sigma_s: f32,
    sigma_r: f32,
    shade: f32,
) -> Result<GrayImage> {
    check_sigmas(sigma_s, sigma_r)?;
    if !(shade.is_finite() && shade >= 0.0) {
        return Err(Error::Invalid(format!(
            "pencil sketch needs a finite shade factor >= 0, got {shade}"
        )));
    }
    Ok(npr::sketch(img, sigma_s, sigma_r, shade))
}

/// A texture shift of the robustness study.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ShiftKind {
    Watercolor,
    Pencil,
    /// Neural style transfer; implemented outside this module.
    Style,
}

impl ShiftKind {
    pub const ALL: [ShiftKind; 3] = [ShiftKind::Watercolor, ShiftKind::Pencil, ShiftKind::Style];

    /// The name used on command lines and in manifests.
    pub fn name(self) -> &'static str {
        match self {
            ShiftKind::Watercolor => "watercolor",
            ShiftKind::Pencil => "pencil",
            ShiftKind::Style => "style",
        }
    }

    /// The shift's definition for a manifest: which operation, with which parameters.
    pub fn params(self) -> serde_json::Value {
        match self {
            ShiftKind::Watercolor => serde_json::json!({
                "shift": "watercolor",
                "op": "cv2.stylization",
                "implementation": "edge-depth-eval shift (Rust port, domain transform NC filter)",
                "sigma_s": WATERCOLOR_SIGMA_S,
                "sigma_r": WATERCOLOR_SIGMA_R,
            }),
            ShiftKind::Pencil => serde_json::json!({
                "shift": "pencil",
                "op": "cv2.pencilSketch",
                "implementation": "edge-depth-eval shift (Rust port, domain transform window counts)",
                "sigma_s": PENCIL_SIGMA_S,
                "sigma_r": PENCIL_SIGMA_R,
                "shade_factor": PENCIL_SHADE,
                "output": "gray",
            }),
            ShiftKind::Style => {
                serde_json::json!({ "shift": "style", "op": "neural style transfer" })
            }
        }
    }
}

impl fmt::Display for ShiftKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for ShiftKind {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        ShiftKind::ALL.into_iter().find(|k| k.name() == s).ok_or_else(|| {
            Error::Invalid(format!("unknown shift {s:?} (expected watercolor, pencil or style)"))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Rgb;

    #[test]
    fn flat_image_pencil_is_white_and_watercolor_keeps_colour() {
        let img = RgbImage::from_pixel(48, 32, Rgb([40, 120, 200]));
        assert!(pencil_sketch(&img).pixels().all(|p| p.0[0] == 255));
        assert!(watercolor(&img).pixels().all(|p| p.0 == [40, 120, 200]));
    }

    #[test]
    fn strong_step_stays_sharp() {
        let (w, h) = (80u32, 24u32);
        let img = RgbImage::from_fn(w, h, |x, _| {
            if x < w / 2 {
                Rgb([30, 30, 30])
            } else {
                Rgb([220, 220, 220])
            }
        });
        let out = watercolor(&img);
        // Two pixels from the step the Sobel stencil no longer reaches it: no colour has leaked
        // across the step.
        for y in 0..h {
            assert_eq!(out.get_pixel(w / 2 - 2, y).0, [30, 30, 30]);
            assert_eq!(out.get_pixel(w / 2 + 1, y).0, [220, 220, 220]);
            // At the step the edge line is drawn dark.
            assert!(out.get_pixel(w / 2, y).0[0] < 100);
        }
        // The pencil draws a thin line (short windows across it), white away from it.
        let line =
            RgbImage::from_fn(
                w,
                h,
                |x, _| {
                    if x == 40 || x == 41 {
                        Rgb([230; 3])
                    } else {
                        Rgb([20; 3])
                    }
                },
            );
        let p = pencil_sketch(&line);
        assert!(p.get_pixel(40, h / 2).0[0] < 200, "{}", p.get_pixel(40, h / 2).0[0]);
        assert_eq!(p.get_pixel(2, h / 2).0[0], 255);
    }

    #[test]
    fn textured_region_is_darker_in_pencil() {
        let img = RgbImage::from_fn(64, 64, |x, y| {
            let v = if (x + y) % 2 == 0 { 90 } else { 110 };
            Rgb([v, v, v])
        });
        let p = pencil_sketch(&img);
        assert!(p.pixels().all(|q| q.0[0] < 128), "checkerboard texture should draw dark");
    }

    #[test]
    fn kinds_parse_and_describe_themselves() {
        for k in ShiftKind::ALL {
            assert_eq!(k.name().parse::<ShiftKind>().unwrap(), k);
            assert_eq!(k.params()["shift"], k.name());
        }
        assert!("sketch".parse::<ShiftKind>().is_err());
        assert_eq!(ShiftKind::Pencil.params()["shade_factor"].as_f64(), Some(0.02));
        assert_eq!(ShiftKind::Watercolor.params()["sigma_r"].to_string(), "0.45");
    }

    #[test]
    fn bad_parameters_are_rejected() {
        let img = RgbImage::new(4, 4);
        assert!(stylization(&img, 0.0, 0.45).is_err());
        assert!(stylization(&img, 60.0, f32::NAN).is_err());
        assert!(pencil_sketch_with(&img, 60.0, 0.07, -1.0).is_err());
        assert!(pencil_sketch_with(&img, 60.0, 0.07, 0.02).is_ok());
        assert_eq!(stylization(&RgbImage::new(0, 0), 60.0, 0.45).unwrap().dimensions(), (0, 0));
    }
}
