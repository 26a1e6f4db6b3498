//! The datasets `edge-depth eval` reads: the KITTI Eigen split (three ground-truth sources), a
//! plain image folder (no ground truth: drift only) and Middlebury-style stereo scenes (metric
//! ground truth from disparity). Every file a layout requires is checked before any inference, so
//! a missing one is named at once rather than after an hour of evaluation.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use crate::kitti::{self, SplitEntry};
use crate::metrics::{EvalOptions, GtMap};
use crate::middlebury::{self, Scene};
use crate::{Error, Result};

/// Where KITTI ground truth comes from (`--gt`).
#[derive(Debug, Clone, PartialEq)]
pub enum GtSource {
    /// Raw velodyne scans projected with the drive's calibration (Monodepth2 `eigen`).
    Velodyne,
    /// The packaged `gt_depths.npz`, one map per split line.
    Npz(PathBuf),
    /// The improved `proj_depth/groundtruth` PNGs (Monodepth2 `eigen_benchmark`).
    Benchmark,
}

impl GtSource {
    /// `velodyne`, `benchmark` or `npz:FILE`.
    pub fn parse(s: &str) -> Result<GtSource> {
        match s {
            "velodyne" => Ok(GtSource::Velodyne),
            "benchmark" => Ok(GtSource::Benchmark),
            _ => match s.strip_prefix("npz:") {
                Some(f) if !f.is_empty() => Ok(GtSource::Npz(PathBuf::from(f))),
                _ => Err(Error::Invalid(format!(
                    "ground truth {s:?}: expected velodyne, benchmark or npz:FILE"
                ))),
            },
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub enum DatasetSpec {
    Kitti { root: PathBuf, split: PathBuf, gt: GtSource },
    Folder { root: PathBuf },
    Middlebury { root: PathBuf },
}

impl DatasetSpec {
    pub fn name(&self) -> &'static str {
        match self {
            DatasetSpec::Kitti { .. } => "kitti",
            DatasetSpec::Folder { .. } => "folder",
            DatasetSpec::Middlebury { .. } => "middlebury",
        }
    }
}

#[derive(Debug, Clone)]
enum GtRef {
    None,
    Velodyne { root: PathBuf, entry: SplitEntry },
    Benchmark { root: PathBuf, entry: SplitEntry },
    Loaded(GtMap),
    Middlebury(Scene),
}

/// One image to evaluate and how to get its ground truth.
#[derive(Debug, Clone)]
pub struct Sample {
    pub name: String,
    pub image: PathBuf,
    gt: GtRef,
}

impl Sample {
    /// The ground truth, read now (`None` for a folder).
    pub fn ground_truth(&self) -> Result<Option<GtMap>> {
        Ok(match &self.gt {
            GtRef::None => None,
            GtRef::Velodyne { root, entry } => Some(kitti::velodyne_gt(root, entry)?),
            GtRef::Benchmark { root, entry } => Some(kitti::benchmark_gt(root, entry)?),
            GtRef::Loaded(map) => Some(map.clone()),
            GtRef::Middlebury(scene) => Some(scene.ground_truth()?),
        })
    }
}

pub struct Dataset {
    pub name: &'static str,
    pub samples: Vec<Sample>,
    /// The metric protocol for this dataset's ground truth (and the drift region).
    pub options: EvalOptions,
    pub has_gt: bool,
}

fn require(path: PathBuf, what: &str) -> Result<()> {
    if path.is_file() {
        Ok(())
    } else {
        Err(Error::Missing { path, what: what.to_string() })
    }
}

/// Lists the dataset's samples and checks that every file they need exists.
pub fn open(spec: &DatasetSpec) -> Result<Dataset> {
    match spec {
        DatasetSpec::Kitti { root, split, gt } => open_kitti(root, split, gt),
        DatasetSpec::Folder { root } => {
            let samples = crate::shift::set::list_inputs(root)?
                .into_iter()
                .map(|image| Sample { name: stem(&image), image, gt: GtRef::None })
                .collect();
            // No ground truth: drift over the whole map.
            let options = EvalOptions { garg_crop: false, ..EvalOptions::default() };
            Ok(Dataset { name: "folder", samples, options, has_gt: false })
        }
        DatasetSpec::Middlebury { root } => {
            let samples = middlebury::scenes(root)?
                .into_iter()
                .map(|s| Sample {
                    name: s.name.clone(),
                    image: s.image.clone(),
                    gt: GtRef::Middlebury(s),
                })
                .collect();
            // Indoor scenes at a few metres: every measured pixel, no KITTI crop.
            let options = EvalOptions { garg_crop: false, ..EvalOptions::default() };
            Ok(Dataset { name: "middlebury", samples, options, has_gt: true })
        }
    }
}

fn stem(p: &Path) -> String {
    p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default()
}

fn open_kitti(root: &Path, split: &Path, gt: &GtSource) -> Result<Dataset> {
    let entries = kitti::read_split(split)?;
    if entries.is_empty() {
        return Err(Error::Malformed {
            path: split.to_path_buf(),
            reason: "the split file has no entries".into(),
        });
    }
    let dates: BTreeSet<&str> = entries.iter().map(|e| e.date()).collect();
    if *gt == GtSource::Velodyne {
        for date in dates {
            for f in ["calib_cam_to_cam.txt", "calib_velo_to_cam.txt"] {
                require(root.join(date).join(f), "KITTI calibration file")?;
            }
        }
    }
    let mut loaded = match gt {
        GtSource::Npz(path) => {
            let maps = kitti::read_gt_npz(path)?;
            kitti::check_count(&entries, &maps, path)?;
            maps.into_iter().map(Some).collect()
        }
        _ => vec![None; entries.len()],
    };
    let mut samples = Vec::with_capacity(entries.len());
    for (entry, map) in entries.into_iter().zip(loaded.iter_mut()) {
        let image = kitti::image_path(root, &entry)?;
        let gt_ref = match gt {
            GtSource::Velodyne => {
                require(
                    entry.velodyne_path(root),
                    &format!("velodyne scan of split entry `{entry}`"),
                )?;
                GtRef::Velodyne { root: root.to_path_buf(), entry: entry.clone() }
            }
            GtSource::Benchmark => {
                require(
                    entry.benchmark_path(root),
                    &format!("benchmark depth PNG of split entry `{entry}`"),
                )?;
                GtRef::Benchmark { root: root.to_path_buf(), entry: entry.clone() }
            }
            GtSource::Npz(_) => GtRef::Loaded(map.take().ok_or_else(|| {
                Error::Invalid(format!("no ground-truth map for split entry `{entry}`"))
            })?),
        };
        samples.push(Sample { name: entry.to_string(), image, gt: gt_ref });
    }
    // Monodepth2: `eigen` (velodyne or its npz) is cropped; `eigen_benchmark` is not.
    let options = EvalOptions { garg_crop: *gt != GtSource::Benchmark, ..EvalOptions::default() };
    Ok(Dataset { name: "kitti", samples, options, has_gt: true })
}
