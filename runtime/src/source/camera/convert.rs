//! Camera pixel formats to RGB, as pure functions over byte buffers, so the conversions run (and
//! are tested) the same on hosts without V4L2.
//!
//! YUYV and NV12 use BT.601 limited range ("studio swing", Y 16..235), what UVC webcams and most
//! SoC ISPs deliver; the fixed-point constants are the usual 8-bit ones (ITU-R BT.601, scaled by
//! 256). Lines may be padded: `stride` is the byte length of one line of the luma (or packed)
//! plane, as the driver reports it in `bytesperline`.

use std::fmt;
use std::str::FromStr;

use image::RgbImage;

use crate::source::colour::{Bt601, Range};

/// What a capture buffer holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PixelFormat {
    /// Packed 4:2:2, `Y0 U Y1 V` per two pixels.
    Yuyv,
    /// Planar 4:2:0: a Y plane, then one plane of interleaved `U V` at half resolution.
    Nv12,
    /// One JPEG per buffer.
    Mjpeg,
}

impl PixelFormat {
    pub const ALL: [PixelFormat; 3] = [PixelFormat::Mjpeg, PixelFormat::Yuyv, PixelFormat::Nv12];

    /// The V4L2 FourCC code.
    pub fn fourcc(self) -> [u8; 4] {
        match self {
            PixelFormat::Yuyv => *b"YUYV",
            PixelFormat::Nv12 => *b"NV12",
            PixelFormat::Mjpeg => *b"MJPG",
        }
    }

    pub fn from_fourcc(code: [u8; 4]) -> Option<Self> {
        PixelFormat::ALL.into_iter().find(|f| f.fourcc() == code)
    }

    pub fn name(self) -> &'static str {
        match self {
            PixelFormat::Yuyv => "yuyv",
            PixelFormat::Nv12 => "nv12",
            PixelFormat::Mjpeg => "mjpeg",
        }
    }

    /// Bytes of a tightly packed line of the first plane (0 for compressed formats).
    pub fn min_stride(self, width: u32) -> usize {
        match self {
            PixelFormat::Yuyv => width as usize * 2,
            PixelFormat::Nv12 => width as usize,
            PixelFormat::Mjpeg => 0,
        }
    }
}

impl fmt::Display for PixelFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for PixelFormat {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "yuyv" | "yuy2" => Ok(PixelFormat::Yuyv),
            "nv12" => Ok(PixelFormat::Nv12),
            "mjpeg" | "mjpg" | "jpeg" => Ok(PixelFormat::Mjpeg),
            _ => Err(format!("unknown pixel format {s:?} (mjpeg, yuyv, nv12)")),
        }
    }
}

/// One capture buffer as the device (or a recording) delivered it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RawFrame {
    pub format: PixelFormat,
    /// The negotiated size; a decoded frame of another size is rejected.
    pub width: u32,
    pub height: u32,
    /// Bytes per line of the first plane; ignored for MJPEG.
    pub stride: usize,
    pub data: Vec<u8>,
}

/// Decodes `raw` to RGB. Errors say what is wrong with the buffer (short, odd size, not a whole
/// JPEG, wrong size) so the caller can skip the frame and count it.
pub fn to_rgb(raw: &RawFrame) -> Result<RgbImage, String> {
    let (w, h) = (raw.width, raw.height);
    if w == 0 || h == 0 {
        return Err(format!("frame size {w}x{h} is empty"));
    }
    match raw.format {
        PixelFormat::Yuyv => yuyv_to_rgb(&raw.data, w, h, raw.stride),
        PixelFormat::Nv12 => nv12_to_rgb(&raw.data, w, h, raw.stride),
        PixelFormat::Mjpeg => {
            let img = decode_jpeg(&raw.data)?;
            if img.dimensions() != (w, h) {
                return Err(format!(
                    "JPEG is {}x{}, the stream was negotiated at {w}x{h}",
                    img.width(),
                    img.height()
                ));
            }
            Ok(img)
        }
    }
}

fn check_stride(format: PixelFormat, w: u32, stride: usize) -> Result<(), String> {
    let min = format.min_stride(w);
    if stride < min {
        return Err(format!(
            "{format} line stride {stride} is shorter than {min} bytes for width {w}"
        ));
    }
    Ok(())
}

fn check_len(format: PixelFormat, w: u32, h: u32, len: usize, need: usize) -> Result<(), String> {
    if len < need {
        return Err(format!(
            "{format} buffer has {len} bytes, a {w}x{h} frame needs {need} (truncated frame?)"
        ));
    }
    Ok(())
}

/// BT.601 limited range, as V4L2 delivers YUYV and NV12 (the same conversion as Y4M's).
#[inline]
fn yuv_to_rgb(y: u8, u: u8, v: u8) -> [u8; 3] {
    LIMITED.rgb(y, u, v)
}

const LIMITED: Bt601 = Bt601::new(Range::Limited);

pub fn yuyv_to_rgb(data: &[u8], w: u32, h: u32, stride: usize) -> Result<RgbImage, String> {
    if !w.is_multiple_of(2) {
        return Err(format!("yuyv frames need an even width, got {w}"));
    }
    check_stride(PixelFormat::Yuyv, w, stride)?;
    let line = w as usize * 2;
    check_len(PixelFormat::Yuyv, w, h, data.len(), stride * (h as usize - 1) + line)?;
    let mut out = vec![0u8; w as usize * h as usize * 3];
    for (row, dst) in out.chunks_exact_mut(w as usize * 3).enumerate() {
        let src = &data[row * stride..row * stride + line];
        for (quad, px) in src.chunks_exact(4).zip(dst.chunks_exact_mut(6)) {
            px[..3].copy_from_slice(&yuv_to_rgb(quad[0], quad[1], quad[3]));
            px[3..].copy_from_slice(&yuv_to_rgb(quad[2], quad[1], quad[3]));
        }
    }
    RgbImage::from_raw(w, h, out)
        .ok_or_else(|| format!("{w}x{h}: converted buffer does not fit the image"))
}

pub fn nv12_to_rgb(data: &[u8], w: u32, h: u32, stride: usize) -> Result<RgbImage, String> {
    if !w.is_multiple_of(2) || !h.is_multiple_of(2) {
        return Err(format!("nv12 frames need an even width and height, got {w}x{h}"));
    }
    check_stride(PixelFormat::Nv12, w, stride)?;
    let (wu, hu) = (w as usize, h as usize);
    let chroma = stride * hu;
    check_len(PixelFormat::Nv12, w, h, data.len(), chroma + stride * (hu / 2 - 1) + wu)?;
    let mut out = vec![0u8; wu * hu * 3];
    for (row, dst) in out.chunks_exact_mut(wu * 3).enumerate() {
        let luma = &data[row * stride..row * stride + wu];
        let uv = &data[chroma + (row / 2) * stride..chroma + (row / 2) * stride + wu];
        for (x, px) in dst.chunks_exact_mut(3).enumerate() {
            let c = x & !1;
            px.copy_from_slice(&yuv_to_rgb(luma[x], uv[c], uv[c + 1]));
        }
    }
    RgbImage::from_raw(w, h, out)
        .ok_or_else(|| format!("{w}x{h}: converted buffer does not fit the image"))
}

/// Decodes one MJPEG buffer. A buffer that does not end in the EOI marker is refused: decoders
/// fill a cut-off JPEG with grey, and a half-grey frame would be inferred as a real scene.
/// UVC cameras pad buffers with zeros after EOI, which is accepted.
pub fn decode_jpeg(data: &[u8]) -> Result<RgbImage, String> {
    if !data.starts_with(&[0xFF, 0xD8]) {
        return Err(format!("not a JPEG ({} bytes without a start marker)", data.len()));
    }
    let end = data.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
    if !data[..end].ends_with(&[0xFF, 0xD9]) {
        return Err(format!("truncated JPEG ({} bytes, no end marker)", data.len()));
    }
    image::load_from_memory_with_format(&data[..end], image::ImageFormat::Jpeg)
        .map(|img| img.to_rgb8())
        .map_err(|e| format!("bad JPEG: {e}"))
}

/// RGB to BT.601 limited-range Y, U, V (the inverse of [`yuv_to_rgb`], to 8 bits).
fn rgb_to_yuv([r, g, b]: [u8; 3]) -> [u8; 3] {
    let (r, g, b) = (r as i32, g as i32, b as i32);
    let y = ((66 * r + 129 * g + 25 * b + 128) >> 8) + 16;
    let u = ((-38 * r - 74 * g + 112 * b + 128) >> 8) + 128;
    let v = ((112 * r - 94 * g - 18 * b + 128) >> 8) + 128;
    [y.clamp(0, 255) as u8, u.clamp(0, 255) as u8, v.clamp(0, 255) as u8]
}

/// Encodes `rgb` as a YUYV buffer with `stride` bytes per line (padding bytes are 0x5A so a
/// decoder that ignores the stride shows it). Chroma is taken from the left pixel of each pair.
/// For recordings and tests: what a camera would deliver for this image.
pub fn encode_yuyv(rgb: &RgbImage, stride: usize) -> Vec<u8> {
    let (w, h) = (rgb.width() as usize, rgb.height() as usize);
    assert!(w % 2 == 0 && stride >= w * 2, "yuyv needs an even width and stride >= 2 * width");
    let mut out = vec![0x5A; stride * h];
    for y in 0..h {
        for x in (0..w).step_by(2) {
            let [y0, u, v] = rgb_to_yuv(rgb.get_pixel(x as u32, y as u32).0);
            let [y1, _, _] = rgb_to_yuv(rgb.get_pixel(x as u32 + 1, y as u32).0);
            out[y * stride + x * 2..y * stride + x * 2 + 4].copy_from_slice(&[y0, u, y1, v]);
        }
    }
    out
}

/// Encodes `rgb` as NV12 with `stride` bytes per line in both planes (chroma from the top-left
/// pixel of each 2x2 block). For recordings and tests.
pub fn encode_nv12(rgb: &RgbImage, stride: usize) -> Vec<u8> {
    let (w, h) = (rgb.width() as usize, rgb.height() as usize);
    assert!(w % 2 == 0 && h % 2 == 0 && stride >= w, "nv12 needs an even size and stride >= width");
    let mut out = vec![0x5A; stride * h + stride * h / 2];
    for y in 0..h {
        for x in 0..w {
            let [luma, u, v] = rgb_to_yuv(rgb.get_pixel(x as u32, y as u32).0);
            out[y * stride + x] = luma;
            if x % 2 == 0 && y % 2 == 0 {
                let at = stride * h + (y / 2) * stride + x;
                out[at] = u;
                out[at + 1] = v;
            }
        }
    }
    out
}

/// Encodes `rgb` as one MJPEG buffer.
pub fn encode_jpeg(rgb: &RgbImage, quality: u8) -> Result<Vec<u8>, String> {
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality)
        .encode_image(rgb)
        .map_err(|e| format!("encoding a {}x{} JPEG: {e}", rgb.width(), rgb.height()))?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> RgbImage {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../samples/chelsea.jpg");
        let img = image::open(path).expect("samples/chelsea.jpg").to_rgb8();
        image::imageops::crop_imm(&img, 10, 20, 96, 64).to_image()
    }

    fn mean_abs_diff(a: &RgbImage, b: &RgbImage) -> f64 {
        assert_eq!(a.dimensions(), b.dimensions());
        let sum: u64 = a
            .as_raw()
            .iter()
            .zip(b.as_raw())
            .map(|(x, y)| (*x as i32 - *y as i32).unsigned_abs() as u64)
            .sum();
        sum as f64 / a.as_raw().len() as f64
    }

    #[test]
    fn known_colours_convert_exactly() {
        // Limited-range black, white and full red (BT.601: Y 81, Cb 90, Cr 240).
        assert_eq!(yuv_to_rgb(16, 128, 128), [0, 0, 0]);
        assert_eq!(yuv_to_rgb(235, 128, 128), [255, 255, 255]);
        // (Y 81.48 rounds to 81: red decodes as 254.4, the exact value.)
        assert_eq!(yuv_to_rgb(81, 90, 240), [254, 0, 0]);
        // Out-of-range codes clamp instead of wrapping.
        assert_eq!(yuv_to_rgb(255, 255, 255), [255, 125, 255]);
        for rgb in
            [[0, 0, 0], [255, 255, 255], [255, 0, 0], [0, 255, 0], [0, 0, 255], [90, 160, 30]]
        {
            let back = {
                let [y, u, v] = rgb_to_yuv(rgb);
                yuv_to_rgb(y, u, v)
            };
            assert!(
                rgb.iter().zip(back).all(|(a, b)| (*a as i32 - b as i32).abs() <= 3),
                "{rgb:?} -> {back:?}"
            );
        }
    }

    #[test]
    fn yuyv_with_padded_stride_round_trips_a_real_image() {
        let rgb = sample();
        for stride in [96 * 2, 96 * 2 + 64] {
            let raw = RawFrame {
                format: PixelFormat::Yuyv,
                width: 96,
                height: 64,
                stride,
                data: encode_yuyv(&rgb, stride),
            };
            let back = to_rgb(&raw).unwrap();
            // 4:2:2 chroma subsampling of a photo loses a little colour detail, no more.
            let err = mean_abs_diff(&rgb, &back);
            assert!(err < 4.0, "stride {stride}: mean error {err}");
        }
    }

    #[test]
    fn nv12_with_padded_stride_round_trips_a_real_image() {
        let rgb = sample();
        for stride in [96, 128] {
            let raw = RawFrame {
                format: PixelFormat::Nv12,
                width: 96,
                height: 64,
                stride,
                data: encode_nv12(&rgb, stride),
            };
            let back = to_rgb(&raw).unwrap();
            let err = mean_abs_diff(&rgb, &back);
            assert!(err < 6.0, "stride {stride}: mean error {err}");
        }
    }

    #[test]
    fn ignoring_the_stride_would_be_visible() {
        // Guards the stride handling itself: the padded buffer read as tight is far off.
        let rgb = sample();
        let data = encode_yuyv(&rgb, 96 * 2 + 64);
        let wrong = yuyv_to_rgb(&data, 96, 64, 96 * 2).unwrap();
        assert!(mean_abs_diff(&rgb, &wrong) > 20.0);
    }

    #[test]
    fn short_and_odd_buffers_are_refused() {
        let rgb = sample();
        let mut data = encode_yuyv(&rgb, 192);
        data.truncate(data.len() - 1);
        let err = to_rgb(&RawFrame {
            format: PixelFormat::Yuyv,
            width: 96,
            height: 64,
            stride: 192,
            data,
        })
        .unwrap_err();
        assert!(err.contains("truncated"), "{err}");
        let err = yuyv_to_rgb(&[0; 64], 3, 2, 6).unwrap_err();
        assert!(err.contains("even width"), "{err}");
        let err = nv12_to_rgb(&[0; 64], 4, 4, 2).unwrap_err();
        assert!(err.contains("stride 2"), "{err}");
        let err = nv12_to_rgb(&[0; 95], 8, 8, 8).unwrap_err();
        assert!(err.contains("needs 96"), "{err}");
    }

    #[test]
    fn mjpeg_decodes_and_rejects_truncated_and_wrong_size_frames() {
        let rgb = sample();
        let mut jpeg = encode_jpeg(&rgb, 90).unwrap();
        let raw = RawFrame {
            format: PixelFormat::Mjpeg,
            width: 96,
            height: 64,
            stride: 0,
            data: jpeg.clone(),
        };
        assert!(mean_abs_diff(&rgb, &to_rgb(&raw).unwrap()) < 6.0);
        // Zero padding after EOI, as UVC cameras deliver it, is fine.
        jpeg.extend_from_slice(&[0; 100]);
        assert!(to_rgb(&RawFrame { data: jpeg.clone(), ..raw.clone() }).is_ok());

        let cut = jpeg[..jpeg.len() / 2].to_vec();
        let err = to_rgb(&RawFrame { data: cut, ..raw.clone() }).unwrap_err();
        assert!(err.contains("truncated JPEG"), "{err}");
        let err = to_rgb(&RawFrame { width: 640, height: 480, ..raw.clone() }).unwrap_err();
        assert!(err.contains("96x64") && err.contains("640x480"), "{err}");
        let err = to_rgb(&RawFrame { data: b"garbage".to_vec(), ..raw }).unwrap_err();
        assert!(err.contains("not a JPEG"), "{err}");
    }

    #[test]
    fn formats_parse_and_map_to_fourcc() {
        for f in PixelFormat::ALL {
            assert_eq!(f.name().parse::<PixelFormat>().unwrap(), f);
            assert_eq!(PixelFormat::from_fourcc(f.fourcc()), Some(f));
        }
        assert!("rgb3".parse::<PixelFormat>().unwrap_err().contains("mjpeg, yuyv, nv12"));
    }
}
