//! An embedded-graphics draw target over an `image::RgbImage`, so the HUD drawn for a board's
//! display can also be encoded (PNG, JPEG) and tested without hardware.

use embedded_graphics::pixelcolor::{Rgb888, RgbColor};
use embedded_graphics::prelude::*;
use image::RgbImage;

pub struct RgbCanvas<'a> {
    image: &'a mut RgbImage,
}

impl<'a> RgbCanvas<'a> {
    pub fn new(image: &'a mut RgbImage) -> Self {
        RgbCanvas { image }
    }
}

impl OriginDimensions for RgbCanvas<'_> {
    fn size(&self) -> Size {
        Size::new(self.image.width(), self.image.height())
    }
}

impl DrawTarget for RgbCanvas<'_> {
    type Color = Rgb888;
    type Error = core::convert::Infallible;

    fn draw_iter<I: IntoIterator<Item = Pixel<Rgb888>>>(&mut self, pixels: I) -> Result<(), Self::Error> {
        let (w, h) = self.image.dimensions();
        for Pixel(p, c) in pixels {
            // Drawing outside the image is clipped, as display drivers do.
            if p.x >= 0 && p.y >= 0 && (p.x as u32) < w && (p.y as u32) < h {
                self.image.put_pixel(p.x as u32, p.y as u32, image::Rgb([c.r(), c.g(), c.b()]));
            }
        }
        Ok(())
    }
}
