//! Two runs of the same model on the same frames, compared within tolerances: the per-frame
//! `run --json` statistics (relative) and the 16-bit depth PNGs (absolute, in 1/256 m, with the
//! invalid pixels at the same places). The ARM cross-check compares its builds against the x86
//! one this way: different kernels sum in different orders, so bit-identical output is not
//! expected, only closeness.

use std::path::Path;

use crate::{Error, Result};

/// The per-frame statistics compared, as `run --json` names them.
pub const STATS: [&str; 3] = ["inverse_depth_min", "inverse_depth_max", "depth_median_m"];

/// What differs between two runs.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Comparison {
    pub lines: Vec<String>,
    /// The largest relative difference of any statistic of any frame.
    pub worst_stat: f64,
    /// Pixels whose depth differs, the largest difference (1/256 m) and pixels valid in one
    /// run only; None when the PNGs are byte-identical.
    pub pixels: Option<PixelDiff>,
    pub within: bool,
}

#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct PixelDiff {
    pub differing: usize,
    pub total: usize,
    pub max_diff: u16,
    pub validity_mismatches: usize,
}

fn records(path: &Path) -> Result<Vec<serde_json::Value>> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| Error::Io { path: path.to_path_buf(), source: e })?;
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l)
                .map_err(|e| Error::Invalid(format!("{}: line {}: {e}", path.display(), i + 1)))
        })
        .collect()
}

fn depth_png(path: &Path) -> Result<image::ImageBuffer<image::Luma<u16>, Vec<u16>>> {
    match image::open(path) {
        Ok(image::DynamicImage::ImageLuma16(img)) => Ok(img),
        Ok(other) => Err(Error::Invalid(format!(
            "{}: {:?}, not a 16-bit grey depth PNG",
            path.display(),
            other.color()
        ))),
        Err(e) => Err(Error::Invalid(format!("{}: {e}", path.display()))),
    }
}

/// Compares run A (`stats_a`: `run --json` lines, `png_a`: one depth PNG) with run B.
pub fn compare(
    stats_a: &Path,
    png_a: &Path,
    stats_b: &Path,
    png_b: &Path,
    rel_tol: f64,
    px_tol: u16,
) -> Result<Comparison> {
    let (ra, rb) = (records(stats_a)?, records(stats_b)?);
    let mut lines = Vec::new();
    let mut within = ra.len() == rb.len();
    if !within {
        lines.push(format!("frames: {} against {}", ra.len(), rb.len()));
    }
    let mut worst = 0f64;
    for (a, b) in ra.iter().zip(&rb) {
        for key in STATS {
            let (Some(x), Some(y)) = (a[key].as_f64(), b[key].as_f64()) else {
                lines.push(format!("{}: no {key}", a["name"]));
                within = false;
                continue;
            };
            let d = (x - y).abs() / x.abs().max(1e-30);
            worst = worst.max(d);
            lines.push(format!(
                "{} {key}: {x:.7} against {y:.7}, relative difference {d:.2e}",
                a["name"].as_str().unwrap_or("?")
            ));
        }
    }
    lines.push(format!(
        "statistics: largest relative difference {worst:.2e} (tolerance {rel_tol:e})"
    ));
    within &= worst <= rel_tol;
    let bytes =
        |p: &Path| std::fs::read(p).map_err(|e| Error::Io { path: p.to_path_buf(), source: e });
    let pixels = if bytes(png_a)? == bytes(png_b)? {
        lines.push("depth png: byte-identical".into());
        None
    } else {
        let (a, b) = (depth_png(png_a)?, depth_png(png_b)?);
        if a.dimensions() != b.dimensions() {
            return Err(Error::Invalid(format!(
                "depth PNGs of {:?} and {:?} pixels",
                a.dimensions(),
                b.dimensions()
            )));
        }
        let mut d = PixelDiff {
            differing: 0,
            total: a.as_raw().len(),
            max_diff: 0,
            validity_mismatches: 0,
        };
        for (&u, &v) in a.as_raw().iter().zip(b.as_raw()) {
            if (u == 0) != (v == 0) {
                d.validity_mismatches += 1;
            } else if u != v {
                d.differing += 1;
                d.max_diff = d.max_diff.max(u.abs_diff(v));
            }
        }
        lines.push(format!(
            "depth png: not byte-identical; {}/{} pixels differ, largest difference {} (1/256 m, tolerance {px_tol}), validity mismatches {}",
            d.differing, d.total, d.max_diff, d.validity_mismatches
        ));
        within &= d.max_diff <= px_tol && d.validity_mismatches == 0;
        Some(d)
    };
    lines.push(if within { "=> within tolerance".into() } else { "=> OUTSIDE TOLERANCE".into() });
    Ok(Comparison { lines, worst_stat: worst, pixels, within })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(
        dir: &Path,
        name: &str,
        stats: &[f64; 3],
        pixels: &[u16],
    ) -> (std::path::PathBuf, std::path::PathBuf) {
        let json = dir.join(format!("{name}.jsonl"));
        let line = serde_json::json!({ "name": "frame", STATS[0]: stats[0], STATS[1]: stats[1], STATS[2]: stats[2] });
        std::fs::write(&json, format!("{line}\n")).unwrap();
        let png = dir.join(format!("{name}.png"));
        image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(3, 2, pixels.to_vec())
            .unwrap()
            .save(&png)
            .unwrap();
        (json, png)
    }

    #[test]
    fn close_runs_pass_and_far_ones_or_moved_invalid_pixels_do_not() {
        let dir = tempfile::tempdir().unwrap();
        let (ja, pa) = write(dir.path(), "a", &[0.1, 2.0, 5.0], &[0, 100, 200, 300, 400, 500]);
        let (jb, pb) = write(dir.path(), "b", &[0.1, 2.0001, 5.0], &[0, 101, 200, 300, 400, 500]);
        let c = compare(&ja, &pa, &jb, &pb, 1e-4, 1).unwrap();
        assert!(c.within, "{:?}", c.lines);
        assert_eq!(c.pixels.unwrap().differing, 1);
        let c = compare(&ja, &pa, &jb, &pb, 1e-6, 1).unwrap();
        assert!(!c.within, "a statistic past the tolerance");
        let (jc, pc) = write(dir.path(), "c", &[0.1, 2.0, 5.0], &[7, 100, 200, 300, 400, 500]);
        let c = compare(&ja, &pa, &jc, &pc, 1e-4, 1000).unwrap();
        assert!(!c.within && c.pixels.unwrap().validity_mismatches == 1, "{:?}", c.lines);
        let same = compare(&ja, &pa, &ja, &pa, 0.0, 0).unwrap();
        assert!(same.within && same.pixels.is_none());
        std::fs::write(&jb, "not json\n").unwrap();
        assert!(compare(&ja, &pa, &jb, &pb, 1e-4, 1).unwrap_err().to_string().contains("line 1"));
    }
}
