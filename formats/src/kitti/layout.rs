//! Writers of the KITTI raw layout (see [`super`]): the two calibration files of a date folder,
//! velodyne scans, camera images, 16-bit depth PNGs and split files. The test fixtures and the
//! synthetic street scenes (`edge-depth-scenes`) both write through these. Every file is written
//! atomically (temporary file + rename), creating its folders.

use std::io::Write;
use std::path::Path;

use crate::atomic::write_atomic_with;

use super::{GtMap, SplitEntry};
use crate::{Error, Result};

/// The calibration written into the date folder.
#[derive(Debug, Clone, PartialEq)]
pub enum Calib {
    /// KITTI-like calibration of 2011_09_26 (1242x375 rectified images).
    Kitti,
    /// Axis-aligned rig: identity rectification, focal `f`, principal point `(cx, cy)`, camera 3
    /// `baseline` metres to the right of camera 2, the velodyne's origin at `velo_offset` in
    /// camera coordinates (x right, y down, z forward; zero for the small test rig).
    Ideal {
        width: u32,
        height: u32,
        f: f64,
        cx: f64,
        cy: f64,
        baseline: f64,
        velo_offset: [f64; 3],
    },
}

impl Calib {
    /// A small ideal rig whose numbers are exact in binary.
    pub fn ideal_small() -> Calib {
        Calib::Ideal {
            width: 64,
            height: 32,
            f: 32.0,
            cx: 32.5,
            cy: 16.5,
            baseline: 0.5,
            velo_offset: [0.0; 3],
        }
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
            Calib::Ideal { width, height, f, cx, cy, baseline, .. } => {
                let ident = "1 0 0 0 1 0 0 0 1";
                let mut s =
                    String::from("calib_time: 01-Jan-2012 00:00:00\ncorner_dist: 9.950000e-02\n");
                for cam in 0..4 {
                    let tx = match cam {
                        1 | 3 => -f * baseline,
                        _ => 0.0,
                    };
                    s += &format!(
                        "S_{cam:02}: {width} {height}\nR_{cam:02}: {ident}\nT_{cam:02}: 0 0 0\n"
                    );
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
            // velodyne (x forward, y left, z up) -> camera (-y, -z, x), then the offset.
            Calib::Ideal { velo_offset: [tx, ty, tz], .. } => format!(
                "calib_time: 01-Jan-2012 00:00:00\nR: 0 -1 0 0 0 -1 1 0 0\nT: {tx} {ty} {tz}\ndelta_f: 0 0\ndelta_c: 0 0\n"
            ),
        }
    }
}

/// KITTI raw `2011_09_26/calib_cam_to_cam.txt` (transcribed values, see [`super::fixture`]).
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

/// KITTI raw `2011_09_26/calib_velo_to_cam.txt` (transcribed values, see [`super::fixture`]).
pub const KITTI_VELO_TO_CAM: &str = "calib_time: 15-Mar-2012 11:37:16
R: 7.533745e-03 -9.999714e-01 -6.166020e-04 1.480249e-02 7.280733e-04 -9.998902e-01 9.998621e-01 7.523790e-03 1.480755e-02
T: -4.069766e-03 -7.631618e-02 -2.717806e-01
delta_f: 0.000000e+00 0.000000e+00
delta_c: 0.000000e+00 0.000000e+00
";

fn write_file(path: &Path, fill: impl FnOnce(&mut dyn Write) -> std::io::Result<()>) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)
            .map_err(|e| Error::Io { path: dir.to_path_buf(), source: e })?;
    }
    write_atomic_with(path, |w| fill(w))?;
    // The temporary file was private (0600); a dataset is meant to be read by others.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o644))
            .map_err(|e| Error::Io { path: path.to_path_buf(), source: e })?;
    }
    Ok(())
}

/// Writes `bytes` to `path` atomically, creating its folders.
pub fn write_bytes(path: &Path, bytes: &[u8]) -> Result<()> {
    write_file(path, |w| w.write_all(bytes))
}

/// Writes the two calibration files into `<root>/<date>/`.
pub fn write_calib(root: &Path, date: &str, calib: &Calib) -> Result<()> {
    let dir = root.join(date);
    write_bytes(&dir.join("calib_cam_to_cam.txt"), calib.cam_to_cam().as_bytes())?;
    write_bytes(&dir.join("calib_velo_to_cam.txt"), calib.velo_to_cam().as_bytes())
}

/// Writes a velodyne scan (little-endian float32 `x, y, z, reflectance` records).
pub fn write_velodyne(path: &Path, points: &[[f32; 4]]) -> Result<()> {
    let bytes: Vec<u8> =
        points.iter().flat_map(|p| p.iter().flat_map(|v| v.to_le_bytes())).collect();
    write_bytes(path, &bytes)
}

fn encode_png(
    path: &Path,
    pixels: &[u8],
    width: usize,
    height: usize,
    color: image::ExtendedColorType,
) -> Result<()> {
    use image::ImageEncoder;
    write_file(path, |w| {
        image::codecs::png::PngEncoder::new(w)
            .write_image(pixels, width as u32, height as u32, color)
            .map_err(std::io::Error::other)
    })
}

/// Writes an 8-bit RGB PNG from `width * height * 3` interleaved bytes.
pub fn write_rgb_png(path: &Path, width: usize, height: usize, rgb: &[u8]) -> Result<()> {
    if rgb.len() != width * height * 3 {
        return Err(Error::Invalid(format!(
            "{}: {} bytes for a {width}x{height} RGB image",
            path.display(),
            rgb.len()
        )));
    }
    encode_png(path, rgb, width, height, image::ExtendedColorType::Rgb8)
}

/// Writes a KITTI depth PNG: 16-bit grayscale, `round(depth * 256)`, 0 = none.
pub fn write_depth_png(path: &Path, map: &GtMap) -> Result<()> {
    map.check()?;
    // The encoder takes 16-bit samples in native byte order (and writes PNG's big-endian).
    let bytes: Vec<u8> = map
        .depth
        .iter()
        .flat_map(|&d| ((d * 256.0).round().clamp(0.0, 65535.0) as u16).to_ne_bytes())
        .collect();
    encode_png(path, &bytes, map.width, map.height, image::ExtendedColorType::L16)
}

/// Writes a split file, one `<folder> <%010d frame> <l|r>` line per entry.
pub fn write_split(path: &Path, entries: &[SplitEntry]) -> Result<()> {
    let text: String = entries.iter().map(|e| format!("{e}\n")).collect();
    write_bytes(path, text.as_bytes())
}
