//! Writes the MJPEG seeds (`fuzz/make-seeds` runs it): small JPEG frames back to back, one with
//! an EXIF thumbnail inside its APP1 segment (the case a byte search for FF D9 gets wrong), and a
//! stream cut inside its last frame.

use edge_depth_runtime::source::camera::encode_jpeg;
use image::{Rgb, RgbImage};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = std::env::args().nth(1).ok_or("usage: seed_mjpeg DIR")?;
    let frame = |w: u32, h: u32, seed: u8| {
        RgbImage::from_fn(w, h, |x, y| Rgb([(x * 30) as u8 ^ seed, (y * 40) as u8, seed]))
    };
    let a = encode_jpeg(&frame(16, 8, 1), 50)?;
    let b = encode_jpeg(&frame(8, 8, 90), 50)?;
    let thumb = encode_jpeg(&frame(4, 4, 200), 30)?;
    let mut payload = b"Exif\0\0MM\0\x2a\0\0\0\x08".to_vec();
    payload.extend_from_slice(&thumb);
    let mut with_thumb = vec![0xFF, 0xD8, 0xFF, 0xE1];
    with_thumb.extend_from_slice(&u16::try_from(payload.len() + 2)?.to_be_bytes());
    with_thumb.extend_from_slice(&payload);
    with_thumb.extend_from_slice(&b[2..]);
    std::fs::create_dir_all(&dir)?;
    std::fs::write(format!("{dir}/two_frames.mjpeg"), [a.clone(), b.clone()].concat())?;
    std::fs::write(format!("{dir}/exif_thumbnail.mjpeg"), [with_thumb, a.clone()].concat())?;
    std::fs::write(format!("{dir}/cut.mjpeg"), [&a[..], &b[..b.len() / 2]].concat())?;
    Ok(())
}
