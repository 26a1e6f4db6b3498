//! `scenes.json`: generator version, global seed, every parameter, counts and each sequence's
//! seed and drawn style, so a set can be reproduced and described.

use crate::camera::{Intrinsics, CAMERA_HEIGHT};
use crate::dataset::{DatasetConfig, SequencePlan, Split, DATE};
use crate::sequence::{Sequence, SequenceSummary, FRAME_RATE, VELODYNE_OFFSET};

pub const FILE: &str = "scenes.json";
pub const GENERATOR: &str = "edge-depth-scenes";
/// Bumped whenever the same seed and parameters would render different bytes.
pub const VERSION: u32 = 1;

#[derive(Debug, Clone, serde::Serialize)]
pub struct SequenceEntry {
    pub drive: String,
    pub split: Split,
    pub index: u32,
    /// As a string: JSON readers often hold numbers as doubles, which would round a u64.
    pub seed: String,
    pub frames: u32,
    #[serde(flatten)]
    pub summary: SequenceSummary,
}

impl SequenceEntry {
    pub fn new(plan: &SequencePlan, seq: &Sequence) -> SequenceEntry {
        SequenceEntry {
            drive: plan.folder(),
            split: plan.split,
            index: plan.index,
            seed: plan.seed.to_string(),
            frames: plan.frames,
            summary: seq.summary(),
        }
    }
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct Counts {
    pub train_sequences: u32,
    pub test_sequences: u32,
    pub train_frames: usize,
    pub test_frames: usize,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct Manifest {
    pub generator: &'static str,
    pub version: u32,
    pub seed: String,
    pub command: String,
    pub date: &'static str,
    pub config: DatasetConfig,
    pub camera: Camera,
    pub conventions: Conventions,
    pub counts: Counts,
    pub sequences: Vec<SequenceEntry>,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct Camera {
    pub intrinsics: Intrinsics,
    pub height_above_road_m: f32,
    pub velodyne_offset_in_camera_m: [f32; 3],
    pub frame_rate_hz: f32,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct Conventions {
    pub pixel_centre: &'static str,
    pub depth_png: &'static str,
    pub velodyne: &'static str,
    pub poses: &'static str,
}

impl Manifest {
    pub fn new(
        cfg: &DatasetConfig,
        k: &Intrinsics,
        train_frames: usize,
        test_frames: usize,
        sequences: Vec<SequenceEntry>,
    ) -> Manifest {
        let command = format!(
            "edge-depth render --out DIR --sequences {} --frames-per-sequence {} --test-sequences {} --test-frames-per-sequence {} --seed {} --size {}x{} --supersample {}",
            cfg.train_sequences,
            cfg.frames_per_sequence,
            cfg.test_sequences,
            cfg.test_frames_per_sequence,
            cfg.seed,
            cfg.width,
            cfg.height,
            cfg.render.supersample
        );
        let o = VELODYNE_OFFSET;
        Manifest {
            generator: GENERATOR,
            version: VERSION,
            seed: cfg.seed.to_string(),
            command,
            date: DATE,
            config: cfg.clone(),
            camera: Camera {
                intrinsics: *k,
                height_above_road_m: CAMERA_HEIGHT,
                velodyne_offset_in_camera_m: [o.x, o.y, o.z],
                frame_rate_hz: FRAME_RATE,
            },
            conventions: Conventions {
                pixel_centre: "column i, row j is centred at u = i + 1, v = j + 1 of P_rect_02 (KITTI devkit; Monodepth2 subtracts 1 after rounding)",
                depth_png: "proj_depth/groundtruth/image_02: uint16 = round(camera z in metres * 256), taken at the pixel centre; 0 = sky or beyond max_depth",
                velodyne: "float32 x forward, y left, z up, reflectance; x equals the camera depth (no fore-aft offset)",
                poses: "poses.txt: per frame the 3x4 camera-to-first-camera transform, row-major (KITTI odometry)",
            },
            counts: Counts { train_sequences: cfg.train_sequences, test_sequences: cfg.test_sequences, train_frames, test_frames },
            sequences,
        }
    }

    pub fn to_json(&self) -> Vec<u8> {
        let mut v = serde_json::to_vec_pretty(self).unwrap_or_default();
        v.push(b'\n');
        v
    }
}
