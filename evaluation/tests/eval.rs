//! `evaluate` end to end: real tract sessions on the tiny MonoFormer written to disk (fp32, and
//! int8 from the calibration crate), the KITTI fixture in exact raw layout, Middlebury scenes,
//! and the errors for missing dataset files.

use std::path::{Path, PathBuf};

use edge_depth_calibration as cal;
use edge_depth_eval::dataset::{DatasetSpec, GtSource};
use edge_depth_eval::evaluate::{evaluate, parse_shifts, EvalConfig};
use edge_depth_eval::kitti::fixture::{self, DriveSpec};
use edge_depth_eval::metrics::GtMap;
use edge_depth_eval::shift::style::StyleChoice;
use edge_depth_models::{self as models, Config, Weights};

fn samples() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../samples")
}

fn tiny_fp32(dir: &Path) -> PathBuf {
    let built =
        models::build(&Config::tiny().with_size(160, 64), Weights::seeded(11), "seed:11").unwrap();
    let path = dir.join("tiny.onnx");
    std::fs::write(&path, models::encode(&built.model)).unwrap();
    path
}

fn tiny_int8(dir: &Path, fp32: &Path) -> PathBuf {
    let out = dir.join("tiny.int8.onnx");
    let c = cal::calibrate(
        fp32,
        samples().to_str().unwrap(),
        &out,
        &cal::CalibrationOptions::default(),
        &mut |_, _, _| {},
    )
    .unwrap();
    std::fs::write(&out, &c.model_bytes).unwrap();
    out
}

fn config(
    model: &Path,
    reference: Option<&Path>,
    dataset: DatasetSpec,
    shifts: &str,
) -> EvalConfig {
    EvalConfig {
        gt_below_max: false,
        model: model.to_path_buf(),
        reference: reference.map(Path::to_path_buf),
        dataset,
        shifts: parse_shifts(shifts).unwrap(),
        threads: 1,
        size: None,
        style_model: None,
        style: StyleChoice::Cycle,
        max_frames: None,
        attention: Default::default(),
        pictures: None,
    }
}

fn kitti(root: &Path, frames: u32) -> (PathBuf, fixture::Drive) {
    let drive = fixture::write_drive(root, &DriveSpec::kitti(frames)).unwrap();
    let split = root.join("test_files.txt");
    fixture::write_split(&split, &drive.entries).unwrap();
    (split, drive)
}

#[test]
fn kitti_fixture_fp32_has_no_drift_from_itself_and_int8_drifts_a_little() {
    let dir = tempfile::tempdir().unwrap();
    let fp32 = tiny_fp32(dir.path());
    let int8 = tiny_int8(dir.path(), &fp32);
    let root = dir.path().join("kitti");
    let (split, _) = kitti(&root, 2);
    let spec =
        DatasetSpec::Kitti { root: root.clone(), split: split.clone(), gt: GtSource::Velodyne };

    let same = evaluate(&config(&fp32, Some(&fp32), spec.clone(), "none"), &mut |_, _| {}).unwrap();
    assert_eq!(same.rows.len(), 1, "a model that is its own reference gives one row");
    let row = &same.rows[0];
    assert_eq!(
        (row.dataset.as_str(), row.shift.as_str(), row.precision.as_str(), row.frames),
        ("kitti", "none", "fp32", 2)
    );
    let gt = row.gt.expect("KITTI has ground truth");
    assert!(gt.abs_rel.is_finite() && gt.abs_rel > 0.0 && (0.0..=1.0).contains(&gt.a1), "{gt:?}");
    let d = row.drift.unwrap();
    assert!(
        d.vs_reference.abs_rel < 1e-6 && d.vs_reference.rmse < 1e-5 && d.vs_reference.a1 == 1.0,
        "{d:?}"
    );
    assert!(d.gt_change.unwrap().to_array().iter().all(|v| *v == 0.0));
    // Its own reference, but another attention arithmetic: the reference runs and drift is
    // measured (binned keys: far below int8's).
    let mut binned = config(&fp32, Some(&fp32), spec.clone(), "none");
    binned.attention = edge_depth_runtime::fused::AttentionPath::Binned;
    let other = evaluate(&binned, &mut |_, _| {}).unwrap();
    assert_eq!(other.rows.len(), 2, "the reference row and the model's");
    let d = other.rows[1].drift.expect("drift against the reference");
    assert!(d.vs_reference.abs_rel < 1e-4, "{d:?}");

    let mut progress = Vec::new();
    let pictures = dir.path().join("pictures");
    let cfg = EvalConfig {
        pictures: Some((pictures.clone(), 1)),
        ..config(&int8, Some(&fp32), spec, "none,pencil")
    };
    let q = evaluate(&cfg, &mut |done, total| progress.push((done, total))).unwrap();
    // One drift picture per shift (the first frame): four panels side by side.
    for shift in ["none", "pencil"] {
        let files: Vec<_> = std::fs::read_dir(pictures.join(shift)).unwrap().collect();
        assert_eq!(files.len(), 1, "{shift}");
        let pic = image::open(files[0].as_ref().unwrap().path()).unwrap();
        assert!(pic.width() > 4 * pic.height(), "{}x{}", pic.width(), pic.height());
    }
    assert_eq!(progress.last(), Some(&(2, 2)));
    let names: Vec<_> =
        q.rows.iter().map(|r| (r.shift.as_str(), r.precision.as_str(), r.role.as_str())).collect();
    assert_eq!(
        names,
        [
            ("none", "fp32", "reference"),
            ("none", "int8", "model"),
            ("pencil", "fp32", "reference"),
            ("pencil", "int8", "model")
        ]
    );
    // The reference row under no shift is the fp32 evaluation above.
    assert_eq!(q.rows[0].gt, Some(gt));
    for row in q.rows.iter().filter(|r| r.role == "model") {
        let d = row.drift.unwrap().vs_reference;
        assert!(d.abs_rel > 0.0 && d.abs_rel < 0.2, "int8 drift {d:?}");
        assert!(d.a1 > 0.8, "{d:?}");
        let change = row.drift.unwrap().gt_change.unwrap();
        let (m, r) = (
            row.gt.unwrap(),
            q.rows
                .iter()
                .find(|x| x.shift == row.shift && x.role == "reference")
                .unwrap()
                .gt
                .unwrap(),
        );
        assert!((change.abs_rel - (m.abs_rel - r.abs_rel)).abs() < 1e-12);
    }
    assert!(q.shifts["pencil"]["sigma_r"].as_f64() == Some(0.07));

    // The packaged npz and the benchmark PNGs give the same frames, the benchmark uncropped.
    let npz = dir.path().join("gt_depths.npz");
    let drive_gt: Vec<GtMap> = (0..2)
        .map(|i| {
            edge_depth_eval::kitti::velodyne_gt(
                &root,
                &edge_depth_eval::kitti::read_split(&split).unwrap()[i],
            )
            .unwrap()
        })
        .collect();
    fixture::write_gt_npz(&npz, &drive_gt, true).unwrap();
    let from_npz = evaluate(
        &config(
            &fp32,
            None,
            DatasetSpec::Kitti { root: root.clone(), split: split.clone(), gt: GtSource::Npz(npz) },
            "none",
        ),
        &mut |_, _| {},
    )
    .unwrap();
    assert_eq!(from_npz.rows[0].gt, Some(gt), "npz of the projected maps scores as the velodyne");
    assert!(from_npz.rows[0].drift.is_none(), "no reference, no drift");
    let bench = evaluate(
        &config(&fp32, None, DatasetSpec::Kitti { root, split, gt: GtSource::Benchmark }, "none"),
        &mut |_, _| {},
    )
    .unwrap();
    assert!(!bench.protocol.garg_crop && bench.rows[0].gt.unwrap().abs_rel.is_finite());
}

#[test]
fn missing_kitti_files_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let fp32 = tiny_fp32(dir.path());
    let root = dir.path().join("kitti");
    let (split, drive) = kitti(&root, 2);
    let run = |gt: GtSource| {
        evaluate(
            &config(
                &fp32,
                None,
                DatasetSpec::Kitti { root: root.clone(), split: split.clone(), gt },
                "none",
            ),
            &mut |_, _| {},
        )
        .expect_err("must fail")
        .to_string()
    };
    let velo = drive.entries[1].velodyne_path(&root);
    std::fs::remove_file(&velo).unwrap();
    let err = run(GtSource::Velodyne);
    assert!(err.contains(&velo.display().to_string()) && err.contains("velodyne"), "{err}");

    let png = drive.entries[0].benchmark_path(&root);
    std::fs::remove_file(&png).unwrap();
    let err = run(GtSource::Benchmark);
    assert!(err.contains(&png.display().to_string()), "{err}");

    let calib = root.join(fixture::DATE).join("calib_velo_to_cam.txt");
    std::fs::remove_file(&calib).unwrap();
    let err = run(GtSource::Velodyne);
    assert!(err.contains(&calib.display().to_string()), "{err}");

    let image = drive.entries[0].image_path_with(&root, "png");
    std::fs::remove_file(&image).unwrap();
    let err = run(GtSource::Benchmark);
    assert!(err.contains(&image.display().to_string()) && err.contains("image"), "{err}");

    // An npz with one map for a two-line split: the count is checked and the file named.
    let npz = dir.path().join("gt_depths.npz");
    fixture::write_gt_npz(&npz, &[GtMap::new("a", 4, 2, vec![5.0; 8]).unwrap()], true).unwrap();
    let err = run(GtSource::Npz(npz.clone()));
    assert!(
        err.contains(&npz.display().to_string())
            && err.contains("1 ground-truth maps")
            && err.contains("2 entries"),
        "{err}"
    );
}

/// A Middlebury scene folder: the first sample photo as `im0.png`, a disparity ramp as PFM.
fn middlebury_scene(dir: &Path) -> PathBuf {
    let scene = dir.join("mb").join("Ramp");
    std::fs::create_dir_all(&scene).unwrap();
    let img = image::open(samples().join("coffee.jpg")).unwrap().to_rgb8();
    let (w, h) = (img.width() as usize, img.height() as usize);
    img.save(scene.join("im0.png")).unwrap();
    let mut pfm = format!("Pf\n{w} {h}\n-1\n").into_bytes();
    for row in (0..h).rev() {
        for col in 0..w {
            let d: f32 = if col < 4 { f32::INFINITY } else { 20.0 + (row as f32) * 0.1 };
            pfm.extend(d.to_le_bytes());
        }
    }
    std::fs::write(scene.join("disp0.pfm"), pfm).unwrap();
    std::fs::write(
        scene.join("calib.txt"),
        "cam0=[1000 0 200; 0 1000 100; 0 0 1]\ndoffs=30\nbaseline=200\n",
    )
    .unwrap();
    scene
}

#[test]
fn middlebury_scene_gives_metric_ground_truth() {
    let dir = tempfile::tempdir().unwrap();
    let scene = middlebury_scene(dir.path());
    let data = edge_depth_eval::dataset::open(&DatasetSpec::Middlebury {
        root: scene.parent().unwrap().to_path_buf(),
    })
    .unwrap();
    assert_eq!(data.samples.len(), 1);
    let gt = data.samples[0].ground_truth().unwrap().unwrap();
    // Top row: d = 20 + 0.1 * 0 -> 200 mm * 1000 / 50 = 4 m; unknown (inf) columns are 0.
    assert!((gt.depth[10] - 4.0).abs() < 1e-5, "{}", gt.depth[10]);
    assert_eq!(gt.depth[0], 0.0);
    let fp32 = tiny_fp32(dir.path());
    let report = evaluate(
        &config(
            &fp32,
            Some(&fp32),
            DatasetSpec::Middlebury { root: scene.clone() },
            "none,watercolor",
        ),
        &mut |_, _| {},
    )
    .unwrap();
    assert_eq!(report.rows.len(), 2);
    assert!(report.rows.iter().all(|r| r.frames == 1 && r.gt.unwrap().abs_rel.is_finite()));

    std::fs::remove_file(scene.join("disp0.pfm")).unwrap();
    let err = edge_depth_eval::dataset::open(&DatasetSpec::Middlebury { root: scene.clone() })
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("disp0.pfm"), "{err}");
}

/// The real Motorcycle scene (scikit-image's copy), set up by `scripts/fetch-middlebury`; the
/// test script sets EDGE_DEPTH_MIDDLEBURY to it.
#[test]
fn middlebury_motorcycle_real_scene() {
    let Some(root) = std::env::var_os("EDGE_DEPTH_MIDDLEBURY") else {
        assert!(
            std::env::var_os("CI").is_none(),
            "EDGE_DEPTH_MIDDLEBURY not set: run through scripts/test"
        );
        eprintln!(
            "skipping: EDGE_DEPTH_MIDDLEBURY not set (scripts/test runs scripts/fetch-middlebury)"
        );
        return;
    };
    let data =
        edge_depth_eval::dataset::open(&DatasetSpec::Middlebury { root: PathBuf::from(&root) })
            .unwrap();
    let gt = data.samples[0].ground_truth().unwrap().unwrap();
    assert_eq!((gt.width, gt.height), (741, 500));
    let mut measured: Vec<f32> = gt.depth.iter().copied().filter(|d| *d > 0.0).collect();
    assert!(measured.len() > gt.depth.len() / 2, "{} measured pixels", measured.len());
    measured.sort_by(f32::total_cmp);
    let (near, median, far) =
        (measured[0], measured[measured.len() / 2], measured[measured.len() - 1]);
    // A motorcycle in a room a few metres from the rig.
    assert!(near > 0.5 && median > 1.0 && median < 5.0 && far < 10.0, "{near} {median} {far}");
}

/// `--shift style` in an evaluation: the network from `scripts/fetch-style-model` (found through
/// EDGE_DEPTH_STYLE_MODEL, which scripts/test sets) changes what the model sees.
#[test]
fn style_shift_runs_inside_the_evaluation() {
    if std::env::var_os("EDGE_DEPTH_STYLE_MODEL").is_none() {
        assert!(
            std::env::var_os("CI").is_none(),
            "EDGE_DEPTH_STYLE_MODEL not set: run through scripts/test"
        );
        eprintln!("skipping: EDGE_DEPTH_STYLE_MODEL not set");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let scene = middlebury_scene(dir.path());
    let fp32 = tiny_fp32(dir.path());
    let int8 = tiny_int8(dir.path(), &fp32);
    let mut cfg = config(&int8, Some(&fp32), DatasetSpec::Middlebury { root: scene }, "none,style");
    cfg.style = StyleChoice::Fixed(3);
    let report = evaluate(&cfg, &mut |_, _| {}).unwrap();
    assert_eq!(report.shifts["style"]["style"], "3");
    assert!(report.shifts["style"]["network_bytes"].as_u64().unwrap() > 100_000);
    let gt = |shift: &str, role: &str| {
        report.rows.iter().find(|r| r.shift == shift && r.role == role).unwrap().gt.unwrap()
    };
    // The stylized photo is a different input: the fp32 model's prediction (and score) moves.
    assert_ne!(gt("none", "reference"), gt("style", "reference"));
    let d = report
        .rows
        .iter()
        .find(|r| r.shift == "style" && r.role == "model")
        .unwrap()
        .drift
        .unwrap()
        .vs_reference;
    assert!(d.abs_rel > 0.0 && d.abs_rel < 0.2, "{d:?}");
}
