//! KITTI Eigen split: split files, image paths, and the three ground-truth sources Monodepth2
//! uses (raw velodyne projected with the drive's calibration, the improved `proj_depth` PNGs of
//! the depth benchmark, and the packaged `gt_depths.npz`).
//!
//! Layout (KITTI raw):
//! ```text
//! <root>/<date>/calib_cam_to_cam.txt, calib_velo_to_cam.txt
//! <root>/<date>/<drive>/image_02/data/%010d.png            (left; image_03 = right)
//! <root>/<date>/<drive>/velodyne_points/data/%010d.bin     (float32 x, y, z, reflectance)
//! <root>/<date>/<drive>/proj_depth/groundtruth/image_02/%010d.png   (uint16 / 256 m)
//! ```

use std::collections::HashMap;
use std::fmt;
use std::path::{Path, PathBuf};

pub mod fixture;
pub mod layout;

pub use crate::npy::read_gt_npz;
pub use crate::GtMap;

use crate::{Error, Result};

/// Which camera of the stereo rig a split line refers to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Side {
    /// `l`: camera 2, `image_02`.
    Left,
    /// `r`: camera 3, `image_03`.
    Right,
}

impl Side {
    /// The KITTI camera index (2 or 3).
    pub fn camera(self) -> u32 {
        match self {
            Side::Left => 2,
            Side::Right => 3,
        }
    }

    /// `image_02` or `image_03`.
    pub fn image_dir(self) -> &'static str {
        match self {
            Side::Left => "image_02",
            Side::Right => "image_03",
        }
    }

    /// The split-file letter.
    pub fn letter(self) -> char {
        match self {
            Side::Left => 'l',
            Side::Right => 'r',
        }
    }
}

/// One line of a split file: `2011_09_26/2011_09_26_drive_0002_sync 0000000069 l`.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct SplitEntry {
    /// `<date>/<drive>`, relative to the dataset root.
    pub folder: String,
    pub frame: u32,
    pub side: Side,
}

impl SplitEntry {
    /// The date folder (first component of `folder`), which holds the calibration files.
    pub fn date(&self) -> &str {
        self.folder.split(['/', '\\']).next().unwrap_or(&self.folder)
    }

    /// `%010d` of the frame.
    pub fn frame_name(&self) -> String {
        format!("{:010}", self.frame)
    }

    /// The image path with the given extension (`png` or `jpg`).
    pub fn image_path_with(&self, root: &Path, ext: &str) -> PathBuf {
        root.join(&self.folder)
            .join(self.side.image_dir())
            .join("data")
            .join(format!("{}.{ext}", self.frame_name()))
    }

    pub fn velodyne_path(&self, root: &Path) -> PathBuf {
        root.join(&self.folder)
            .join("velodyne_points")
            .join("data")
            .join(format!("{}.bin", self.frame_name()))
    }

    /// The improved ground truth of the KITTI depth benchmark (`proj_depth/groundtruth`), for the
    /// entry's camera (Monodepth2's `eigen_benchmark` lines are all left: `image_02`).
    pub fn benchmark_path(&self, root: &Path) -> PathBuf {
        root.join(&self.folder)
            .join("proj_depth")
            .join("groundtruth")
            .join(self.side.image_dir())
            .join(format!("{}.png", self.frame_name()))
    }
}

impl fmt::Display for SplitEntry {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} {} {}", self.folder, self.frame_name(), self.side.letter())
    }
}

/// Parses split-file text; `path` names the file in errors. Blank lines are skipped; line numbers
/// in errors count from 1.
pub fn parse_split(text: &str, path: &Path) -> Result<Vec<SplitEntry>> {
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let bad = |why: String| Error::Malformed {
            path: path.to_path_buf(),
            reason: format!(
                "line {}: {why} (expected `<date>/<drive> <frame> <l|r>`, got `{line}`)",
                i + 1
            ),
        };
        let fields: Vec<&str> = line.split_whitespace().collect();
        if fields.len() != 3 {
            return Err(bad(format!("{} fields", fields.len())));
        }
        let folder = fields[0].trim_end_matches('/');
        if folder.is_empty() || !folder.contains('/') {
            return Err(bad(format!("folder `{}` is not `<date>/<drive>`", fields[0])));
        }
        let frame =
            fields[1].parse::<u32>().map_err(|e| bad(format!("frame `{}`: {e}", fields[1])))?;
        let side = match fields[2] {
            "l" => Side::Left,
            "r" => Side::Right,
            s => return Err(bad(format!("side `{s}` is neither `l` nor `r`"))),
        };
        out.push(SplitEntry { folder: folder.to_string(), frame, side });
    }
    Ok(out)
}

/// Reads a split file as Monodepth2 writes it (`splits/eigen/test_files.txt`).
pub fn read_split(path: impl AsRef<Path>) -> Result<Vec<SplitEntry>> {
    let path = path.as_ref();
    let text = read_text(path, "split file")?;
    parse_split(&text, path)
}

/// The entry's image: the `.png`, or the `.jpg` when only that exists (converted KITTI copies).
pub fn image_path(root: impl AsRef<Path>, entry: &SplitEntry) -> Result<PathBuf> {
    let root = root.as_ref();
    let png = entry.image_path_with(root, "png");
    if png.is_file() {
        return Ok(png);
    }
    let jpg = entry.image_path_with(root, "jpg");
    if jpg.is_file() {
        return Ok(jpg);
    }
    Err(Error::Missing {
        path: png,
        what: format!("image of split entry `{entry}` (no .jpg either)"),
    })
}

fn read_bytes(path: &Path, what: &str) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| io_error(path, what, e))
}

fn read_text(path: &Path, what: &str) -> Result<String> {
    let bytes = read_bytes(path, what)?;
    String::from_utf8(bytes).map_err(|e| Error::Malformed {
        path: path.to_path_buf(),
        reason: format!("{what} is not UTF-8: {e}"),
    })
}

/// A read error on `path`: `Missing` (naming `what` the file should hold) when it does not exist.
pub fn io_error(path: &Path, what: &str, e: std::io::Error) -> Error {
    if e.kind() == std::io::ErrorKind::NotFound {
        Error::Missing { path: path.to_path_buf(), what: what.to_string() }
    } else {
        Error::Io { path: path.to_path_buf(), source: e }
    }
}

/// A KITTI calibration file: `key: v1 v2 ...` lines. Lines whose values are not all numbers
/// (`calib_time: 09-Jan-2012 13:57:47`) are skipped, as KITTI's own readers do.
#[derive(Debug, Clone)]
pub struct CalibFile {
    pub path: PathBuf,
    pub values: HashMap<String, Vec<f64>>,
}

impl CalibFile {
    pub fn parse(text: &str, path: &Path) -> CalibFile {
        let mut values = HashMap::new();
        for line in text.lines() {
            let Some((key, rest)) = line.split_once(':') else { continue };
            let parsed: std::result::Result<Vec<f64>, _> =
                rest.split_whitespace().map(str::parse::<f64>).collect();
            if let Ok(v) = parsed {
                values.insert(key.trim().to_string(), v);
            }
        }
        CalibFile { path: path.to_path_buf(), values }
    }

    pub fn read(path: &Path) -> Result<CalibFile> {
        let text = read_text(path, "KITTI calibration file")?;
        Ok(CalibFile::parse(&text, path))
    }

    /// The values of `key`, which must number `n`.
    pub fn get(&self, key: &str, n: usize) -> Result<&[f64]> {
        match self.values.get(key) {
            None => Err(Error::Malformed {
                path: self.path.clone(),
                reason: format!("no numeric `{key}:` line"),
            }),
            Some(v) if v.len() != n => Err(Error::Malformed {
                path: self.path.clone(),
                reason: format!("`{key}` has {} values, expected {n}", v.len()),
            }),
            Some(v) => Ok(v),
        }
    }
}

type Mat4 = [[f64; 4]; 4];

fn matmul(a: &Mat4, b: &Mat4) -> Mat4 {
    let mut out = [[0.0; 4]; 4];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..4).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    out
}

/// The calibration needed to project a drive's velodyne scans into one camera.
#[derive(Debug, Clone, PartialEq)]
pub struct Projection {
    /// Image size from `S_rect_02` (KITTI stores width, height).
    pub width: usize,
    pub height: usize,
    /// `P_rect_0{2,3} . R_rect_00 (4x4) . [R|T] (4x4)`: rows 0..3 used.
    pub p_velo2im: [[f64; 4]; 3],
}

impl Projection {
    /// Builds the projection of `side`'s camera from the two calibration files of a date folder.
    pub fn from_calib(
        cam_to_cam: &CalibFile,
        velo_to_cam: &CalibFile,
        side: Side,
    ) -> Result<Projection> {
        let r = velo_to_cam.get("R", 9)?;
        let t = velo_to_cam.get("T", 3)?;
        let mut velo2cam: Mat4 = [[0.0; 4]; 4];
        for i in 0..3 {
            for j in 0..3 {
                velo2cam[i][j] = r[i * 3 + j];
            }
            velo2cam[i][3] = t[i];
        }
        velo2cam[3][3] = 1.0;

        let size = cam_to_cam.get("S_rect_02", 2)?;
        // numpy's astype(int32) truncates; sizes are written as e.g. 1.242000e+03.
        let dim = |v: f64, what: &str| -> Result<usize> {
            if v.is_finite() && (1.0..1e6).contains(&v) {
                Ok(v as usize)
            } else {
                Err(Error::Malformed {
                    path: cam_to_cam.path.clone(),
                    reason: format!("S_rect_02 {what} {v} is not a size"),
                })
            }
        };
        let (width, height) = (dim(size[0], "width")?, dim(size[1], "height")?);

        let rr = cam_to_cam.get("R_rect_00", 9)?;
        let mut rect: Mat4 = [[0.0; 4]; 4];
        for i in 0..3 {
            for j in 0..3 {
                rect[i][j] = rr[i * 3 + j];
            }
        }
        rect[3][3] = 1.0;

        let key = format!("P_rect_0{}", side.camera());
        let p = cam_to_cam.get(&key, 12)?;
        let mut p4: Mat4 = [[0.0; 4]; 4];
        for i in 0..3 {
            for j in 0..4 {
                p4[i][j] = p[i * 4 + j];
            }
        }
        let full = matmul(&matmul(&p4, &rect), &velo2cam);
        Ok(Projection { width, height, p_velo2im: [full[0], full[1], full[2]] })
    }

    /// Reads `calib_cam_to_cam.txt` and `calib_velo_to_cam.txt` from `<root>/<date>/`.
    pub fn read(root: &Path, date: &str, side: Side) -> Result<Projection> {
        let dir = root.join(date);
        let c2c = CalibFile::read(&dir.join("calib_cam_to_cam.txt"))?;
        let v2c = CalibFile::read(&dir.join("calib_velo_to_cam.txt"))?;
        Projection::from_calib(&c2c, &v2c, side)
    }

    /// Monodepth2's `generate_depth_map` with velodyne depth: points with `x >= 0` (velodyne
    /// frame) are projected with `[x, y, z, 1]`, divided by the third coordinate, pixel =
    /// `round(u) - 1, round(v) - 1` (round half to even, as numpy), kept inside the image; the
    /// depth is the point's velodyne `x`; on duplicates the nearest wins; negatives become 0.
    pub fn depth_map(&self, points: &[[f32; 4]]) -> Vec<f32> {
        let (w, h) = (self.width, self.height);
        let mut depth = vec![f32::INFINITY; w * h];
        let p = &self.p_velo2im;
        for pt in points {
            if pt[0].is_nan() || pt[0] < 0.0 {
                continue;
            }
            let v = [pt[0] as f64, pt[1] as f64, pt[2] as f64, 1.0];
            let row = |r: &[f64; 4]| r[0] * v[0] + r[1] * v[1] + r[2] * v[2] + r[3] * v[3];
            let (x, y, z) = (row(&p[0]), row(&p[1]), row(&p[2]));
            let u = (x / z).round_ties_even() - 1.0;
            let vv = (y / z).round_ties_even() - 1.0;
            // NaN and infinities fail these comparisons and are dropped.
            if !(u >= 0.0 && vv >= 0.0 && u < w as f64 && vv < h as f64) {
                continue;
            }
            let i = vv as usize * w + u as usize;
            if pt[0] < depth[i] {
                depth[i] = pt[0];
            }
        }
        for d in depth.iter_mut() {
            if *d == f32::INFINITY || *d < 0.0 {
                *d = 0.0;
            }
        }
        depth
    }
}

/// Reads a velodyne scan: little-endian float32 `x, y, z, reflectance` records.
pub fn read_velodyne(path: &Path) -> Result<Vec<[f32; 4]>> {
    parse_velodyne(&read_bytes(path, "velodyne scan")?, path)
}

/// [`read_velodyne`] on the file's bytes; `path` names it in errors.
pub(crate) fn parse_velodyne(bytes: &[u8], path: &Path) -> Result<Vec<[f32; 4]>> {
    if !bytes.len().is_multiple_of(16) {
        return Err(Error::Malformed {
            path: path.to_path_buf(),
            reason: format!(
                "{} bytes is not a whole number of 16-byte (4 x float32) points",
                bytes.len()
            ),
        });
    }
    Ok(bytes
        .chunks_exact(16)
        .map(|c| {
            std::array::from_fn(|k| {
                f32::from_le_bytes([c[4 * k], c[4 * k + 1], c[4 * k + 2], c[4 * k + 3]])
            })
        })
        .collect())
}

/// Ground truth of a split entry from its raw velodyne scan (Monodepth2's `export_gt_depth.py`
/// for the `eigen` split, with the entry's camera: `P_rect_02` for `l`, `P_rect_03` for `r`).
pub fn velodyne_gt(root: impl AsRef<Path>, entry: &SplitEntry) -> Result<GtMap> {
    let root = root.as_ref();
    let proj = Projection::read(root, entry.date(), entry.side)?;
    let path = entry.velodyne_path(root);
    let points = read_velodyne(&path)?;
    let depth = proj.depth_map(&points);
    Ok(GtMap { width: proj.width, height: proj.height, depth, name: path.display().to_string() })
}

/// Decodes a KITTI depth PNG (16-bit grayscale, value / 256 = metres, 0 = none).
pub fn read_depth_png(path: &Path) -> Result<GtMap> {
    let bytes = read_bytes(path, "16-bit depth PNG")?;
    let img =
        image::load_from_memory_with_format(&bytes, image::ImageFormat::Png).map_err(|e| {
            Error::Malformed {
                path: path.to_path_buf(),
                reason: format!("not a readable PNG: {e}"),
            }
        })?;
    let image::DynamicImage::ImageLuma16(buf) = img else {
        return Err(Error::Malformed {
            path: path.to_path_buf(),
            reason: format!("expected a 16-bit grayscale PNG, got {:?}", img.color()),
        });
    };
    let (w, h) = (buf.width() as usize, buf.height() as usize);
    let depth = buf.into_raw().into_iter().map(|v| v as f32 / 256.0).collect();
    Ok(GtMap { width: w, height: h, depth, name: path.display().to_string() })
}

/// The improved ground truth (`eigen_benchmark`):
/// `<root>/<folder>/proj_depth/groundtruth/image_0{2,3}/%010d.png`.
pub fn benchmark_gt(root: impl AsRef<Path>, entry: &SplitEntry) -> Result<GtMap> {
    read_depth_png(&entry.benchmark_path(root.as_ref()))
}

/// Fails unless there is exactly one ground-truth map per split entry; `source` names where the
/// maps came from.
pub fn check_count(entries: &[SplitEntry], gts: &[GtMap], source: impl AsRef<Path>) -> Result<()> {
    if entries.len() != gts.len() {
        return Err(Error::Malformed {
            path: source.as_ref().to_path_buf(),
            reason: format!(
                "holds {} ground-truth maps but the split has {} entries",
                gts.len(),
                entries.len()
            ),
        });
    }
    Ok(())
}
