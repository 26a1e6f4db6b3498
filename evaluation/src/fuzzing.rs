//! Byte-level entry points to the evaluation crate's parsers, for the fuzz targets (`fuzz/`).
//! Each takes arbitrary bytes, must return (an error is fine) and never panic, loop forever or
//! allocate without bound. Not an API: the readers' public functions take paths. The dataset
//! formats' own (npz, npy, pickle, KITTI) are the formats crate's, re-exported here.

use std::path::Path;

pub use edge_depth_formats::fuzzing::{kitti_calib, npy, npz, pickle, split, velodyne};

const NAME: &str = "fuzz-input";

/// A Middlebury disparity PFM.
pub fn pfm(data: &[u8]) {
    let _ = crate::middlebury::parse_pfm(data);
}

/// A Middlebury `calib.txt`, then the depth of a few disparities through it.
pub fn middlebury_calib(data: &[u8]) {
    if let Ok(calib) =
        crate::middlebury::StereoCalib::parse(&String::from_utf8_lossy(data), Path::new(NAME))
    {
        for d in [0.0, 1.0, -1.0, f32::NAN, 1e30] {
            let _ = calib.depth_m(d);
        }
    }
}

/// A latency-budgets TOML file.
pub fn budgets(data: &[u8]) {
    let _ = crate::budgets::Budgets::parse(&String::from_utf8_lossy(data), Path::new(NAME));
}
