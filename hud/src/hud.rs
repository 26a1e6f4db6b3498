//! The HUD layout. Everything is drawn through embedded-graphics onto a generic
//! `DrawTarget<Color = Rgb888>`, so the same code drives an SPI panel's driver, the Linux
//! framebuffer (via [`crate::RgbCanvas`]) or a PNG.
//!
//! ```text
//! +-----------------+-----------------+
//! |  camera         |  depth (magma) #|   # = scale bar: near (top) .. far (bottom), metres
//! +-----------------+-----------------+
//! | 29.8 fps  latency 41.2 / 33.3 ms  |   latency green within budget, red on a miss
//! | tiny.onnx fp32   drop 12  miss 3  |
//! +-----------------------------------+
//! ```

use edge_depth_runtime::live::FrameStatus;
use edge_depth_runtime::postprocess::{magma, DepthMap, MIN_INVERSE};
use embedded_graphics::image::{Image, ImageRaw};
use embedded_graphics::mono_font::ascii::FONT_6X10;
use embedded_graphics::mono_font::MonoTextStyle;
use embedded_graphics::pixelcolor::Rgb888;
use embedded_graphics::prelude::*;
use embedded_graphics::primitives::{PrimitiveStyle, Rectangle};
use embedded_graphics::text::{Baseline, Text};
use image::imageops::FilterType;
use image::RgbImage;

use crate::RgbCanvas;

/// Height of the status bar under the images: two lines of the 6x10 font with margins.
const BAR_HEIGHT: u32 = 26;
const SCALE_WIDTH: u32 = 8;
const BAR_BG: Rgb888 = Rgb888::new(16, 16, 24);
const OK: Rgb888 = Rgb888::new(96, 220, 96);
const MISS: Rgb888 = Rgb888::new(255, 64, 48);
const TEXT: Rgb888 = Rgb888::new(230, 230, 230);

/// What the HUD says about the model.
#[derive(Debug, Clone)]
pub struct HudInfo {
    pub model: String,
    /// `fp32`, `fp16`, `int8` (see `edge-depth info`).
    pub precision: String,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// Camera left, depth right.
    SideBySide,
    /// Depth blended half over the camera image.
    Overlay,
}

#[derive(Debug, Clone)]
pub struct Hud {
    pub info: HudInfo,
    pub layout: Layout,
    /// Width of one image pane in pixels; the height follows the camera's aspect ratio.
    pub pane_width: u32,
}

impl Hud {
    pub fn new(info: HudInfo, layout: Layout) -> Self {
        Hud { info, layout, pane_width: 320 }
    }

    fn pane_size(&self, camera_w: u32, camera_h: u32) -> (u32, u32) {
        let w = self.pane_width.max(SCALE_WIDTH * 4);
        let h = ((w as u64 * camera_h as u64) / camera_w.max(1) as u64).max(1) as u32;
        (w, h)
    }

    /// The size [`Hud::render`] produces for a camera image of this size.
    pub fn canvas_size(&self, camera_w: u32, camera_h: u32) -> (u32, u32) {
        let (w, h) = self.pane_size(camera_w, camera_h);
        let panes = if self.layout == Layout::SideBySide { 2 } else { 1 };
        (w * panes, h + BAR_HEIGHT)
    }

    /// Renders into a new image of [`Hud::canvas_size`].
    pub fn render(&self, camera: &RgbImage, depth: &DepthMap, status: &FrameStatus) -> RgbImage {
        let (w, h) = self.canvas_size(camera.width(), camera.height());
        let mut img = RgbImage::new(w, h);
        match self.draw(&mut RgbCanvas::new(&mut img), camera, depth, status) {
            Ok(()) => img,
            Err(never) => match never {},
        }
    }

    /// Draws the HUD with its top-left corner at the target's origin.
    pub fn draw<D: DrawTarget<Color = Rgb888>>(
        &self,
        target: &mut D,
        camera: &RgbImage,
        depth: &DepthMap,
        status: &FrameStatus,
    ) -> Result<(), D::Error> {
        let (pw, ph) = self.pane_size(camera.width(), camera.height());
        let cam = image::imageops::resize(camera, pw, ph, FilterType::Triangle);
        let colour = depth
            .resized(pw as usize, ph as usize)
            .map(|d| d.colorize())
            .unwrap_or_else(|_| RgbImage::new(pw, ph));
        let depth_x = match self.layout {
            Layout::SideBySide => {
                draw_image(target, &cam, 0)?;
                draw_image(target, &colour, pw as i32)?;
                pw as i32
            }
            Layout::Overlay => {
                draw_image(target, &blend(&cam, &colour), 0)?;
                0
            }
        };
        self.draw_scale(
            target,
            depth,
            Point::new(depth_x + pw as i32 - SCALE_WIDTH as i32 - 4, 4),
            ph.saturating_sub(8),
        )?;
        self.draw_status(target, status, ph)
    }

    /// A vertical magma gradient, near (bright) at the top, with the depths of both ends.
    fn draw_scale<D: DrawTarget<Color = Rgb888>>(
        &self,
        target: &mut D,
        depth: &DepthMap,
        at: Point,
        height: u32,
    ) -> Result<(), D::Error> {
        let Some((lo, hi)) = depth.color_range() else { return Ok(()) };
        if height < 24 {
            return Ok(());
        }
        for y in 0..height {
            let t = 1.0 - y as f32 / (height - 1) as f32;
            let [r, g, b] = magma(t);
            Rectangle::new(at + Point::new(0, y as i32), Size::new(SCALE_WIDTH, 1))
                .into_styled(PrimitiveStyle::with_fill(Rgb888::new(r, g, b)))
                .draw(target)?;
        }
        let style = MonoTextStyle::new(&FONT_6X10, TEXT);
        let near = scale_label(hi);
        let far = scale_label(lo);
        let right = |s: &str| at.x - 2 - 6 * s.len() as i32;
        // On a dark backing: the labels sit over the depth image, whose near end is nearly white.
        for (text, y, baseline) in
            [(&near, at.y, Baseline::Top), (&far, at.y + height as i32, Baseline::Bottom)]
        {
            let top = if baseline == Baseline::Top { y } else { y - 10 };
            Rectangle::new(
                Point::new(right(text) - 1, top),
                Size::new(6 * text.len() as u32 + 2, 10),
            )
            .into_styled(PrimitiveStyle::with_fill(BAR_BG))
            .draw(target)?;
            Text::with_baseline(text, Point::new(right(text), y), style, baseline).draw(target)?;
        }
        Ok(())
    }

    fn draw_status<D: DrawTarget<Color = Rgb888>>(
        &self,
        target: &mut D,
        status: &FrameStatus,
        top: u32,
    ) -> Result<(), D::Error> {
        let width = target.bounding_box().size.width;
        Rectangle::new(Point::new(0, top as i32), Size::new(width, BAR_HEIGHT))
            .into_styled(PrimitiveStyle::with_fill(BAR_BG))
            .draw(target)?;
        let text = MonoTextStyle::new(&FONT_6X10, TEXT);
        let line1 = Point::new(4, top as i32 + 3);
        let line2 = Point::new(4, top as i32 + 14);
        // A single pane (overlay) has room for about 26 characters a line: drop the words.
        let narrow = width < 40 * 6;
        let fps = if narrow {
            format!("{:.1} fps ", status.fps)
        } else {
            format!("{:5.1} fps  latency ", status.fps)
        };
        let next = Text::with_baseline(&fps, line1, text, Baseline::Top).draw(target)?;
        let (latency, colour) = match status.budget_ms {
            Some(b) => (
                format!("{:.1} / {:.1} ms", status.latency_ms, b),
                if status.missed { MISS } else { OK },
            ),
            None => (format!("{:.1} ms", status.latency_ms), TEXT),
        };
        Text::with_baseline(&latency, next, MonoTextStyle::new(&FONT_6X10, colour), Baseline::Top)
            .draw(target)?;
        let info = if narrow {
            format!(
                "{} {} d{} m{}",
                self.info.model, self.info.precision, status.dropped, status.misses
            )
        } else {
            format!(
                "{} {}  drop {}  miss {}",
                self.info.model, self.info.precision, status.dropped, status.misses
            )
        };
        Text::with_baseline(&info, line2, text, Baseline::Top).draw(target)?;
        Ok(())
    }
}

fn draw_image<D: DrawTarget<Color = Rgb888>>(
    target: &mut D,
    img: &RgbImage,
    x: i32,
) -> Result<(), D::Error> {
    // `ImageRaw<Rgb888>` reads 3 bytes per pixel, R G B, which is `RgbImage`'s layout.
    let raw = ImageRaw::<Rgb888>::new(img.as_raw(), img.width());
    Image::new(&raw, Point::new(x, 0)).draw(target)
}

fn blend(a: &RgbImage, b: &RgbImage) -> RgbImage {
    let mut out = a.clone();
    for (o, &y) in out.iter_mut().zip(b.as_raw()) {
        *o = ((*o as u16 + y as u16) / 2) as u8;
    }
    out
}

/// Depths past this are labelled `>1km`: an inverse depth of 0 (sky) would otherwise read as
/// "1000000m", a number no model measured.
const FAR_LABEL_METRES: f32 = 1000.0;

/// The scale bar's label for an inverse depth.
fn scale_label(inverse: f32) -> String {
    if inverse.is_nan() {
        return "-".into();
    }
    let metres = 1.0 / inverse.max(MIN_INVERSE);
    if metres > FAR_LABEL_METRES {
        ">1km".into()
    } else {
        format_metres(metres)
    }
}

/// `0.85m`, `12.3m`, `140m`: three significant figures at most, short enough for the scale.
fn format_metres(m: f32) -> String {
    if !m.is_finite() {
        "-".into()
    } else if m < 10.0 {
        format!("{m:.2}m")
    } else if m < 100.0 {
        format!("{m:.1}m")
    } else {
        format!("{m:.0}m")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pixel(c: Rgb888) -> [u8; 3] {
        [c.r(), c.g(), c.b()]
    }

    /// Row 21: an inverse depth of 0 was labelled "1000000m", white on the colour map's light end.
    #[test]
    fn row_21_far_label_is_honest_and_readable() {
        assert_eq!(scale_label(0.0), ">1km");
        assert_eq!(scale_label(-0.5), ">1km");
        assert_eq!(scale_label(0.5), "2.00m");
        assert_eq!(scale_label(f32::NAN), "-");
        // A map whose far end is the sky (0) and whose near end is bright over the label's spot.
        let (w, h) = (80usize, 48usize);
        let inverse: Vec<f32> = (0..w * h).map(|i| if i % w < 8 { 0.0 } else { 2.0 }).collect();
        let depth = DepthMap::new(w, h, inverse).unwrap();
        let camera = RgbImage::from_pixel(160, 120, image::Rgb([255, 255, 255]));
        let status = FrameStatus {
            latency_ms: 1.0,
            infer_ms: 1.0,
            budget_ms: None,
            missed: false,
            fps: 1.0,
            frames: 1,
            dropped: 0,
            misses: 0,
        };
        let mut hud =
            Hud::new(HudInfo { model: "m".into(), precision: "fp32".into() }, Layout::SideBySide);
        hud.pane_width = 160;
        let img = hud.render(&camera, &depth, &status);
        // The far label's box: 4 characters left of the bar, at the bar's bottom.
        let (pw, ph) = (160i32, 120i32);
        let bar_x = pw + pw - SCALE_WIDTH as i32 - 4;
        let bottom = 4 + ph - 8;
        let (x0, x1) = (bar_x - 2 - 24, bar_x - 2);
        let allowed = [pixel(BAR_BG), pixel(TEXT)];
        let mut text = 0;
        for y in bottom - 10..bottom {
            for x in x0..x1 {
                let p = img.get_pixel(x as u32, y as u32).0;
                assert!(
                    allowed.contains(&p),
                    "({x}, {y}) is {p:?}: the label is not on its backing"
                );
                text += usize::from(p == pixel(TEXT));
            }
        }
        assert!(text > 20, "the label is drawn ({text} text pixels)");
    }
}
