//! The rendered dataset on disk: determinism, exact depth on the road, sky = 0, depth PNG round
//! trip, the velodyne scans projected by the evaluation crate's KITTI code agreeing with the
//! dense maps, split files and manifest, and refused output folders.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use edge_depth_formats::kitti::{self, Projection, Side};
use edge_depth_scenes::camera::Intrinsics;
use edge_depth_scenes::dataset::{self, DatasetConfig, Split, DATE};
use edge_depth_scenes::render::RenderOptions;
use edge_depth_scenes::scene::Kind;
use edge_depth_scenes::sequence::Sequence;
use edge_depth_scenes::Error;

fn small(seed: u64) -> DatasetConfig {
    DatasetConfig {
        train_sequences: 2,
        frames_per_sequence: 2,
        test_sequences: 1,
        test_frames_per_sequence: 2,
        seed,
        width: 320,
        height: 96,
        render: RenderOptions { supersample: 1, ..RenderOptions::default() },
        ..DatasetConfig::default()
    }
}

fn render(cfg: &DatasetConfig, out: &Path) -> dataset::Summary {
    dataset::write_dataset(cfg, out, &|_, _| {}).unwrap()
}

/// Every file under `root`, relative path -> bytes.
fn files(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.insert(p.strip_prefix(root).unwrap().to_path_buf(), std::fs::read(&p).unwrap());
            }
        }
    }
    out
}

#[test]
fn same_seed_same_bytes_other_seed_other_scenes() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, c) = (dir.path().join("a"), dir.path().join("b"), dir.path().join("c"));
    let summary = render(&small(5), &a);
    assert_eq!(summary.frames, 6);
    render(&small(5), &b);
    render(&small(6), &c);
    let (fa, fb, fc) = (files(&a), files(&b), files(&c));
    // 3 drives x 2 frames x (image, depth, velodyne) + 3 poses + 2 calib + 2 splits + manifest.
    assert_eq!(fa.len(), 3 * 2 * 3 + 3 + 2 + 2 + 1, "{:?}", fa.keys().collect::<Vec<_>>());
    assert!(fa == fb, "the same seed rendered different files");
    let image =
        PathBuf::from(format!("{DATE}/{DATE}_drive_0001_sync/image_02/data/0000000000.png"));
    assert!(fa[&image] != fc[&image], "another seed rendered the same first frame");
    let test_image =
        PathBuf::from(format!("{DATE}/{DATE}_drive_9001_sync/image_02/data/0000000001.png"));
    assert!(fa.contains_key(&test_image));
}

#[test]
fn test_scenes_do_not_depend_on_the_number_of_training_sequences() {
    let few = small(3);
    let many = DatasetConfig { train_sequences: 7, ..small(3) };
    let test_seeds = |c: &DatasetConfig| {
        c.plans().into_iter().filter(|p| p.split == Split::Test).map(|p| p.seed).collect::<Vec<_>>()
    };
    assert_eq!(test_seeds(&few), test_seeds(&many));
    let train: Vec<u64> =
        many.plans().iter().filter(|p| p.split == Split::Train).map(|p| p.seed).collect();
    assert!(!train.contains(&test_seeds(&few)[0]), "a test scene is also a training scene");
    let mut unique = train.clone();
    unique.dedup();
    assert_eq!(unique.len(), train.len());
}

/// Road pixels: the depth PNG holds the analytic ground-plane depth of the pixel-centre ray
/// (to its 1/256 m quantisation), sky pixels hold 0, and the PNG decodes to the rendered map.
#[test]
fn road_depth_is_analytic_and_sky_is_zero() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = small(11);
    render(&cfg, dir.path());
    let k = cfg.intrinsics();
    let plan = &cfg.plans()[0];
    let seq = Sequence::generate(plan.seed, plan.frames);
    for frame in 0..plan.frames {
        let cap = seq.capture(frame, &k, &cfg.render, &cfg.lidar);
        let entry = kitti::SplitEntry { folder: plan.folder(), frame, side: Side::Left };
        let png = kitti::benchmark_gt(dir.path(), &entry).unwrap();
        assert_eq!((png.width, png.height), (k.width, k.height));
        let pose = seq.motion.pose(frame);
        let (mut road, mut sky) = (0, 0);
        for j in 0..k.height {
            for i in 0..k.width {
                let idx = j * k.width + i;
                let want_png = (cap.frame.depth[idx] * 256.0).round() / 256.0;
                assert_eq!(png.depth[idx], want_png, "PNG round trip at ({i}, {j})");
                match cap.frame.kinds[idx] {
                    Kind::Sky => {
                        sky += 1;
                        assert_eq!(png.depth[idx], 0.0, "sky pixel ({i}, {j}) has depth");
                    }
                    Kind::Road => {
                        // Camera ray (x, y, 1) meets y_world = 0 at camera depth -origin.y / dir.y.
                        let d = pose.basis.apply(k.direction(i, j, 0.0, 0.0));
                        let z = -pose.origin.y / d.y;
                        if z <= cfg.render.max_depth {
                            road += 1;
                            assert!(
                                (png.depth[idx] - z).abs() <= 0.5 / 256.0 + 1e-4 * z,
                                "road ({i}, {j}): {} vs {z}",
                                png.depth[idx]
                            );
                        }
                    }
                    _ => assert!(png.depth[idx] > 0.0 || cap.frame.depth[idx] == 0.0),
                }
            }
        }
        assert!(road > k.width * 5 && sky > 0, "frame {frame}: {road} road and {sky} sky pixels");
    }
}

/// A level rig over an empty road: every row below the horizon has depth h f / (v - cy), the
/// rows above are sky.
#[test]
fn flat_road_depth_matches_the_pinhole_formula() {
    use edge_depth_scenes::camera::{Pose, CAMERA_HEIGHT};
    use edge_depth_scenes::math::v3;
    use edge_depth_scenes::scene::Scene;
    let seq = Sequence::generate(1, 1);
    let scene = Scene::new(seq.street.road.clone(), Vec::new());
    let k = Intrinsics::kitti_scaled(640, 192);
    let pose = Pose::new(v3(1.5, CAMERA_HEIGHT, 0.0), 0.0, 0.0, 0.0);
    let opts = RenderOptions { supersample: 1, max_depth: 255.0 };
    let f = edge_depth_scenes::render::render(&scene, &seq.look, &k, &pose, &opts, 0);
    for j in 0..k.height {
        let v = j as f64 + 1.0;
        for i in [0, 320, 639] {
            let d = f.depth[j * k.width + i];
            if v - k.cy > 0.0 && CAMERA_HEIGHT as f64 * k.fy / (v - k.cy) <= 255.0 {
                let want = CAMERA_HEIGHT as f64 * k.fy / (v - k.cy);
                assert!(((d as f64) - want).abs() < 1e-4 * want, "row {j}: {d} vs {want}");
            } else {
                assert_eq!(d, 0.0, "row {j} at or above the horizon");
            }
        }
    }
}

#[test]
fn velodyne_projection_agrees_with_the_dense_depth() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = small(21);
    render(&cfg, dir.path());
    let k = cfg.intrinsics();
    // The calibration the evaluation reads back is the renderer's camera.
    let proj = Projection::read(dir.path(), DATE, Side::Left).unwrap();
    assert_eq!((proj.width, proj.height), (k.width, k.height));
    assert!(
        (proj.p_velo2im[0][1] + k.fx).abs() < 1e-9 && (proj.p_velo2im[0][0] - k.cx).abs() < 1e-9
    );
    assert!((proj.p_velo2im[1][0] - k.cy).abs() < 1e-9);

    let entries = kitti::read_split(dir.path().join("train_files.txt")).unwrap();
    assert_eq!(entries.len(), 4);
    let (w, h) = (k.width as i64, k.height as i64);
    // Mean |velodyne - dense| at the pixel the projection picks and at the four pixels beside it.
    let mut err_sum = [0f64; 5];
    let (mut n, mut bracketed, mut rel) = (0usize, 0usize, Vec::new());
    for e in &entries {
        let velo = kitti::velodyne_gt(dir.path(), e).unwrap();
        let dense = kitti::benchmark_gt(dir.path(), e).unwrap();
        let at = |i: i64, j: i64| dense.depth[(j.clamp(0, h - 1) * w + i.clamp(0, w - 1)) as usize];
        for j in 1..h - 1 {
            for i in 1..w - 1 {
                let v = velo.depth[(j * w + i) as usize];
                let d = at(i, j);
                if v <= 0.0 || d <= 0.0 {
                    continue;
                }
                n += 1;
                rel.push((v - d).abs() / d);
                for (slot, (di, dj)) in
                    [(0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)].into_iter().enumerate()
                {
                    err_sum[slot] += (v - at(i + di, j + dj)).abs() as f64;
                }
                // The scan point lies within its pixel, so its depth lies within the 3x3
                // neighbourhood's range (up to the PNG's 1/256 m), except at occlusion edges.
                let around: Vec<f32> = (-1..=1)
                    .flat_map(|dj| (-1..=1).map(move |di| (di, dj)))
                    .map(|(di, dj)| at(i + di, j + dj))
                    .collect();
                let lo = around.iter().copied().fold(f32::INFINITY, f32::min);
                let hi = around.iter().copied().fold(0.0, f32::max);
                if v >= lo - 1.0 / 256.0 && v <= hi + 1.0 / 256.0 {
                    bracketed += 1;
                }
            }
        }
        let points = kitti::read_velodyne(&e.velodyne_path(dir.path())).unwrap();
        assert!(points.iter().all(|p| p[0] > 0.0 && p[0] <= 120.0 && (0.0..=1.0).contains(&p[3])));
        let scan_pixels = velo.depth.iter().filter(|v| **v > 0.0).count();
        assert!(scan_pixels > k.width * 10, "{e}: only {scan_pixels} pixels with velodyne depth");
    }
    rel.sort_by(f32::total_cmp);
    let median = rel[rel.len() / 2];
    // What is left is the point's offset from its pixel centre (at most half a pixel) and the
    // 8 cm mount: well under 1% in the median.
    assert!(median < 0.01, "median relative difference {median}");
    assert!(
        bracketed as f64 > 0.97 * n as f64,
        "{bracketed} of {n} scan depths inside their pixel's neighbourhood"
    );
    // A pixel off in either direction would match worse than the one the projection picks.
    for (slot, name) in [(1, "right"), (2, "left"), (3, "below"), (4, "above")] {
        assert!(err_sum[0] < err_sum[slot], "the pixel {name} matches better: {err_sum:?}");
    }
}

#[test]
fn split_files_and_manifest_describe_the_set() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = small(2);
    let s = render(&cfg, dir.path());
    let train = kitti::read_split(&s.train_split).unwrap();
    let test = kitti::read_split(&s.test_split).unwrap();
    assert_eq!((train.len(), test.len()), (4, 2));
    assert_eq!(train[0].to_string(), format!("{DATE}/{DATE}_drive_0001_sync 0000000000 l"));
    assert_eq!(test[1].to_string(), format!("{DATE}/{DATE}_drive_9001_sync 0000000001 l"));
    for e in train.iter().chain(&test) {
        assert!(kitti::image_path(dir.path(), e).is_ok(), "{e}");
    }
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&s.manifest).unwrap()).unwrap();
    assert_eq!(m["generator"], "edge-depth-scenes");
    assert_eq!(m["seed"], "2");
    assert_eq!(m["counts"]["train_frames"], 4);
    assert_eq!(m["counts"]["test_frames"], 2);
    let seqs = m["sequences"].as_array().unwrap();
    assert_eq!(seqs.len(), 3);
    assert_eq!(seqs[2]["split"], "test");
    assert_eq!(seqs[2]["seed"], dataset::sequence_seed(2, Split::Test, 0).to_string());
    let poses = std::fs::read_to_string(
        dir.path().join(DATE).join(format!("{DATE}_drive_0001_sync/poses.txt")),
    )
    .unwrap();
    let first: Vec<f64> =
        poses.lines().next().unwrap().split_whitespace().map(|v| v.parse().unwrap()).collect();
    assert_eq!(first.len(), 12);
    let identity = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0];
    assert!(first.iter().zip(identity).all(|(a, b)| (a - b).abs() < 1e-5), "{first:?}");
    let second: Vec<f64> =
        poses.lines().nth(1).unwrap().split_whitespace().map(|v| v.parse().unwrap()).collect();
    assert!(
        second[11] > 0.4 && second[11] < 1.6,
        "the car moves forward 0.5-1.5 m per frame: {second:?}"
    );
}

#[test]
fn unusable_output_and_parameters_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("plain.txt");
    std::fs::write(&file, "x").unwrap();
    let err = dataset::write_dataset(&small(1), &file.join("sub"), &|_, _| {}).unwrap_err();
    assert!(matches!(err, Error::Io { .. }) && err.to_string().contains("plain.txt/sub"), "{err}");
    let err = dataset::write_dataset(&small(1), &file, &|_, _| {}).unwrap_err();
    assert!(
        err.to_string().contains("plain.txt") && err.to_string().contains("not a folder"),
        "{err}"
    );

    // An earlier (or interrupted) render may be overwritten; the manifest marks it complete.
    let again = dir.path().join("again");
    let cfg =
        DatasetConfig { train_sequences: 1, frames_per_sequence: 1, test_sequences: 0, ..small(1) };
    render(&cfg, &again);
    assert!(again.join("scenes.json").is_file() && !again.join(dataset::INCOMPLETE).exists());
    std::fs::remove_file(again.join("scenes.json")).unwrap();
    std::fs::write(again.join(dataset::INCOMPLETE), "interrupted").unwrap();
    render(&cfg, &again);
    assert!(again.join("scenes.json").is_file() && !again.join(dataset::INCOMPLETE).exists());

    let busy = dir.path().join("busy");
    std::fs::create_dir(&busy).unwrap();
    std::fs::write(busy.join("notes.txt"), "mine").unwrap();
    let err = dataset::write_dataset(&small(1), &busy, &|_, _| {}).unwrap_err();
    assert!(err.to_string().contains("busy") && err.to_string().contains("scenes.json"), "{err}");
    assert_eq!(
        std::fs::read_dir(&busy).unwrap().count(),
        1,
        "nothing written into a foreign folder"
    );

    let err = DatasetConfig { width: 8, height: 8, ..small(1) }.validate().unwrap_err();
    assert!(err.to_string().contains("8x8"), "{err}");
    let err =
        DatasetConfig { train_sequences: 0, test_sequences: 0, ..small(1) }.validate().unwrap_err();
    assert!(err.to_string().contains("nothing to render"), "{err}");
    let err = DatasetConfig {
        render: RenderOptions { supersample: 0, ..RenderOptions::default() },
        ..small(1)
    }
    .validate()
    .unwrap_err();
    assert!(err.to_string().contains("supersample 0"), "{err}");
}
