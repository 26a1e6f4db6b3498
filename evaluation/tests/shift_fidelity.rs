//! Fidelity of the Rust watercolor / pencil-sketch ports against OpenCV itself
//! (opencv-python-headless, `tests/python/opencv_shift.py`) on the real photos in `samples/`.
//! Acceptance: PSNR >= 35 dB (all channels, peak 255) for each shift on each photo.
//!
//! The reference runs only when `EDGE_DEPTH_OPENCV_PYTHON` names a python with cv2; otherwise the
//! test prints a skip message (the Rust ports still run, so they are at least exercised). Both
//! sides read the same decoded pixels: the JPEG is decoded once here and handed to OpenCV as PNG.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use edge_depth_eval::shift::{pencil_sketch, watercolor};

const MIN_PSNR_DB: f64 = 35.0;

fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

fn samples() -> Vec<PathBuf> {
    let dir = workspace_root().join("samples");
    let mut v: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x.eq_ignore_ascii_case("jpg")))
        .collect();
    v.sort();
    assert!(!v.is_empty(), "no sample photos in {}", dir.display());
    v
}

fn psnr(a: &[u8], b: &[u8]) -> f64 {
    assert_eq!(a.len(), b.len());
    let se: f64 = a.iter().zip(b).map(|(x, y)| (*x as f64 - *y as f64).powi(2)).sum();
    let mse = se / a.len() as f64;
    if mse == 0.0 {
        f64::INFINITY
    } else {
        10.0 * (255.0f64 * 255.0 / mse).log10()
    }
}

#[test]
fn rust_ports_match_opencv_on_real_photos() {
    let python = std::env::var_os("EDGE_DEPTH_OPENCV_PYTHON").filter(|p| !p.is_empty());
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/opencv_shift.py");
    let tmp = tempfile::tempdir().unwrap();
    let mut failures = Vec::new();
    for path in samples() {
        let name = path.file_stem().unwrap().to_string_lossy().into_owned();
        let img = image::open(&path).unwrap().to_rgb8();
        let t = Instant::now();
        let water = watercolor(&img);
        let t_water = t.elapsed();
        let t = Instant::now();
        let pencil = pencil_sketch(&img);
        let t_pencil = t.elapsed();
        assert_eq!(water.dimensions(), img.dimensions());
        assert_eq!(pencil.dimensions(), img.dimensions());

        let Some(python) = &python else {
            println!(
                "{name}: rust watercolor {:.1} ms, pencil {:.1} ms (no reference)",
                t_water.as_secs_f64() * 1e3,
                t_pencil.as_secs_f64() * 1e3
            );
            continue;
        };
        let dir = tmp.path().join(&name);
        std::fs::create_dir_all(&dir).unwrap();
        let input = dir.join("input.png");
        img.save(&input).unwrap();
        let out = Command::new(python).arg(&script).arg(&input).arg(&dir).output().unwrap();
        assert!(
            out.status.success(),
            "{} failed: {}{}",
            script.display(),
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        let ref_water = image::open(dir.join("watercolor.png")).unwrap().to_rgb8();
        let ref_pencil = image::open(dir.join("pencil.png")).unwrap().to_luma8();
        assert_eq!(ref_water.dimensions(), img.dimensions());
        assert_eq!(ref_pencil.dimensions(), img.dimensions());
        let pw = psnr(water.as_raw(), ref_water.as_raw());
        let pp = psnr(pencil.as_raw(), ref_pencil.as_raw());
        println!(
            "{name} {}x{}: watercolor PSNR {pw:.2} dB, pencil PSNR {pp:.2} dB (rust {:.1} ms + {:.1} ms; {})",
            img.width(),
            img.height(),
            t_water.as_secs_f64() * 1e3,
            t_pencil.as_secs_f64() * 1e3,
            String::from_utf8_lossy(&out.stdout).trim()
        );
        if std::env::var_os("EDGE_DEPTH_SHIFT_KEEP").is_some() {
            let keep = workspace_root().join("target/shift_fidelity").join(&name);
            std::fs::create_dir_all(&keep).unwrap();
            water.save(keep.join("rust_watercolor.png")).unwrap();
            pencil.save(keep.join("rust_pencil.png")).unwrap();
            ref_water.save(keep.join("opencv_watercolor.png")).unwrap();
            ref_pencil.save(keep.join("opencv_pencil.png")).unwrap();
        }
        if pw < MIN_PSNR_DB {
            failures.push(format!("{name}: watercolor {pw:.2} dB"));
        }
        if pp < MIN_PSNR_DB {
            failures.push(format!("{name}: pencil {pp:.2} dB"));
        }
    }
    if python.is_none() {
        println!(
            "skipped the OpenCV comparison: set EDGE_DEPTH_OPENCV_PYTHON to a python with \
             opencv-python-headless (see evaluation/tests/python/opencv_shift.py)"
        );
        return;
    }
    assert!(failures.is_empty(), "below {MIN_PSNR_DB} dB: {failures:?}");
}
