//! The picture of one frame's drift: input | reference depth | model depth | difference, side by
//! side at the model's resolution. Both depth panels share the reference's colour range, so a
//! shifted colour is a changed depth; the difference panel maps |model - reference| inverse depth,
//! relative to the reference's range, onto magma with full scale at `DIFF_FULL_SCALE`.

use edge_depth_runtime::postprocess::{magma, DepthMap};
use image::{Rgb, RgbImage};

use crate::{Error, Result};

/// The relative difference (of the reference's inverse-depth range) drawn brightest: 10%.
pub const DIFF_FULL_SCALE: f32 = 0.1;
/// Grey gap between panels, in pixels.
const GAP: u32 = 4;

/// Four panels of `reference`'s size; `input` is resized to it.
pub fn drift_picture(input: &RgbImage, reference: &DepthMap, model: &DepthMap) -> Result<RgbImage> {
    let (w, h) = (reference.width as u32, reference.height as u32);
    if (model.width, model.height) != (reference.width, reference.height) {
        return Err(Error::Invalid(format!(
            "drift picture: the model's map is {}x{}, the reference's {w}x{h}",
            model.width, model.height
        )));
    }
    if w == 0 || h == 0 {
        return Err(Error::Invalid("drift picture: empty depth map".into()));
    }
    let (lo, hi) = reference.color_range().unwrap_or((0.0, 1.0));
    let range = if hi > lo { hi - lo } else { 1.0 };
    let colour = |v: f32| match v.is_finite() {
        true => Rgb(magma(((v - lo) / range).clamp(0.0, 1.0))),
        false => Rgb([0, 0, 0]),
    };
    let mut out = RgbImage::from_pixel(4 * w + 3 * GAP, h, Rgb([128, 128, 128]));
    let photo = image::imageops::resize(input, w, h, image::imageops::FilterType::Triangle);
    image::imageops::replace(&mut out, &photo, 0, 0);
    for y in 0..h {
        for x in 0..w {
            let i = (y * w + x) as usize;
            let (r, m) = (reference.inverse[i], model.inverse[i]);
            out.put_pixel(w + GAP + x, y, colour(r));
            out.put_pixel(2 * (w + GAP) + x, y, colour(m));
            let d = ((m - r).abs() / range / DIFF_FULL_SCALE).clamp(0.0, 1.0);
            let d = if d.is_nan() { Rgb([0, 255, 0]) } else { Rgb(magma(d)) };
            out.put_pixel(3 * (w + GAP) + x, y, d);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn map(w: usize, h: usize, f: impl Fn(usize) -> f32) -> DepthMap {
        DepthMap { width: w, height: h, inverse: (0..w * h).map(f).collect() }
    }

    #[test]
    fn panels_show_input_both_maps_on_one_scale_and_the_difference() {
        let input = RgbImage::from_pixel(64, 32, Rgb([200, 10, 10]));
        let reference = map(16, 8, |i| 0.1 + (i % 16) as f32 * 0.05);
        let mut model = reference.clone();
        model.inverse[5] += 0.2;
        let pic = drift_picture(&input, &reference, &model).unwrap();
        assert_eq!(pic.dimensions(), (4 * 16 + 3 * GAP, 8));
        assert_eq!(pic.get_pixel(3, 3), &Rgb([200, 10, 10]));
        let (panel_ref, panel_model, panel_diff) = (16 + GAP, 2 * (16 + GAP), 3 * (16 + GAP));
        // Equal pixels look equal in both depth panels; the changed one does not.
        assert_eq!(pic.get_pixel(panel_ref + 7, 2), pic.get_pixel(panel_model + 7, 2));
        assert_ne!(pic.get_pixel(panel_ref + 5, 0), pic.get_pixel(panel_model + 5, 0));
        // The difference panel is dark where the maps agree and bright where they do not.
        assert_eq!(pic.get_pixel(panel_diff + 7, 2), &Rgb(magma(0.0)));
        assert_eq!(pic.get_pixel(panel_diff + 5, 0), &Rgb(magma(1.0)));
        let other = map(8, 8, |_| 1.0);
        assert!(drift_picture(&input, &reference, &other).is_err());
    }
}
