//! KITTI layout: split files, image paths, velodyne projection on fixtures of known geometry,
//! improved ground truth, and the errors for missing or malformed files.

use std::path::Path;

use edge_depth_formats::kitti::fixture::{self, Calib, DriveSpec, FrameSpec, Scene};
use edge_depth_formats::kitti::{
    benchmark_gt, check_count, image_path, parse_split, read_split, velodyne_gt, CalibFile, GtMap,
    Projection, Side, SplitEntry,
};
use edge_depth_formats::Error;

fn entry(frame: u32, side: Side) -> SplitEntry {
    SplitEntry { folder: format!("{}/{}", fixture::DATE, fixture::DRIVE), frame, side }
}

fn ideal_drive(root: &Path, calib: Calib, points: Vec<[f32; 4]>, side: Side) -> SplitEntry {
    let spec = DriveSpec {
        date: fixture::DATE.into(),
        drive: fixture::DRIVE.into(),
        calib,
        frames: vec![FrameSpec { frame: 5, side, scene: Scene { points } }],
        image_ext: None,
        benchmark: false,
    };
    fixture::write_drive(root, &spec).unwrap().entries.remove(0)
}

fn at(m: &GtMap, col: usize, row: usize) -> f32 {
    m.depth[row * m.width + col]
}

// ---------------------------------------------------------------- split files

#[test]
fn split_lines_as_monodepth2_writes_them() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("test_files.txt");
    std::fs::write(
        &p,
        "2011_09_26/2011_09_26_drive_0002_sync 0000000069 l\n2011_09_26/2011_09_26_drive_0002_sync 0000000054 r\r\n\n2011_10_03/2011_10_03_drive_0047_sync 0000000791 l\n",
    )
    .unwrap();
    let e = read_split(&p).unwrap();
    assert_eq!(e.len(), 3);
    assert_eq!(
        e[0],
        SplitEntry {
            folder: "2011_09_26/2011_09_26_drive_0002_sync".into(),
            frame: 69,
            side: Side::Left
        }
    );
    assert_eq!(e[1].side, Side::Right);
    assert_eq!(e[2].date(), "2011_10_03");
    assert_eq!(e[2].frame, 791);
    assert_eq!(e[0].to_string(), "2011_09_26/2011_09_26_drive_0002_sync 0000000069 l");
    let root = Path::new("/data/kitti");
    assert_eq!(
        e[0].image_path_with(root, "png"),
        Path::new("/data/kitti/2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000069.png")
    );
    assert_eq!(
        e[1].image_path_with(root, "jpg"),
        Path::new("/data/kitti/2011_09_26/2011_09_26_drive_0002_sync/image_03/data/0000000054.jpg")
    );
    assert_eq!(
        e[0].velodyne_path(root),
        Path::new(
            "/data/kitti/2011_09_26/2011_09_26_drive_0002_sync/velodyne_points/data/0000000069.bin"
        )
    );
    assert_eq!(
        e[0].benchmark_path(root),
        Path::new("/data/kitti/2011_09_26/2011_09_26_drive_0002_sync/proj_depth/groundtruth/image_02/0000000069.png")
    );
}

#[test]
fn split_errors_name_file_and_line() {
    let p = Path::new("splits/eigen/test_files.txt");
    let good = "2011_09_26/2011_09_26_drive_0002_sync 0000000069 l\n";
    for (bad, why) in [
        ("2011_09_26/2011_09_26_drive_0002_sync 0000000069 x", "side"),
        ("2011_09_26/2011_09_26_drive_0002_sync 00000000a9 l", "frame"),
        ("2011_09_26/2011_09_26_drive_0002_sync 0000000069", "2 fields"),
        ("2011_09_26/2011_09_26_drive_0002_sync 0000000069 l extra", "4 fields"),
        ("drive_only 0000000069 l", "<date>/<drive>"),
    ] {
        let text = format!("{good}{good}{bad}\n{good}");
        let err = parse_split(&text, p).unwrap_err();
        let msg = err.to_string();
        assert!(matches!(err, Error::Malformed { .. }), "{msg}");
        assert!(
            msg.contains("test_files.txt") && msg.contains("line 3") && msg.contains(why),
            "{msg}"
        );
    }
    let err = read_split("/nonexistent/test_files.txt").unwrap_err();
    assert!(
        matches!(err, Error::Missing { .. })
            && err.to_string().contains("/nonexistent/test_files.txt"),
        "{err}"
    );
}

#[test]
fn split_file_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("s.txt");
    let entries =
        vec![entry(69, Side::Left), entry(0, Side::Right), entry(4_000_000_000, Side::Left)];
    fixture::write_split(&p, &entries).unwrap();
    assert_eq!(read_split(&p).unwrap(), entries);
}

// ---------------------------------------------------------------- images

#[test]
fn image_path_png_then_jpg() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let e = entry(69, Side::Left);
    let err = image_path(root, &e).unwrap_err();
    assert!(matches!(err, Error::Missing { .. }));
    assert!(err.to_string().contains("image_02/data/0000000069.png"), "{err}");

    let jpg = e.image_path_with(root, "jpg");
    fixture::write_image(&jpg, 16, 8).unwrap();
    assert_eq!(image_path(root, &e).unwrap(), jpg);
    let png = e.image_path_with(root, "png");
    fixture::write_image(&png, 16, 8).unwrap();
    assert_eq!(image_path(root, &e).unwrap(), png);
    assert!(image::open(&png).is_ok() && image::open(&jpg).is_ok());
}

// ---------------------------------------------------------------- velodyne projection

#[test]
fn ideal_rig_pixels_by_hand() {
    // Ideal rig 64x32, f = 32, cx = 32.5, cy = 16.5; velodyne (x, y, z) -> camera (-y, -z, x):
    //   u = 32 (-y) / x + 32.5, v = 32 (-z) / x + 16.5, pixel = round_half_even(.) - 1.
    let dir = tempfile::tempdir().unwrap();
    let pts = vec![
        [8.0, 5.5, 0.0, 0.3], // u = -22 + 32.5 = 10.5 -> 10 (even) -> col 9; v = 16.5 -> 16 -> row 15
        [8.0, 5.25, -0.25, 0.3], // u = 11.5 -> 12 -> col 11; v = 17.5 -> 18 -> row 17
        [8.0, 4.0, 2.0, 0.3], // u = 16.5 -> 16 -> col 15; v = 8.5 -> 8 -> row 7
        [16.0, -15.5, 0.0, 0.3], // u = 31 + 32.5 = 63.5 -> 64 -> col 63 (last column, kept)
        [16.0, -16.0, 0.0, 0.3], // u = 64.5 -> 64 -> col 63 too, farther than nothing: depth 16
        [16.0, -16.5, 0.0, 0.3], // u = 65.5 -> 66 -> col 65: outside, dropped
        [8.0, 8.0, 0.0, 0.3], // u = 0.5 -> 0 -> col -1: dropped
        [8.0, 7.75, 0.0, 0.3], // u = 1.5 -> 2 -> col 1
        [8.0, 0.0, -4.0, 0.3], // v = 32.5 -> 32 -> row 31 (last row, kept), u = 32.5 -> 32 -> col 31
        [8.0, 0.0, -4.25, 0.3], // v = 33.5 -> 34 -> row 33: dropped
        [-8.0, -5.5, 0.0, 0.3], // behind (x < 0): would land on col 9 row 15 too, must be dropped
        [0.0, 1.0, 1.0, 0.3],  // x = 0: kept by x >= 0 but projects to infinity: dropped, no panic
    ];
    let e = ideal_drive(dir.path(), Calib::ideal_small(), pts, Side::Left);
    let gt = velodyne_gt(dir.path(), &e).unwrap();
    assert_eq!((gt.width, gt.height), (64, 32));
    let mut want = vec![0.0f32; 64 * 32];
    for (c, r, d) in
        [(9, 15, 8.0), (11, 17, 8.0), (15, 7, 8.0), (63, 16 - 1, 16.0), (1, 15, 8.0), (31, 31, 8.0)]
    {
        want[r * 64 + c] = d;
    }
    for (i, (g, w)) in gt.depth.iter().zip(&want).enumerate() {
        assert_eq!(g, w, "pixel col {} row {}", i % 64, i / 64);
    }
    assert!(gt.name.ends_with("velodyne_points/data/0000000005.bin"), "{}", gt.name);
}

#[test]
fn duplicates_keep_the_nearest_in_any_order() {
    let dir = tempfile::tempdir().unwrap();
    // (8, 5.25, 0): u = 11.5 -> col 11, v = 16.5 -> row 15; (4, 2.5, 0): u = -20 + 32.5 = 12.5 ->
    // 12 (even) -> col 11, row 15: the same pixel at 4 m. And (2, 1.25, 0): u = 12.5 -> col 11.
    let pts = vec![[8.0, 5.25, 0.0, 0.1], [4.0, 2.5, 0.0, 0.1], [8.0, 5.25, 0.0, 0.1]];
    let e = ideal_drive(dir.path(), Calib::ideal_small(), pts, Side::Left);
    let gt = velodyne_gt(dir.path(), &e).unwrap();
    assert_eq!(at(&gt, 11, 15), 4.0);
    assert_eq!(gt.measured(), 1);

    let dir = tempfile::tempdir().unwrap();
    let pts = vec![[2.0, 1.25, 0.0, 0.1], [8.0, 5.25, 0.0, 0.1], [4.0, 2.5, 0.0, 0.1]];
    let e = ideal_drive(dir.path(), Calib::ideal_small(), pts, Side::Left);
    assert_eq!(at(&velodyne_gt(dir.path(), &e).unwrap(), 11, 15), 2.0);
}

#[test]
fn right_camera_uses_p_rect_03() {
    // P_rect_03 has tx = -f * 0.5 = -16: u = (32 X - 16) / Z + 32.5 with X = -y, Z = x.
    // (8, 5.5, 0): left u = 10.5 -> col 9; right u = (-176 - 16) / 8 + 32.5 = 8.5 -> 8 -> col 7.
    let dir = tempfile::tempdir().unwrap();
    let e = ideal_drive(dir.path(), Calib::ideal_small(), vec![[8.0, 5.5, 0.0, 0.0]], Side::Right);
    let gt = velodyne_gt(dir.path(), &e).unwrap();
    assert_eq!(at(&gt, 7, 15), 8.0);
    assert_eq!(gt.measured(), 1);
    let left = SplitEntry { side: Side::Left, ..e };
    assert_eq!(at(&velodyne_gt(dir.path(), &left).unwrap(), 9, 15), 8.0);
}

/// The KITTI calibration chain worked through step by step (camera frame, rectified frame,
/// image), to locate a velodyne point independently of the library's matrix product.
fn kitti_pixel(p: [f64; 3]) -> (f64, f64) {
    let c2c = CalibFile::parse(fixture::KITTI_CAM_TO_CAM, Path::new("c2c"));
    let v2c = CalibFile::parse(fixture::KITTI_VELO_TO_CAM, Path::new("v2c"));
    let r = v2c.get("R", 9).unwrap();
    let t = v2c.get("T", 3).unwrap();
    let cam: Vec<f64> = (0..3)
        .map(|i| r[3 * i] * p[0] + r[3 * i + 1] * p[1] + r[3 * i + 2] * p[2] + t[i])
        .collect();
    let rr = c2c.get("R_rect_00", 9).unwrap();
    let rect: Vec<f64> = (0..3)
        .map(|i| rr[3 * i] * cam[0] + rr[3 * i + 1] * cam[1] + rr[3 * i + 2] * cam[2])
        .collect();
    let pp = c2c.get("P_rect_02", 12).unwrap();
    let img: Vec<f64> = (0..3)
        .map(|i| {
            pp[4 * i] * rect[0] + pp[4 * i + 1] * rect[1] + pp[4 * i + 2] * rect[2] + pp[4 * i + 3]
        })
        .collect();
    (img[0] / img[2], img[1] / img[2])
}

#[test]
fn kitti_calibration_wall_lands_where_the_geometry_says() {
    let dir = tempfile::tempdir().unwrap();
    let d = 20.0f32;
    let spec = DriveSpec {
        frames: vec![FrameSpec { frame: 69, side: Side::Left, scene: Scene::wall_and_ground(d) }],
        ..DriveSpec::kitti(0)
    };
    let drive = fixture::write_drive(dir.path(), &spec).unwrap();
    let gt = velodyne_gt(dir.path(), &drive.entries[0]).unwrap();
    assert_eq!((gt.width, gt.height), (1242, 375));
    assert!(gt == drive.gt[0]);

    // Depth is the velodyne x: every measured pixel is the wall (exactly d) or a road point (x < d).
    let wall = gt.depth.iter().filter(|&&v| v == d).count();
    assert!(wall > 5000, "{wall} wall pixels");
    assert!(gt.depth.iter().all(|&v| v == 0.0 || (v >= 4.0 && v <= d)));

    // Wall points near the sensor's height, straight ahead and 4 m to each side (the scene's
    // own samples, so that they exist).
    let scene = &spec.frames[0].scene;
    let nearest = |y: f32, z: f32| {
        scene
            .points
            .iter()
            .filter(|p| p[0] == d)
            .min_by(|a, b| {
                ((a[1] - y).abs() + (a[2] - z).abs())
                    .total_cmp(&((b[1] - y).abs() + (b[2] - z).abs()))
            })
            .copied()
            .unwrap()
    };
    for y in [-4.0f32, 0.0, 4.0] {
        let p = nearest(y, 0.0);
        let (u, v) = kitti_pixel([p[0] as f64, p[1] as f64, p[2] as f64]);
        let (c, r) = (u.round() as usize - 1, v.round() as usize - 1);
        assert_eq!(at(&gt, c, r), d, "wall point {p:?} at col {c} row {r}");
        // Pinhole sanity: about f * (-y) / (d - 0.27) right of the principal point.
        let approx = 609.56 + 721.54 * (-p[1] as f64) / (d as f64 - 0.27);
        assert!((u - approx).abs() < 12.0, "u {u} vs pinhole {approx}");
    }
    // The wall spans |y| <= 8 m: about 721.5 * 16 / 19.7 = 586 columns around the sensor row.
    let (_, v0) = kitti_pixel([d as f64, 0.0, 0.0]);
    let row = v0.round() as usize - 1;
    let cols: Vec<usize> =
        (0..gt.width).filter(|&c| (row - 3..=row + 3).any(|r| at(&gt, c, r) == d)).collect();
    let span = cols.last().unwrap() - cols.first().unwrap() + 1;
    assert!((575..=600).contains(&span), "wall span {span} columns");
    // The road is below the wall's foot and nearer.
    let (_, v_foot) = kitti_pixel([d as f64, 0.0, -fixture::VELO_HEIGHT as f64]);
    let below = (v_foot.round() as usize + 3).min(gt.height - 1);
    assert!(
        (0..gt.width).any(|c| {
            let x = at(&gt, c, below);
            x > 0.0 && x < d
        }),
        "road under row {below}"
    );
    // Nothing from behind the car.
    assert!(gt.depth.iter().all(|&v| v >= 0.0));
}

#[test]
fn reflectance_is_ignored() {
    let scene = Scene::wall_and_ground(12.0);
    let mut other = scene.clone();
    for p in &mut other.points {
        p[3] = 7.0;
    }
    let gt = |s: Scene| {
        let dir = tempfile::tempdir().unwrap();
        let spec = DriveSpec {
            frames: vec![FrameSpec { frame: 1, side: Side::Left, scene: s }],
            ..DriveSpec::kitti(0)
        };
        fixture::write_drive(dir.path(), &spec).unwrap().gt.remove(0).depth
    };
    let (a, b) = (gt(scene), gt(other));
    assert!(a.iter().any(|&v| v > 0.0));
    assert!(a == b, "reflectance changed the projection");
}

#[test]
fn projection_matrix_of_the_ideal_rig() {
    let c = Calib::ideal_small();
    let p = Projection::from_calib(
        &CalibFile::parse(&c.cam_to_cam(), Path::new("a")),
        &CalibFile::parse(&c.velo_to_cam(), Path::new("b")),
        Side::Left,
    )
    .unwrap();
    assert_eq!((p.width, p.height), (64, 32));
    // rows: [0, -f, cx, 0], [0, 0, -f, cy]... in velodyne (x, y, z, 1) order.
    assert_eq!(
        p.p_velo2im,
        [[32.5, -32.0, 0.0, 0.0], [16.5, 0.0, -32.0, 0.0], [1.0, 0.0, 0.0, 0.0]]
    );
}

// ---------------------------------------------------------------- errors on files

#[test]
fn missing_and_malformed_files_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let e = ideal_drive(root, Calib::ideal_small(), vec![[8.0, 0.0, 0.0, 0.0]], Side::Left);
    assert!(velodyne_gt(root, &e).is_ok());

    // Missing .bin
    let other = SplitEntry { frame: 6, ..e.clone() };
    let err = velodyne_gt(root, &other).unwrap_err();
    assert!(
        matches!(err, Error::Missing { .. })
            && err.to_string().contains("velodyne_points/data/0000000006.bin"),
        "{err}"
    );

    // Truncated .bin
    std::fs::write(e.velodyne_path(root), [0u8; 15]).unwrap();
    let err = velodyne_gt(root, &e).unwrap_err();
    assert!(
        matches!(err, Error::Malformed { .. }) && err.to_string().contains("0000000005.bin"),
        "{err}"
    );

    // Missing calibration files, each named.
    let c2c = root.join(fixture::DATE).join("calib_cam_to_cam.txt");
    let v2c = root.join(fixture::DATE).join("calib_velo_to_cam.txt");
    let text = std::fs::read_to_string(&c2c).unwrap();
    std::fs::remove_file(&c2c).unwrap();
    let err = velodyne_gt(root, &e).unwrap_err();
    assert!(
        matches!(err, Error::Missing { .. }) && err.to_string().contains("calib_cam_to_cam.txt"),
        "{err}"
    );
    // A calibration file without the right camera's matrix.
    let no_p3: String =
        text.lines().filter(|l| !l.starts_with("P_rect_03")).map(|l| format!("{l}\n")).collect();
    std::fs::write(&c2c, no_p3).unwrap();
    let right = SplitEntry { side: Side::Right, ..e.clone() };
    let err = velodyne_gt(root, &right).unwrap_err();
    assert!(
        err.to_string().contains("calib_cam_to_cam.txt") && err.to_string().contains("P_rect_03"),
        "{err}"
    );
    // A short S_rect_02.
    std::fs::write(&c2c, text.replace("S_rect_02: 64 32", "S_rect_02: 64")).unwrap();
    let err = velodyne_gt(root, &e).unwrap_err();
    assert!(err.to_string().contains("S_rect_02") && err.to_string().contains("1 values"), "{err}");
    std::fs::write(&c2c, &text).unwrap();
    std::fs::remove_file(&v2c).unwrap();
    let err = velodyne_gt(root, &e).unwrap_err();
    assert!(
        matches!(err, Error::Missing { .. }) && err.to_string().contains("calib_velo_to_cam.txt"),
        "{err}"
    );
}

#[test]
fn calib_lines_that_are_not_numbers_are_skipped() {
    let c = CalibFile::parse(
        "calib_time: 09-Jan-2012 13:57:47\nS_rect_02: 1.242000e+03 3.750000e+02\nnot a line\n",
        Path::new("x"),
    );
    assert_eq!(c.get("S_rect_02", 2).unwrap(), &[1242.0, 375.0]);
    assert!(c.get("calib_time", 2).is_err());
}

// ---------------------------------------------------------------- improved ground truth

#[test]
fn benchmark_png_round_trip_and_errors() {
    let dir = tempfile::tempdir().unwrap();
    let drive = fixture::write_drive(dir.path(), &DriveSpec::kitti(2)).unwrap();
    for (e, want) in drive.entries.iter().zip(&drive.gt) {
        let got = benchmark_gt(dir.path(), e).unwrap();
        assert_eq!((got.width, got.height), (want.width, want.height));
        for (g, w) in got.depth.iter().zip(&want.depth) {
            assert_eq!(*g, (w * 256.0).round() / 256.0);
        }
        assert!(image_path(dir.path(), e)
            .unwrap()
            .ends_with(format!("image_02/data/{}.png", e.frame_name())));
    }
    // 1/256 m units by hand.
    let map = GtMap::new("hand", 3, 1, vec![0.0, 1.0, 80.5]).unwrap();
    let p = dir.path().join("hand.png");
    fixture::write_depth_png(&p, &map).unwrap();
    let img = image::open(&p).unwrap().into_luma16();
    assert_eq!(img.into_raw(), vec![0, 256, 20608]);
    let back = edge_depth_formats::kitti::read_depth_png(&p).unwrap();
    assert_eq!(back.depth, vec![0.0, 1.0, 80.5]);

    let missing = SplitEntry { frame: 1234, ..drive.entries[0].clone() };
    let err = benchmark_gt(dir.path(), &missing).unwrap_err();
    assert!(matches!(err, Error::Missing { .. }));
    assert!(err.to_string().contains("proj_depth/groundtruth/image_02/0000001234.png"), "{err}");

    // An 8-bit PNG is not KITTI depth.
    let e = &drive.entries[0];
    image::GrayImage::new(4, 4).save(e.benchmark_path(dir.path())).unwrap();
    let err = benchmark_gt(dir.path(), e).unwrap_err();
    assert!(matches!(err, Error::Malformed { .. }) && err.to_string().contains("16-bit"), "{err}");
    std::fs::write(e.benchmark_path(dir.path()), b"not a png").unwrap();
    assert!(benchmark_gt(dir.path(), e).unwrap_err().to_string().contains(&e.frame_name()));
}

#[test]
fn count_check_names_both_counts() {
    let entries = vec![entry(1, Side::Left), entry(2, Side::Left), entry(3, Side::Left)];
    let gts = vec![GtMap::new("a", 1, 1, vec![1.0]).unwrap(); 2];
    let err = check_count(&entries, &gts, "splits/eigen/gt_depths.npz").unwrap_err();
    let msg = err.to_string();
    assert!(msg.contains("gt_depths.npz") && msg.contains('2') && msg.contains('3'), "{msg}");
    assert!(check_count(&entries[..2], &gts, "x").is_ok());
}

#[test]
fn fixture_drive_is_kitti_layout() {
    let dir = tempfile::tempdir().unwrap();
    let mut spec = DriveSpec::kitti(1);
    spec.image_ext = Some("jpg".into());
    let drive = fixture::write_drive(dir.path(), &spec).unwrap();
    let base = dir.path().join("2011_09_26");
    for p in [
        "calib_cam_to_cam.txt",
        "calib_velo_to_cam.txt",
        "2011_09_26_drive_0002_sync/velodyne_points/data/0000000069.bin",
        "2011_09_26_drive_0002_sync/image_02/data/0000000069.jpg",
        "2011_09_26_drive_0002_sync/proj_depth/groundtruth/image_02/0000000069.png",
    ] {
        assert!(base.join(p).is_file(), "{p}");
    }
    let img = image::open(image_path(dir.path(), &drive.entries[0]).unwrap()).unwrap();
    assert_eq!((img.width(), img.height()), (1242, 375));
}
