//! An embedded-graphics draw target over an `image::RgbImage`, so the HUD drawn for a board's
//! display can also be encoded (PNG, JPEG) and tested without hardware.

use embedded_graphics::pixelcolor::{Rgb888, RgbColor};
use embedded_graphics::prelude::*;
use embedded_graphics::primitives::Rectangle;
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

    fn draw_iter<I: IntoIterator<Item = Pixel<Rgb888>>>(
        &mut self,
        pixels: I,
    ) -> Result<(), Self::Error> {
        let (w, h) = self.image.dimensions();
        for Pixel(p, c) in pixels {
            // Drawing outside the image is clipped, as display drivers do.
            if p.x >= 0 && p.y >= 0 && (p.x as u32) < w && (p.y as u32) < h {
                self.image.put_pixel(p.x as u32, p.y as u32, image::Rgb([c.r(), c.g(), c.b()]));
            }
        }
        Ok(())
    }

    /// Images arrive as one contiguous block: write rows straight into the buffer instead of
    /// going pixel by pixel through `draw_iter` (several times faster for a camera pane).
    fn fill_contiguous<I: IntoIterator<Item = Rgb888>>(
        &mut self,
        area: &Rectangle,
        colors: I,
    ) -> Result<(), Self::Error> {
        let (w, h) = (self.image.width() as i32, self.image.height() as i32);
        let (x0, y0) = (area.top_left.x, area.top_left.y);
        let (aw, ah) = (area.size.width as i32, area.size.height as i32);
        let buf: &mut [u8] = self.image.as_mut();
        let mut colors = colors.into_iter();
        for y in y0..y0 + ah {
            for x in x0..x0 + aw {
                let Some(c) = colors.next() else { return Ok(()) };
                if x >= 0 && y >= 0 && x < w && y < h {
                    let at = (y as usize * w as usize + x as usize) * 3;
                    buf[at..at + 3].copy_from_slice(&[c.r(), c.g(), c.b()]);
                }
            }
        }
        Ok(())
    }
}
