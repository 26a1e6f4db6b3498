//! Byte-level entry points to the formats crate's parsers, for the fuzz targets (`fuzz/`). Each
//! takes arbitrary bytes, must return (an error is fine) and never panic, loop forever or
//! allocate without bound. Not an API: the readers' public functions take paths.

use std::io::Cursor;
use std::path::Path;

use crate::kitti::{self, CalibFile, Projection, Side};

const NAME: &str = "fuzz-input";

/// `gt_depths.npz`: the zip archive, then its `data.npy`.
pub fn npz(data: &[u8]) {
    let _ = crate::npy::read_gt_npz_from(Cursor::new(data), Path::new(NAME));
}

/// One `.npy` array (the header literal, then numeric or pickled object data).
pub fn npy(data: &[u8]) {
    let _ = crate::npy::read_npy(Cursor::new(data), NAME);
}

/// The pickle virtual machine alone.
pub fn pickle(data: &[u8]) {
    let _ = crate::pickle::load(Cursor::new(data));
}

/// KITTI `calib_cam_to_cam.txt` and `calib_velo_to_cam.txt` (the input split at its first NUL),
/// the projection built from them, and a few points projected through it.
pub fn kitti_calib(data: &[u8]) {
    let (cam, velo) = match data.iter().position(|&b| b == 0) {
        Some(i) => (&data[..i], &data[i + 1..]),
        None => (data, data),
    };
    let cam = CalibFile::parse(&String::from_utf8_lossy(cam), Path::new("cam_to_cam"));
    let velo = CalibFile::parse(&String::from_utf8_lossy(velo), Path::new("velo_to_cam"));
    for side in [Side::Left, Side::Right] {
        if let Ok(p) = Projection::from_calib(&cam, &velo, side) {
            // Bounded: a hostile S_rect asks for a huge map; only small ones are drawn.
            if p.width.saturating_mul(p.height) <= 1 << 16 {
                let _ = p.depth_map(&[
                    [5.0, 0.0, 0.0, 1.0],
                    [f32::NAN, 1.0, 1.0, 1.0],
                    [1e30, -1e30, 3.0, 0.0],
                ]);
            }
        }
    }
}

/// A velodyne scan, projected into the small ideal rig's camera.
pub fn velodyne(data: &[u8]) {
    let Ok(points) = kitti::parse_velodyne(data, Path::new(NAME)) else { return };
    let calib = kitti::layout::Calib::ideal_small();
    let cam = CalibFile::parse(&calib.cam_to_cam(), Path::new("cam_to_cam"));
    let velo = CalibFile::parse(&calib.velo_to_cam(), Path::new("velo_to_cam"));
    if let Ok(p) = Projection::from_calib(&cam, &velo, Side::Left) {
        let _ = p.depth_map(&points);
    }
}

/// A split file (`2011_09_26/..._sync 0000000005 l` lines).
pub fn split(data: &[u8]) {
    let _ = kitti::parse_split(&String::from_utf8_lossy(data), Path::new(NAME));
}
