//! A Velodyne HDL-64E-like scan of the same scene: 64 beams between +2 and -24.9 degrees of
//! elevation, swept over the camera's field of view, points in velodyne coordinates (x forward,
//! y left, z up) with a reflectance from the surface albedo.

use rayon::prelude::*;

use crate::camera::Pose;
use crate::math::v3;
use crate::scene::Scene;

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct LidarSpec {
    pub beams: u32,
    /// Elevation of the top and bottom beams (degrees).
    pub elevation: (f32, f32),
    /// Azimuth swept either side of straight ahead (degrees): the camera's view plus a margin
    /// (points outside the image are useless for its ground truth and only make files larger).
    pub half_azimuth: f32,
    pub azimuth_step: f32,
    pub max_range: f32,
}

impl Default for LidarSpec {
    fn default() -> Self {
        LidarSpec {
            beams: 64,
            elevation: (2.0, -24.9),
            half_azimuth: 45.0,
            azimuth_step: 0.16,
            max_range: 120.0,
        }
    }
}

/// Scans from `pose` (the velodyne's origin; its basis is the camera's: the rig is rigid).
pub fn scan(scene: &Scene, pose: &Pose, spec: &LidarSpec) -> Vec<[f32; 4]> {
    let steps = (2.0 * spec.half_azimuth / spec.azimuth_step).round() as i32;
    (0..spec.beams)
        .into_par_iter()
        .map(|b| {
            let frac = if spec.beams > 1 { b as f32 / (spec.beams - 1) as f32 } else { 0.0 };
            let el = (spec.elevation.0 + (spec.elevation.1 - spec.elevation.0) * frac).to_radians();
            let mut out = Vec::new();
            for s in 0..=steps {
                let az = (spec.half_azimuth - s as f32 * spec.azimuth_step).to_radians();
                // Velodyne (x fwd, y left, z up) -> camera (x right, y down, z fwd) = (-y, -z, x).
                let velo = v3(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
                let ray = pose.ray(v3(-velo.y, -velo.z, velo.x));
                let Some(hit) = scene.trace(&ray, spec.max_range) else { continue };
                let p = velo * hit.t;
                let a = scene.surface(&hit, 0.0).albedo;
                let reflectance = (0.3 * a.x + 0.6 * a.y + 0.1 * a.z).clamp(0.0, 1.0);
                out.push([p.x, p.y, p.z, reflectance]);
            }
            out
        })
        .collect::<Vec<_>>()
        .concat()
}
