//! Middlebury-style stereo scenes with metric ground truth (the 2014 layout): a scene folder holds
//! `im0.png` (left image), `disp0.pfm` (float disparity of the left view, `inf` = unknown) and
//! `calib.txt` (`cam0=[f 0 cx; 0 f cy; 0 0 1]`, `doffs=`, `baseline=` in mm, ...).
//!
//! Depth (Middlebury's `readme`): `Z[mm] = baseline * f / (d + doffs)`; this module gives metres.
//! `scripts/fetch-middlebury` lays out the Motorcycle scene that scikit-image's wheel ships.

use std::path::{Path, PathBuf};

use crate::kitti::io_error;
use crate::metrics::GtMap;
use crate::{Error, Result};

/// Reads a greyscale PFM (`Pf`): width x height floats, stored bottom row first; a negative scale
/// means little-endian. Returns `(width, height, values top row first)`.
pub fn read_pfm(path: &Path) -> Result<(usize, usize, Vec<f32>)> {
    let bytes = std::fs::read(path).map_err(|e| io_error(path, "disparity PFM", e))?;
    parse_pfm(&bytes).map_err(|reason| Error::Malformed { path: path.to_path_buf(), reason })
}

pub(crate) fn parse_pfm(bytes: &[u8]) -> std::result::Result<(usize, usize, Vec<f32>), String> {
    // The header is three whitespace-separated tokens lines: magic, "w h", scale.
    let mut pos = 0;
    let mut token = || -> std::result::Result<String, String> {
        while pos < bytes.len() && bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        let start = pos;
        while pos < bytes.len() && !bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        if start == pos {
            return Err("truncated PFM header".into());
        }
        Ok(String::from_utf8_lossy(&bytes[start..pos]).into_owned())
    };
    let magic = token()?;
    match magic.as_str() {
        "Pf" => {}
        "PF" => return Err("colour PFM (PF); a disparity map is greyscale (Pf)".into()),
        m => return Err(format!("not a PFM file (magic {m:?})")),
    }
    // Read as u64 first: a size past this platform's usize (32-bit boards) is "too large",
    // like one whose byte count overflows, not a malformed number.
    let mut size = |what: &str| -> Result<usize, String> {
        let v: u64 = token()?.parse().map_err(|_| format!("bad PFM {what}"))?;
        usize::try_from(v).map_err(|_| format!("bad PFM header: {what} {v} is too large"))
    };
    let w = size("width")?;
    let h = size("height")?;
    let scale: f32 = token()?.parse().map_err(|_| "bad PFM scale".to_string())?;
    if w == 0 || h == 0 || scale == 0.0 || !scale.is_finite() {
        return Err(format!("bad PFM header: {w}x{h}, scale {scale}"));
    }
    pos += 1; // exactly one whitespace byte ends the header
              // Checked: a header of 3888888888888 x 2 must be refused, not wrapped (found by fuzzing).
    let need = w
        .checked_mul(h)
        .and_then(|n| n.checked_mul(4))
        .ok_or_else(|| format!("bad PFM header: {w}x{h} is too large"))?;
    let data = bytes.get(pos..).unwrap_or(&[]);
    if data.len() < need {
        return Err(format!("{w}x{h} PFM needs {need} bytes of data, has {}", data.len()));
    }
    let little = scale < 0.0;
    let mut out = vec![0f32; w * h];
    for (i, c) in data[..need].chunks_exact(4).enumerate() {
        let b = [c[0], c[1], c[2], c[3]];
        let v = if little { f32::from_le_bytes(b) } else { f32::from_be_bytes(b) };
        let (row, col) = (i / w, i % w);
        out[(h - 1 - row) * w + col] = v;
    }
    Ok((w, h, out))
}

/// The numbers of a Middlebury `calib.txt` that depth needs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StereoCalib {
    /// Focal length in pixels (`cam0[0][0]`).
    pub focal_px: f64,
    /// x-difference of the principal points, pixels.
    pub doffs: f64,
    /// Camera baseline, millimetres.
    pub baseline_mm: f64,
}

impl StereoCalib {
    pub fn parse(text: &str, path: &Path) -> Result<StereoCalib> {
        let bad = |reason: String| Error::Malformed { path: path.to_path_buf(), reason };
        let value = |key: &str| -> Option<&str> {
            text.lines().find_map(|l| {
                l.split_once('=').filter(|(k, _)| k.trim() == key).map(|(_, v)| v.trim())
            })
        };
        let cam0 =
            value("cam0").ok_or_else(|| bad("no `cam0=[f 0 cx; 0 f cy; 0 0 1]` line".into()))?;
        let focal_px: f64 = cam0
            .trim_start_matches('[')
            .split_whitespace()
            .next()
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| bad(format!("cam0 `{cam0}` does not start with the focal length")))?;
        let num = |key: &str| -> Result<f64> {
            let v = value(key).ok_or_else(|| bad(format!("no `{key}=` line")))?;
            v.parse().map_err(|_| bad(format!("`{key}={v}` is not a number")))
        };
        let calib = StereoCalib { focal_px, doffs: num("doffs")?, baseline_mm: num("baseline")? };
        if !(calib.focal_px > 0.0 && calib.baseline_mm > 0.0 && calib.doffs.is_finite()) {
            return Err(bad(format!("unusable calibration {calib:?}")));
        }
        Ok(calib)
    }

    /// Metres for a disparity; 0 (no measurement) for unknown or impossible disparities.
    pub fn depth_m(&self, disparity: f32) -> f32 {
        let d = disparity as f64 + self.doffs;
        if !(disparity.is_finite() && disparity > 0.0 && d > 0.0) {
            return 0.0;
        }
        (self.baseline_mm * self.focal_px / d / 1000.0) as f32
    }
}

/// One scene: its left image and metric ground truth.
#[derive(Debug, Clone)]
pub struct Scene {
    pub name: String,
    pub image: PathBuf,
    pub dir: PathBuf,
}

impl Scene {
    /// The ground-truth depth of the left view, in metres (0 = unknown).
    pub fn ground_truth(&self) -> Result<GtMap> {
        let calib_path = self.dir.join("calib.txt");
        let text = std::fs::read_to_string(&calib_path)
            .map_err(|e| io_error(&calib_path, "Middlebury calib.txt", e))?;
        let calib = StereoCalib::parse(&text, &calib_path)?;
        let disp_path = self.dir.join("disp0.pfm");
        let (w, h, disp) = read_pfm(&disp_path)?;
        let depth = disp.into_iter().map(|d| calib.depth_m(d)).collect();
        Ok(GtMap::new(disp_path.display().to_string(), w, h, depth)?)
    }
}

/// The scenes under `root`: `root` itself when it holds `calib.txt`, else every sub-folder that
/// does, sorted. Each scene must have `im0.png`, `disp0.pfm` and `calib.txt`; a missing one is named.
pub fn scenes(root: &Path) -> Result<Vec<Scene>> {
    let dirs = if root.join("calib.txt").is_file() {
        vec![root.to_path_buf()]
    } else {
        let entries =
            std::fs::read_dir(root).map_err(|e| io_error(root, "Middlebury data folder", e))?;
        let mut dirs: Vec<PathBuf> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.join("calib.txt").is_file())
            .collect();
        dirs.sort();
        dirs
    };
    if dirs.is_empty() {
        return Err(Error::Missing {
            path: root.join("calib.txt"),
            what: "a Middlebury scene (im0.png, disp0.pfm, calib.txt) here or in a sub-folder"
                .into(),
        });
    }
    let mut out = Vec::new();
    for dir in dirs {
        for file in ["im0.png", "disp0.pfm"] {
            if !dir.join(file).is_file() {
                return Err(Error::Missing {
                    path: dir.join(file),
                    what: "Middlebury scene file".into(),
                });
            }
        }
        let name = dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "scene".into());
        out.push(Scene { name, image: dir.join("im0.png"), dir });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Found by fuzzing (fuzz/regressions/pfm/): width x height x 4 overflowed.
    #[test]
    fn pfm_sizes_whose_byte_count_overflows_are_refused() {
        let err = parse_pfm(b"Pf\n3888888888888\r88188883  3  2\n10\0\x0c").unwrap_err();
        assert!(err.contains("too large"), "{err}");
    }

    #[test]
    fn pfm_rows_are_flipped_and_endianness_follows_the_scale() {
        let mut le = b"Pf\n2 2\n-1.0\n".to_vec();
        for v in [1.0f32, 2.0, 3.0, 4.0] {
            le.extend(v.to_le_bytes());
        }
        assert_eq!(parse_pfm(&le).unwrap(), (2, 2, vec![3.0, 4.0, 1.0, 2.0]));
        let mut be = b"Pf\n1 2\n1.0\n".to_vec();
        for v in [5.0f32, 6.0] {
            be.extend(v.to_be_bytes());
        }
        assert_eq!(parse_pfm(&be).unwrap(), (1, 2, vec![6.0, 5.0]));
        assert!(parse_pfm(b"PF\n1 1\n-1\n\0\0\0\0").unwrap_err().contains("colour"));
        assert!(parse_pfm(b"Pf\n2 2\n-1\n\0\0").unwrap_err().contains("needs 16 bytes"));
    }

    #[test]
    fn motorcycle_calibration_gives_metres() {
        let text =
            "cam0=[994.978 0 311.193; 0 994.978 254.877; 0 0 1]\ndoffs=31.086\nbaseline=193.001\n";
        let c = StereoCalib::parse(text, Path::new("calib.txt")).unwrap();
        // Z = 193.001 * 994.978 / (d + 31.086) mm; d = 60 -> 2108.26 mm.
        assert!((c.depth_m(60.0) - 2.108_26).abs() < 1e-4, "{}", c.depth_m(60.0));
        assert_eq!(c.depth_m(f32::INFINITY), 0.0);
        assert_eq!(c.depth_m(0.0), 0.0);
        let err =
            StereoCalib::parse("doffs=1\n", Path::new("x/calib.txt")).unwrap_err().to_string();
        assert!(err.contains("x/calib.txt") && err.contains("cam0"), "{err}");
    }
}
