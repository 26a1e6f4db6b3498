//! edge-depth-scenes: procedural street scenes for training and evaluating monocular depth.
//!
//! A CPU ray caster with analytic ray–primitive intersections (so depth is exact): a road with
//! lane markings and cross streets, curbs and sidewalks, building facades, parked and moving
//! cars, street lights, signs, trees and clutter under a sun with hard shadows, a sky with
//! clouds, and per-sequence exposure and white balance. A KITTI-like rig drives along the
//! street; every frame is written in KITTI raw layout (RGB, dense depth PNG, velodyne scan)
//! with split files and a manifest. Everything follows from one seed.

pub mod bvh;
pub mod camera;
pub mod dataset;
pub mod error;
pub mod facade;
pub mod lidar;
pub mod look;
pub mod manifest;
pub mod materials;
pub mod math;
pub mod noise;
pub mod render;
pub mod road;
pub mod scene;
pub mod sequence;
pub mod shading;
pub mod shapes;
pub mod street;

pub use dataset::{write_dataset, DatasetConfig};
pub use error::{Error, Result};
