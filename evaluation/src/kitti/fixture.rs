//! Writes KITTI-layout fixtures for tests: a date folder with the two calibration files, a drive
//! with velodyne scans of a known scene, camera images, improved ground-truth PNGs, split files,
//! and a `gt_depths.npz` as numpy 1.x writes it. No KITTI frame is available here, so every KITTI
//! code path is tested on these.
//!
//! Two calibrations: [`Calib::Kitti`] carries KITTI raw's 2011_09_26 numbers as transcribed here
//! (no KITTI file is reachable to diff against; treat them as realistic, KITTI-like: rotations
//! not quite axis-aligned, a 27 cm velodyne-to-camera offset, 1242x375), [`Calib::Ideal`] an exactly
//! axis-aligned rig with dyadic numbers, so that projected pixels can be worked out by hand:
//! velodyne `(x, y, z)` lands at `u = f (-y) / x + cx`, `v = f (-z) / x + cy` (before KITTI's
//! `round() - 1`).

use std::io::Write;
use std::path::{Path, PathBuf};

use super::{GtMap, Side, SplitEntry};
use crate::{Error, Result};

pub const DATE: &str = "2011_09_26";
pub const DRIVE: &str = "2011_09_26_drive_0002_sync";
/// Height of the velodyne above the road in the KITTI rig (metres).
pub const VELO_HEIGHT: f32 = 1.73;

/// The calibration written into the date folder.
#[derive(Debug, Clone, PartialEq)]
pub enum Calib {
    /// KITTI-like calibration of 2011_09_26 (1242x375 rectified images).
    Kitti,
    /// Axis-aligned rig: identity rectification, no translation, focal `f`, principal point
    /// `(cx, cy)`, camera 3 `baseline` metres to the right of camera 2.
    Ideal { width: u32, height: u32, f: f64, cx: f64, cy: f64, baseline: f64 },
}

impl Calib {
    /// A small ideal rig whose numbers are exact in binary.
    pub fn ideal_small() -> Calib {
        Calib::Ideal { width: 64, height: 32, f: 32.0, cx: 32.5, cy: 16.5, baseline: 0.5 }
    }

    /// Image size `(width, height)`.
    pub fn size(&self) -> (u32, u32) {
        match *self {
            Calib::Kitti => (1242, 375),
            Calib::Ideal { width, height, .. } => (width, height),
        }
    }

    /// Text of `calib_cam_to_cam.txt`.
    pub fn cam_to_cam(&self) -> String {
        match *self {
            Calib::Kitti => KITTI_CAM_TO_CAM.to_string(),
            Calib::Ideal { width, height, f, cx, cy, baseline } => {
                let ident = "1 0 0 0 1 0 0 0 1";
                let mut s = String::from("calib_time: 01-Jan-2012 00:00:00\ncorner_dist: 9.950000e-02\n");
                for cam in 0..4 {
                    let tx = match cam {
                        1 | 3 => -f * baseline,
                        _ => 0.0,
                    };
                    s += &format!("S_{cam:02}: {width} {height}\nR_{cam:02}: {ident}\nT_{cam:02}: 0 0 0\n");
                    s += &format!("S_rect_{cam:02}: {width} {height}\nR_rect_{cam:02}: {ident}\n");
                    s += &format!("P_rect_{cam:02}: {f} 0 {cx} {tx} 0 {f} {cy} 0 0 0 1 0\n");
                }
                s
            }
        }
    }

    /// Text of `calib_velo_to_cam.txt`.
    pub fn velo_to_cam(&self) -> String {
        match self {
            Calib::Kitti => KITTI_VELO_TO_CAM.to_string(),
            Calib::Ideal { .. } => "calib_time: 01-Jan-2012 00:00:00\nR: 0 -1 0 0 0 -1 1 0 0\nT: 0 0 0\n\
                                    delta_f: 0 0\ndelta_c: 0 0\n"
                .to_string(),
        }
    }
}

/// KITTI raw `2011_09_26/calib_cam_to_cam.txt` (transcribed values, see the module notes).
pub const KITTI_CAM_TO_CAM: &str = "calib_time: 09-Jan-2012 13:57:47
corner_dist: 9.950000e-02
S_00: 1.392000e+03 5.120000e+02
K_00: 9.842439e+02 0.000000e+00 6.900000e+02 0.000000e+00 9.808141e+02 2.331966e+02 0.000000e+00 0.000000e+00 1.000000e+00
D_00: -3.728755e-01 2.037299e-01 2.219027e-03 1.383707e-03 -7.233722e-02
R_00: 1.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00
T_00: 2.573699e-16 -1.059758e-16 1.614870e-16
S_rect_00: 1.242000e+03 3.750000e+02
R_rect_00: 9.999239e-01 9.837760e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 -4.278459e-03 7.402527e-03 4.351614e-03 9.999631e-01
P_rect_00: 7.215377e+02 0.000000e+00 6.095593e+02 0.000000e+00 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
S_01: 1.392000e+03 5.120000e+02
K_01: 9.895267e+02 0.000000e+00 7.020000e+02 0.000000e+00 9.878386e+02 2.455590e+02 0.000000e+00 0.000000e+00 1.000000e+00
D_01: -3.644661e-01 1.790019e-01 1.148107e-03 -6.298563e-04 -5.314062e-02
R_01: 9.993513e-01 1.860866e-02 -3.083487e-02 -1.887662e-02 9.997863e-01 -8.421873e-03 3.067156e-02 8.998467e-03 9.994890e-01
T_01: -5.370000e-01 4.822061e-03 -1.252488e-02
S_rect_01: 1.242000e+03 3.750000e+02
R_rect_01: 9.996878e-01 -8.976826e-03 2.331651e-02 8.876121e-03 9.999508e-01 4.418952e-03 -2.335503e-02 -4.210612e-03 9.997184e-01
P_rect_01: 7.215377e+02 0.000000e+00 6.095593e+02 -3.875744e+02 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
S_02: 1.392000e+03 5.120000e+02
K_02: 9.597910e+02 0.000000e+00 6.960217e+02 0.000000e+00 9.569251e+02 2.241806e+02 0.000000e+00 0.000000e+00 1.000000e+00
D_02: -3.691481e-01 1.968681e-01 1.353473e-03 5.677587e-04 -6.770705e-02
R_02: 9.999758e-01 -5.267463e-03 -4.552439e-03 5.251945e-03 9.999804e-01 -3.413835e-03 4.570332e-03 3.389843e-03 9.999838e-01
T_02: 5.956621e-02 2.900141e-04 2.577209e-03
S_rect_02: 1.242000e+03 3.750000e+02
R_rect_02: 9.998817e-01 1.511453e-02 -2.841595e-03 -1.511724e-02 9.998853e-01 -9.338510e-04 2.827154e-03 9.766976e-04 9.999955e-01
P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03
S_03: 1.392000e+03 5.120000e+02
K_03: 9.037596e+02 0.000000e+00 6.957519e+02 0.000000e+00 9.019653e+02 2.242509e+02 0.000000e+00 0.000000e+00 1.000000e+00
D_03: -3.639558e-01 1.788651e-01 6.029694e-04 -3.922424e-04 -5.382460e-02
R_03: 9.995599e-01 1.699522e-02 -2.431313e-02 -1.704422e-02 9.998531e-01 -1.809756e-03 2.427880e-02 2.223358e-03 9.997028e-01
T_03: -4.731050e-01 5.551470e-03 -5.250882e-03
S_rect_03: 1.242000e+03 3.750000e+02
R_rect_03: 9.998321e-01 -7.193136e-03 1.685599e-02 7.232804e-03 9.999712e-01 -2.293585e-03 -1.683901e-02 2.415116e-03 9.998553e-01
P_rect_03: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03
";

/// KITTI raw `2011_09_26/calib_velo_to_cam.txt` (transcribed values, see the module notes).
pub const KITTI_VELO_TO_CAM: &str = "calib_time: 15-Mar-2012 11:37:16
R: 7.533745e-03 -9.999714e-01 -6.166020e-04 1.480249e-02 7.280733e-04 -9.998902e-01 9.998621e-01 7.523790e-03 1.480755e-02
T: -4.069766e-03 -7.631618e-02 -2.717806e-01
delta_f: 0.000000e+00 0.000000e+00
delta_c: 0.000000e+00 0.000000e+00
";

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

fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| Error::Io { path: dir.to_path_buf(), source: e })?;
    }
    std::fs::write(path, bytes).map_err(|e| Error::Io { path: path.to_path_buf(), source: e })
}

/// Writes the two calibration files into `<root>/<date>/`.
pub fn write_calib(root: &Path, date: &str, calib: &Calib) -> Result<()> {
    let dir = root.join(date);
    write_file(&dir.join("calib_cam_to_cam.txt"), calib.cam_to_cam().as_bytes())?;
    write_file(&dir.join("calib_velo_to_cam.txt"), calib.velo_to_cam().as_bytes())
}

/// Writes a velodyne scan (little-endian float32 records).
pub fn write_velodyne(path: &Path, points: &[[f32; 4]]) -> Result<()> {
    let bytes: Vec<u8> = points.iter().flat_map(|p| p.iter().flat_map(|v| v.to_le_bytes())).collect();
    write_file(path, &bytes)
}

/// Writes a `width x height` RGB test image (a smooth gradient); the format follows the extension.
pub fn write_image(path: &Path, width: u32, height: u32) -> Result<()> {
    let img = image::RgbImage::from_fn(width, height, |x, y| {
        image::Rgb([(x * 255 / width.max(1)) as u8, (y * 255 / height.max(1)) as u8, ((x + y) % 256) as u8])
    });
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| Error::Io { path: dir.to_path_buf(), source: e })?;
    }
    img.save(path).map_err(|e| io(path, e))
}

/// Writes a KITTI depth PNG: 16-bit grayscale, `round(depth * 256)`, 0 = none.
pub fn write_depth_png(path: &Path, map: &GtMap) -> Result<()> {
    map.check()?;
    let px: Vec<u16> = map.depth.iter().map(|&d| (d * 256.0).round().clamp(0.0, 65535.0) as u16).collect();
    let img = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(map.width as u32, map.height as u32, px)
        .ok_or_else(|| io(path, "depth map buffer does not match its size"))?;
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| Error::Io { path: dir.to_path_buf(), source: e })?;
    }
    img.save_with_format(path, image::ImageFormat::Png).map_err(|e| io(path, e))
}

/// Writes a split file, one `<folder> <%010d frame> <l|r>` line per entry.
pub fn write_split(path: &Path, entries: &[SplitEntry]) -> Result<()> {
    let text: String = entries.iter().map(|e| format!("{e}\n")).collect();
    write_file(path, text.as_bytes())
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
            return Err(Error::Invalid("write_gt_npz: maps of different sizes need an object array".into()));
        }
        let data: Vec<u8> = maps.iter().flat_map(|m| m.depth.iter().flat_map(|v| v.to_le_bytes())).collect();
        ("<f4", format!("({}, {h}, {w})", maps.len()), data)
    };
    let mut header = format!("{{'descr': '{header_descr}', 'fortran_order': False, 'shape': {shape}, }}");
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
        std::fs::create_dir_all(dir).map_err(|e| Error::Io { path: dir.to_path_buf(), source: e })?;
    }
    let file = std::fs::File::create(path).map_err(|e| Error::Io { path: path.to_path_buf(), source: e })?;
    let mut zw = zip::ZipWriter::new(file);
    let opts = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated)
        .large_file(npy.len() as u64 >= u32::MAX as u64);
    zw.start_file("data.npy", opts).map_err(|e| io(path, e))?;
    zw.write_all(&npy).map_err(|e| Error::Io { path: path.to_path_buf(), source: e })?;
    zw.finish().map_err(|e| io(path, e))?;
    Ok(())
}
