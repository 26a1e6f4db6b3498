//! A rendered dataset in KITTI raw layout: train and held-out test sequences, their split
//! files, the rig's calibration and a `scenes.json` manifest that reproduces the set.
//!
//! ```text
//! <out>/2011_09_26/calib_cam_to_cam.txt, calib_velo_to_cam.txt      (the rendered rig)
//! <out>/2011_09_26/2011_09_26_drive_%04d_sync/image_02/data/%010d.png                  (RGB)
//! <out>/2011_09_26/2011_09_26_drive_%04d_sync/proj_depth/groundtruth/image_02/%010d.png (uint16, m x 256)
//! <out>/2011_09_26/2011_09_26_drive_%04d_sync/velodyne_points/data/%010d.bin           (float32 x4)
//! <out>/2011_09_26/2011_09_26_drive_%04d_sync/poses.txt   (camera to first camera, 3x4 per frame)
//! <out>/train_files.txt, test_files.txt, scenes.json
//! ```
//! `scenes.json` is written last; while a render runs (or after it failed) the folder holds
//! `scenes.incomplete` instead.
//! Train drives are numbered from 0001, test drives from 9001; the two never share a scene.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use edge_depth_formats::kitti::layout::{self, Calib};
use edge_depth_formats::kitti::{Side, SplitEntry};
use edge_depth_formats::GtMap;

use crate::camera::{Intrinsics, Pose};
use crate::lidar::LidarSpec;
use crate::manifest::{self, Manifest};
use crate::render::RenderOptions;
use crate::sequence::{Sequence, VELODYNE_OFFSET};
use crate::{Error, Result};

/// The date folder of every drive (KITTI's first recording day; the rig is the same throughout).
pub const DATE: &str = "2011_09_26";
pub const FIRST_TEST_DRIVE: u32 = 9001;
pub const MAX_TRAIN_SEQUENCES: u32 = 9000;
pub const MAX_TEST_SEQUENCES: u32 = 999;

#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct DatasetConfig {
    pub train_sequences: u32,
    pub frames_per_sequence: u32,
    pub test_sequences: u32,
    pub test_frames_per_sequence: u32,
    pub seed: u64,
    pub width: usize,
    pub height: usize,
    pub render: RenderOptions,
    pub lidar: LidarSpec,
}

pub const DEFAULT_TRAIN_SEQUENCES: u32 = 40;
pub const DEFAULT_FRAMES_PER_SEQUENCE: u32 = 50;
pub const DEFAULT_TEST_SEQUENCES: u32 = 6;
pub const DEFAULT_TEST_FRAMES_PER_SEQUENCE: u32 = 20;
pub const DEFAULT_SEED: u64 = 1;

impl Default for DatasetConfig {
    fn default() -> Self {
        DatasetConfig {
            train_sequences: DEFAULT_TRAIN_SEQUENCES,
            frames_per_sequence: DEFAULT_FRAMES_PER_SEQUENCE,
            test_sequences: DEFAULT_TEST_SEQUENCES,
            test_frames_per_sequence: DEFAULT_TEST_FRAMES_PER_SEQUENCE,
            seed: DEFAULT_SEED,
            width: 640,
            height: 192,
            render: RenderOptions::default(),
            lidar: LidarSpec::default(),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Split {
    Train,
    Test,
}

/// One sequence to render: where it goes and its seed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SequencePlan {
    pub split: Split,
    /// Index within its split.
    pub index: u32,
    pub drive: u32,
    pub seed: u64,
    pub frames: u32,
}

impl SequencePlan {
    pub fn drive_name(&self) -> String {
        format!("{DATE}_drive_{:04}_sync", self.drive)
    }

    pub fn folder(&self) -> String {
        format!("{DATE}/{}", self.drive_name())
    }
}

/// The seed of sequence `index` of `split`: its own ChaCha8 stream of the global seed, so the
/// test scenes stay the same whatever the number of training sequences.
pub fn sequence_seed(global: u64, split: Split, index: u32) -> u64 {
    let mut rng = ChaCha8Rng::seed_from_u64(global);
    let domain = match split {
        Split::Train => 0u64,
        Split::Test => 1u64 << 32,
    };
    rng.set_stream(domain | index as u64);
    rng.next_u64()
}

impl DatasetConfig {
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Invalid(m));
        if self.width < 16 || self.height < 16 || self.width > 8192 || self.height > 8192 {
            return bad(format!(
                "size {}x{}: width and height must be 16..8192",
                self.width, self.height
            ));
        }
        if self.train_sequences + self.test_sequences == 0 {
            return bad("nothing to render: 0 train and 0 test sequences".into());
        }
        if self.train_sequences > MAX_TRAIN_SEQUENCES {
            return bad(format!(
                "--sequences {}: at most {MAX_TRAIN_SEQUENCES}",
                self.train_sequences
            ));
        }
        if self.test_sequences > MAX_TEST_SEQUENCES {
            return bad(format!(
                "--test-sequences {}: at most {MAX_TEST_SEQUENCES}",
                self.test_sequences
            ));
        }
        if (self.train_sequences > 0 && self.frames_per_sequence == 0)
            || (self.test_sequences > 0 && self.test_frames_per_sequence == 0)
        {
            return bad("frames per sequence must be at least 1".into());
        }
        if !(1..=8).contains(&self.render.supersample) {
            return bad(format!("supersample {}: expected 1..8", self.render.supersample));
        }
        if !(self.render.max_depth > 0.0 && self.render.max_depth <= 255.0) {
            return bad(format!(
                "max depth {} m: the 16-bit PNGs hold 0..255 m",
                self.render.max_depth
            ));
        }
        Ok(())
    }

    pub fn intrinsics(&self) -> Intrinsics {
        Intrinsics::kitti_scaled(self.width, self.height)
    }

    /// The calibration of the rendered rig (identity rectification, the velodyne 8 cm above).
    pub fn calib(&self) -> Calib {
        let k = self.intrinsics();
        let o = VELODYNE_OFFSET;
        // The devkit's rows: one focal length (fx == fy) and the principal point.
        Calib::Ideal {
            width: k.width as u32,
            height: k.height as u32,
            f: k.fx,
            cx: k.cx,
            cy: k.cy,
            baseline: 0.54,
            velo_offset: [o.x as f64, o.y as f64, o.z as f64],
        }
    }

    /// Every sequence, train first.
    pub fn plans(&self) -> Vec<SequencePlan> {
        let train = (0..self.train_sequences).map(|i| SequencePlan {
            split: Split::Train,
            index: i,
            drive: i + 1,
            seed: sequence_seed(self.seed, Split::Train, i),
            frames: self.frames_per_sequence,
        });
        let test = (0..self.test_sequences).map(|i| SequencePlan {
            split: Split::Test,
            index: i,
            drive: FIRST_TEST_DRIVE + i,
            seed: sequence_seed(self.seed, Split::Test, i),
            frames: self.test_frames_per_sequence,
        });
        train.chain(test).collect()
    }
}

/// What [`write_dataset`] did.
#[derive(Debug, Clone)]
pub struct Summary {
    pub frames: usize,
    pub seconds: f64,
    pub train_split: PathBuf,
    pub test_split: PathBuf,
    pub manifest: PathBuf,
}

/// Present while a render is under way (or after one failed): the folder is ours to overwrite,
/// but the set in it is not complete.
pub const INCOMPLETE: &str = "scenes.incomplete";

/// Checks that `out` can take a dataset: a folder that is new, empty, or an earlier render
/// (it has a `scenes.json` or a `scenes.incomplete`), which is then overwritten file by file.
pub fn prepare_output(out: &Path) -> Result<()> {
    if out.exists() && !out.is_dir() {
        return Err(Error::Refused {
            path: out.to_path_buf(),
            reason: "exists and is not a folder".into(),
        });
    }
    std::fs::create_dir_all(out).map_err(|e| Error::Io { path: out.to_path_buf(), source: e })?;
    let mut entries =
        std::fs::read_dir(out).map_err(|e| Error::Io { path: out.to_path_buf(), source: e })?;
    let ours = out.join(manifest::FILE).is_file() || out.join(INCOMPLETE).is_file();
    if entries.next().is_some() && !ours {
        return Err(Error::Refused {
            path: out.to_path_buf(),
            reason: format!("is not empty and holds no {}: not overwriting it", manifest::FILE),
        });
    }
    // From here until the new manifest is written, the folder says it is incomplete.
    layout::write_bytes(
        &out.join(INCOMPLETE),
        b"an edge-depth render is writing or was interrupted here\n",
    )?;
    let old = out.join(manifest::FILE);
    if old.is_file() {
        std::fs::remove_file(&old).map_err(|e| Error::Io { path: old, source: e })?;
    }
    Ok(())
}

/// Renders the dataset into `out`; `progress(done, total)` is called after each frame (from
/// the worker threads).
pub fn write_dataset(
    cfg: &DatasetConfig,
    out: &Path,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<Summary> {
    cfg.validate()?;
    prepare_output(out)?;
    let start = Instant::now();
    layout::write_calib(out, DATE, &cfg.calib())?;
    let plans = cfg.plans();
    let total: usize = plans.iter().map(|p| p.frames as usize).sum();
    let done = AtomicUsize::new(0);
    let k = cfg.intrinsics();
    let mut sequences = Vec::new();
    let (mut train, mut test) = (Vec::new(), Vec::new());
    for plan in &plans {
        let seq = Sequence::generate(plan.seed, plan.frames);
        let drive = out.join(plan.folder());
        let entries: Vec<SplitEntry> = (0..plan.frames)
            .map(|f| SplitEntry { folder: plan.folder(), frame: f, side: Side::Left })
            .collect();
        entries.par_iter().try_for_each(|entry| -> Result<()> {
            let cap = seq.capture(entry.frame, &k, &cfg.render, &cfg.lidar);
            let f = &cap.frame;
            layout::write_rgb_png(&entry.image_path_with(out, "png"), f.width, f.height, &f.rgb)?;
            let gt = GtMap {
                width: f.width,
                height: f.height,
                depth: f.depth.clone(),
                name: entry.to_string(),
            };
            layout::write_depth_png(&entry.benchmark_path(out), &gt)?;
            layout::write_velodyne(&entry.velodyne_path(out), &cap.velodyne)?;
            progress(done.fetch_add(1, Ordering::Relaxed) + 1, total);
            Ok(())
        })?;
        let poses: Vec<Pose> = (0..plan.frames).map(|f| seq.motion.pose(f)).collect();
        layout::write_bytes(&drive.join("poses.txt"), poses_text(&poses).as_bytes())?;
        sequences.push(manifest::SequenceEntry::new(plan, &seq));
        match plan.split {
            Split::Train => train.extend(entries),
            Split::Test => test.extend(entries),
        }
    }
    let train_split = out.join("train_files.txt");
    let test_split = out.join("test_files.txt");
    layout::write_split(&train_split, &train)?;
    layout::write_split(&test_split, &test)?;
    // The manifest goes last: its presence says the set is complete.
    let manifest_path = out.join(manifest::FILE);
    let m = Manifest::new(cfg, &k, train.len(), test.len(), sequences);
    layout::write_bytes(&manifest_path, &m.to_json())?;
    let marker = out.join(INCOMPLETE);
    std::fs::remove_file(&marker).map_err(|e| Error::Io { path: marker, source: e })?;
    Ok(Summary {
        frames: total,
        seconds: start.elapsed().as_secs_f64(),
        train_split,
        test_split,
        manifest: manifest_path,
    })
}

/// KITTI odometry `poses.txt`: per frame the 3x4 camera-to-first-camera matrix, row-major.
pub fn poses_text(poses: &[Pose]) -> String {
    let Some(first) = poses.first() else { return String::new() };
    let mut s = String::new();
    for p in poses {
        // Columns: this camera's axes and origin expressed in the first camera's frame.
        let cols = [
            first.basis.inverse_apply(p.basis.x),
            first.basis.inverse_apply(p.basis.y),
            first.basis.inverse_apply(p.basis.z),
            first.to_camera(p.origin),
        ];
        let rows: Vec<String> =
            (0..3).flat_map(|r| cols.iter().map(move |c| format!("{:.6e}", c[r]))).collect();
        s += &rows.join(" ");
        s.push('\n');
    }
    s
}
