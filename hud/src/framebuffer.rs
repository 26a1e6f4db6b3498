//! `--display /dev/fb0`: the HUD on a board's screen through the Linux framebuffer.
//!
//! The geometry (visible size, bits per pixel, line stride) comes from sysfs
//! (`/sys/class/graphics/fbN/{virtual_size,bits_per_pixel,stride}`), which exposes what the
//! FBIOGET_*SCREENINFO ioctls return without unsafe code. Pixels are written in the layouts
//! framebuffer drivers use in practice: 32 bpp XRGB8888 and 24 bpp RGB888 (both stored
//! B, G, R in memory, little-endian), and 16 bpp RGB565. The HUD is centred and clipped.

use std::fs::{File, OpenOptions};
use std::io::{Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use edge_depth_runtime::live::FrameStatus;
use edge_depth_runtime::{Error, Result};
use image::RgbImage;

use crate::HudOutput;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FbGeometry {
    pub width: u32,
    pub height: u32,
    pub bits_per_pixel: u32,
    /// Bytes per line (`line_length`), at least `width * bits_per_pixel / 8`.
    pub stride: usize,
}

impl FbGeometry {
    /// Reads the geometry of `/dev/fbN` from `/sys/class/graphics/fbN`.
    pub fn from_sysfs(device: &Path) -> Result<Self> {
        let name = device.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        Self::from_sysfs_dir(device, &Path::new("/sys/class/graphics").join(name))
    }

    /// As [`FbGeometry::from_sysfs`] with the sysfs folder given (tests use a copy of one).
    pub fn from_sysfs_dir(device: &Path, dir: &Path) -> Result<Self> {
        let dev = device.display().to_string();
        let read = |file: &str| -> Result<String> {
            std::fs::read_to_string(dir.join(file)).map(|s| s.trim().to_owned()).map_err(|e| {
                Error::bad_source(
                    &dev,
                    format!("not a framebuffer? cannot read {}: {e}", dir.join(file).display()),
                )
            })
        };
        let bad = |what: &str, v: &str| {
            Error::bad_source(&dev, format!("unreadable framebuffer {what} {v:?}"))
        };
        let size = read("virtual_size")?;
        let (w, h) = size.split_once(',').ok_or_else(|| bad("size", &size))?;
        let bpp = read("bits_per_pixel")?;
        let stride = read("stride")?;
        Ok(FbGeometry {
            width: w.trim().parse().map_err(|_| bad("size", &size))?,
            height: h.trim().parse().map_err(|_| bad("size", &size))?,
            bits_per_pixel: bpp.parse().map_err(|_| bad("depth", &bpp))?,
            stride: stride.parse().map_err(|_| bad("stride", &stride))?,
        })
    }

    fn bytes_per_pixel(&self) -> usize {
        self.bits_per_pixel as usize / 8
    }
}

pub struct FramebufferOutput {
    path: PathBuf,
    file: File,
    geometry: FbGeometry,
    screen: Vec<u8>,
}

impl FramebufferOutput {
    /// Opens a framebuffer device, geometry from sysfs.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let geometry = FbGeometry::from_sysfs(path)?;
        Self::with_geometry(path, geometry)
    }

    /// Opens `path` (a device or a plain file) as a framebuffer of `geometry`.
    pub fn with_geometry(path: impl AsRef<Path>, geometry: FbGeometry) -> Result<Self> {
        let path = path.as_ref();
        let dev = path.display().to_string();
        if !matches!(geometry.bits_per_pixel, 16 | 24 | 32) {
            return Err(Error::bad_source(
                dev,
                format!("framebuffer has {} bits per pixel; edge-depth can draw 16 (RGB565), 24 or 32 (XRGB8888)", geometry.bits_per_pixel),
            ));
        }
        let line = geometry.width as usize * geometry.bytes_per_pixel();
        if geometry.width == 0 || geometry.height == 0 || geometry.stride < line {
            return Err(Error::bad_source(
                dev,
                format!("framebuffer geometry {}x{} with a {}-byte stride is inconsistent (a line needs {line} bytes)", geometry.width, geometry.height, geometry.stride),
            ));
        }
        let file = OpenOptions::new().write(true).open(path).map_err(|e| Error::io(path, e))?;
        let screen = vec![0; geometry.stride * geometry.height as usize];
        Ok(FramebufferOutput { path: path.to_path_buf(), file, geometry, screen })
    }

    pub fn geometry(&self) -> FbGeometry {
        self.geometry
    }

    fn blit(&mut self, img: &RgbImage) {
        let g = self.geometry;
        let bpp = g.bytes_per_pixel();
        let (w, h) = (img.width().min(g.width), img.height().min(g.height));
        let (x0, y0) = ((g.width - w) / 2, (g.height - h) / 2);
        // Crop the centre of an image larger than the screen.
        let (sx, sy) = ((img.width() - w) / 2, (img.height() - h) / 2);
        for y in 0..h {
            let row = (y0 + y) as usize * g.stride + x0 as usize * bpp;
            for x in 0..w {
                let [r, gr, b] = img.get_pixel(sx + x, sy + y).0;
                let at = row + x as usize * bpp;
                match bpp {
                    4 => self.screen[at..at + 4].copy_from_slice(&[b, gr, r, 0xFF]),
                    3 => self.screen[at..at + 3].copy_from_slice(&[b, gr, r]),
                    _ => {
                        let v = ((r as u16 >> 3) << 11) | ((gr as u16 >> 2) << 5) | (b as u16 >> 3);
                        self.screen[at..at + 2].copy_from_slice(&v.to_le_bytes());
                    }
                }
            }
        }
    }
}

impl HudOutput for FramebufferOutput {
    fn show(&mut self, hud: &RgbImage, _: &FrameStatus) -> Result<()> {
        self.blit(hud);
        // One write of the whole screen from offset 0: the frame appears in one piece.
        self.file
            .seek(SeekFrom::Start(0))
            .and_then(|_| self.file.write_all(&self.screen))
            .map_err(|e| Error::io(&self.path, e))
    }
}
