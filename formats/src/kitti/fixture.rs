//! Writes KITTI-layout fixtures for tests: a date folder with the two calibration files, a drive
//! with velodyne scans of a known scene, camera images, improved ground-truth PNGs, split files,
//! and a `gt_depths.npz` as numpy 1.x writes it. No KITTI frame is available here, so every KITTI
//! code path is tested on these.
//!
//! The calibration files and the writers live in [`super::layout`] (re-exported here).
//! Two calibrations: [`Calib::Kitti`] carries KITTI raw's 2011_09_26 numbers as transcribed here
//! (no KITTI file is reachable to diff against; treat them as realistic, KITTI-like: rotations
//! not quite axis-aligned, a 27 cm velodyne-to-camera offset, 1242x375), [`Calib::Ideal`] an exactly
//! axis-aligned rig with dyadic numbers, so that projected pixels can be worked out by hand: with
//! zero `velo_offset`, velodyne `(x, y, z)` lands at `u = f (-y) / x + cx`, `v = f (-z) / x + cy`
//! (before KITTI's `round() - 1`).

use std::io::Write;
use std::path::{Path, PathBuf};

pub use super::layout::{
    write_calib, write_depth_png, write_split, write_velodyne, Calib, KITTI_CAM_TO_CAM,
    KITTI_VELO_TO_CAM,
};
use super::{GtMap, Side, SplitEntry};
use crate::{Error, Result};

pub const DATE: &str = "2011_09_26";
pub const DRIVE: &str = "2011_09_26_drive_0002_sync";
/// Height of the velodyne above the road in the KITTI rig (metres).
pub const VELO_HEIGHT: f32 = 1.73;

/// A velodyne scan: `x` forward, `y` left, `z` up, reflectance.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Scene {
    pub points: Vec<[f32; 4]>,
}

impl Scene {
    /// A vertical wall facing the car at velodyne `x = distance`, 16 m wide (`|y| <= 8`) from the
    /// road to 2 m above the sensor, sampled every 5 cm; a road plane `z = -1.73` from 4 m to the
    /// wall, sampled every 10 cm; and a few points behind the car (`x < 0`, which KITTI drops).
    pub fn wall_and_ground(distance: f32) -> Scene {
        let mut points = Vec::new();
        let (ny, nz) = (321, ((2.0 + VELO_HEIGHT) / 0.05) as i32 + 1);
        for iy in 0..ny {
            let y = -8.0 + 0.05 * iy as f32;
            for iz in 0..nz {
                points.push([distance, y, -VELO_HEIGHT + 0.05 * iz as f32, 0.5]);
            }
        }
        let nx = ((distance - 4.0) / 0.1).floor() as i32;
        for ix in 0..nx {
            let x = 4.0 + 0.1 * ix as f32;
            for iy in 0..121 {
                points.push([x, -6.0 + 0.1 * iy as f32, -VELO_HEIGHT, 0.2]);
            }
        }
        for k in 0..50 {
            points.push([-5.0 - k as f32 * 0.1, 0.0, 0.0, 0.9]);
        }
        Scene { points }
    }
}

/// One frame of a fixture drive.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameSpec {
    pub frame: u32,
    pub side: Side,
    pub scene: Scene,
}

/// What [`write_drive`] writes.
#[derive(Debug, Clone, PartialEq)]
pub struct DriveSpec {
    pub date: String,
    /// Drive folder name, e.g. `2011_09_26_drive_0002_sync`.
    pub drive: String,
    pub calib: Calib,
    pub frames: Vec<FrameSpec>,
    /// Camera images: `Some("png")`, `Some("jpg")`, or `None` for none.
    pub image_ext: Option<String>,
    /// Also write `proj_depth/groundtruth` PNGs (the velodyne projection quantised to 1/256 m).
    pub benchmark: bool,
}

impl DriveSpec {
    /// `frames` left frames of the wall-and-ground scene, wall at `10 + i` metres, with the KITTI
    /// calibration, PNG images and benchmark PNGs.
    pub fn kitti(frames: u32) -> DriveSpec {
        DriveSpec {
            date: DATE.to_string(),
            drive: DRIVE.to_string(),
            calib: Calib::Kitti,
            frames: (0..frames)
                .map(|i| FrameSpec {
                    frame: 69 + i,
                    side: Side::Left,
                    scene: Scene::wall_and_ground(10.0 + i as f32),
                })
                .collect(),
            image_ext: Some("png".to_string()),
            benchmark: true,
        }
    }
}

/// The result of [`write_drive`].
#[derive(Debug, Clone, PartialEq)]
pub struct Drive {
    pub root: PathBuf,
    /// One split entry per frame, in order.
    pub entries: Vec<SplitEntry>,
    /// The projected ground truth of each entry (what `velodyne_gt` should read back).
    pub gt: Vec<GtMap>,
}

fn io(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::Io { path: path.to_path_buf(), source: std::io::Error::other(e.to_string()) }
}

/// Writes a `width x height` RGB test image (a smooth gradient); the format follows the extension.
pub fn write_image(path: &Path, width: u32, height: u32) -> Result<()> {
    let img = image::RgbImage::from_fn(width, height, |x, y| {
        image::Rgb([
            (x * 255 / width.max(1)) as u8,
            (y * 255 / height.max(1)) as u8,
            ((x + y) % 256) as u8,
        ])
    });
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)
            .map_err(|e| Error::Io { path: dir.to_path_buf(), source: e })?;
    }
    img.save(path).map_err(|e| io(path, e))
}

/// Writes a drive in KITTI raw layout under `root` (calibration, velodyne, images, benchmark
/// PNGs) and returns its split entries and the ground truth they project to.
pub fn write_drive(root: &Path, spec: &DriveSpec) -> Result<Drive> {
    write_calib(root, &spec.date, &spec.calib)?;
    let folder = format!("{}/{}", spec.date, spec.drive);
    let (w, h) = spec.calib.size();
    let mut entries = Vec::new();
    let mut gt = Vec::new();
    for f in &spec.frames {
        let entry = SplitEntry { folder: folder.clone(), frame: f.frame, side: f.side };
        let velo = entry.velodyne_path(root);
        write_velodyne(&velo, &f.scene.points)?;
        if let Some(ext) = &spec.image_ext {
            write_image(&entry.image_path_with(root, ext), w, h)?;
        }
        let map = super::velodyne_gt(root, &entry)?;
        if spec.benchmark {
            write_depth_png(&entry.benchmark_path(root), &map)?;
        }
        entries.push(entry);
        gt.push(map);
    }
    Ok(Drive { root: root.to_path_buf(), entries, gt })
}

/// Pickle emitter for [`write_gt_npz`]: the opcodes numpy 1.x (protocol 3) emits.
struct Pickler {
    out: Vec<u8>,
}

impl Pickler {
    fn op(&mut self, b: u8) {
        self.out.push(b);
    }

    fn global(&mut self, module: &str, name: &str) {
        self.op(b'c');
        self.out.extend_from_slice(format!("{module}\n{name}\n").as_bytes());
    }

    fn int(&mut self, v: i64) {
        if (0..256).contains(&v) {
            self.op(b'K');
            self.op(v as u8);
        } else if (0..65536).contains(&v) {
            self.op(b'M');
            self.out.extend_from_slice(&(v as u16).to_le_bytes());
        } else {
            self.op(b'J');
            self.out.extend_from_slice(&(v as i32).to_le_bytes());
        }
    }

    fn unicode(&mut self, s: &str) {
        self.op(b'X');
        self.out.extend_from_slice(&(s.len() as u32).to_le_bytes());
        self.out.extend_from_slice(s.as_bytes());
    }

    fn bytes(&mut self, b: &[u8]) {
        if b.len() < 256 {
            self.op(b'C');
            self.op(b.len() as u8);
        } else {
            self.op(b'B');
            self.out.extend_from_slice(&(b.len() as u32).to_le_bytes());
        }
        self.out.extend_from_slice(b);
    }

    fn tuple(&mut self, items: &[i64]) {
        self.op(b'(');
        for &i in items {
            self.int(i);
        }
        self.op(b't');
    }

    /// `numpy.dtype(code, False, True)` with its state.
    fn dtype(&mut self, code: &str, order: &str, flags: i64) {
        self.global("numpy", "dtype");
        self.unicode(code);
        self.op(0x89);
        self.op(0x88);
        self.op(0x87);
        self.op(b'R');
        self.op(b'(');
        self.int(3);
        self.unicode(order);
        self.op(b'N');
        self.op(b'N');
        self.op(b'N');
        self.op(b'J');
        self.out.extend_from_slice(&(-1i32).to_le_bytes());
        self.op(b'J');
        self.out.extend_from_slice(&(-1i32).to_le_bytes());
        self.int(flags);
        self.op(b't');
        self.op(b'b');
    }

    /// `_reconstruct(ndarray, (0,), b'b')`, leaving the empty array on the stack.
    fn reconstruct(&mut self) {
        self.global("numpy.core.multiarray", "_reconstruct");
        self.global("numpy", "ndarray");
        self.int(0);
        self.op(0x85);
        self.bytes(b"b");
        self.op(0x87);
        self.op(b'R');
    }
}

/// Writes `gt_depths.npz` as Monodepth2's `export_gt_depth.py` does under numpy 1.x: key `data`,
/// a ragged object array of float32 maps (pickle protocol 3), deflate-compressed. With `object ==
/// false` the maps (which must then share a size) are stored as one `(N, H, W)` float32 array.
pub fn write_gt_npz(path: &Path, maps: &[GtMap], object: bool) -> Result<()> {
    for m in maps {
        m.check()?;
    }
    let (header_descr, shape, payload) = if object {
        let mut p = Pickler { out: vec![0x80, 3] };
        p.reconstruct();
        p.op(b'(');
        p.int(1);
        p.tuple(&[maps.len() as i64]);
        p.dtype("O8", "|", 63);
        p.op(0x89);
        p.op(b']');
        for chunk in maps.chunks(1000) {
            p.op(b'(');
            for m in chunk {
                p.reconstruct();
                p.op(b'(');
                p.int(1);
                p.tuple(&[m.height as i64, m.width as i64]);
                p.dtype("f4", "<", 0);
                p.op(0x89);
                let data: Vec<u8> = m.depth.iter().flat_map(|v| v.to_le_bytes()).collect();
                p.bytes(&data);
                p.op(b't');
                p.op(b'b');
            }
            p.op(b'e');
        }
        p.op(b't');
        p.op(b'b');
        p.op(b'.');
        ("|O", format!("({},)", maps.len()), p.out)
    } else {
        let (w, h) = maps.first().map_or((0, 0), |m| (m.width, m.height));
        if maps.iter().any(|m| (m.width, m.height) != (w, h)) {
            return Err(Error::Invalid(
                "write_gt_npz: maps of different sizes need an object array".into(),
            ));
        }
        let data: Vec<u8> =
            maps.iter().flat_map(|m| m.depth.iter().flat_map(|v| v.to_le_bytes())).collect();
        ("<f4", format!("({}, {h}, {w})", maps.len()), data)
    };
    let mut header =
        format!("{{'descr': '{header_descr}', 'fortran_order': False, 'shape': {shape}, }}");
    // Pad so that magic + version + length + header + '\n' is a multiple of 64, as numpy does.
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut npy = Vec::with_capacity(10 + header.len() + payload.len());
    npy.extend_from_slice(b"\x93NUMPY\x01\x00");
    npy.extend_from_slice(&(header.len() as u16).to_le_bytes());
    npy.extend_from_slice(header.as_bytes());
    npy.extend_from_slice(&payload);

    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)
            .map_err(|e| Error::Io { path: dir.to_path_buf(), source: e })?;
    }
    let file = std::fs::File::create(path)
        .map_err(|e| Error::Io { path: path.to_path_buf(), source: e })?;
    let mut zw = zip::ZipWriter::new(file);
    let opts = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated)
        .large_file(npy.len() as u64 >= u32::MAX as u64);
    zw.start_file("data.npy", opts).map_err(|e| io(path, e))?;
    zw.write_all(&npy).map_err(|e| Error::Io { path: path.to_path_buf(), source: e })?;
    zw.finish().map_err(|e| io(path, e))?;
    Ok(())
}
