//! The camera: KITTI's rectified left colour camera scaled to the output size, and its pose.
//!
//! Pixel convention: the projection matrix written to `calib_cam_to_cam.txt` maps a point to
//! `(u, v)` and KITTI's devkit (and Monodepth2's `generate_depth_map`) put it in pixel
//! `(round(u) - 1, round(v) - 1)`, so the centre of column `i`, row `j` is at `u = i + 1`,
//! `v = j + 1`. The renderer casts its rays through exactly those points.

use crate::math::{v3, Basis, Ray, Vec3};

/// KITTI raw 2011_09_26, `P_rect_02`: focal length and principal point at 1242x375.
pub const KITTI_SIZE: (f64, f64) = (1242.0, 375.0);
pub const KITTI_F: f64 = 721.5377;
pub const KITTI_CX: f64 = 609.5593;
pub const KITTI_CY: f64 = 172.854;
/// Camera height above the road in the KITTI rig (metres).
pub const CAMERA_HEIGHT: f32 = 1.65;

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Intrinsics {
    pub width: usize,
    pub height: usize,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    /// KITTI's camera scaled to `width x height`: square pixels with the focal length and `cx`
    /// scaled by the width, `cy` by the height.
    pub fn kitti_scaled(width: usize, height: usize) -> Intrinsics {
        let sx = width as f64 / KITTI_SIZE.0;
        let sy = height as f64 / KITTI_SIZE.1;
        Intrinsics {
            width,
            height,
            fx: KITTI_F * sx,
            fy: KITTI_F * sx,
            cx: KITTI_CX * sx,
            cy: KITTI_CY * sy,
        }
    }

    /// Direction in camera coordinates (x right, y down, z forward, z = 1) through the point
    /// `(i + 1 + du, j + 1 + dv)`, with `du, dv` the offset from the centre of pixel (i, j).
    pub fn direction(&self, i: usize, j: usize, du: f64, dv: f64) -> Vec3 {
        let x = (i as f64 + 1.0 + du - self.cx) / self.fx;
        let y = (j as f64 + 1.0 + dv - self.cy) / self.fy;
        v3(x as f32, y as f32, 1.0)
    }
}

/// A rig pose: origin in the world (x right, y up, z along the street) and the camera axes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub origin: Vec3,
    /// Columns: camera x (right), y (down), z (forward) in world coordinates.
    pub basis: Basis,
}

impl Pose {
    /// A camera at `origin` turned right by `yaw`, tilted down by `pitch` and rolled by `roll`
    /// about its forward axis, all in radians.
    pub fn new(origin: Vec3, yaw: f32, pitch: f32, roll: f32) -> Pose {
        let forward = v3(yaw.sin() * pitch.cos(), -pitch.sin(), yaw.cos() * pitch.cos());
        let right = v3(yaw.cos(), 0.0, -yaw.sin());
        let down = right.cross(forward);
        let (s, c) = roll.sin_cos();
        let basis = Basis { x: right * c + down * s, y: down * c - right * s, z: forward };
        Pose { origin, basis }
    }

    /// The world ray along a camera-frame direction.
    pub fn ray(&self, camera_dir: Vec3) -> Ray {
        Ray::new(self.origin, self.basis.apply(camera_dir))
    }

    /// World point -> camera coordinates.
    pub fn to_camera(&self, p: Vec3) -> Vec3 {
        self.basis.inverse_apply(p - self.origin)
    }

    /// The same rig moved by `offset`, given in camera coordinates (the velodyne's mount).
    pub fn offset(&self, offset: Vec3) -> Pose {
        Pose { origin: self.origin + self.basis.apply(offset), basis: self.basis }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kitti_scaling_matches_the_brief() {
        let k = Intrinsics::kitti_scaled(640, 192);
        assert!((k.fx - 721.5377 * 640.0 / 1242.0).abs() < 1e-9 && k.fx == k.fy);
        assert!((k.cx - 609.5593 * 640.0 / 1242.0).abs() < 1e-9);
        assert!((k.cy - 172.854 * 192.0 / 375.0).abs() < 1e-9);
    }

    #[test]
    fn pose_axes_are_orthonormal_and_pitch_looks_down() {
        let p = Pose::new(v3(0.0, 1.65, 0.0), 0.1, 0.02, -0.01);
        let b = p.basis;
        for (a, c) in [(b.x, b.y), (b.y, b.z), (b.x, b.z)] {
            assert!(a.dot(c).abs() < 1e-6);
        }
        assert!((b.x.length() - 1.0).abs() < 1e-6 && (b.z.length() - 1.0).abs() < 1e-6);
        assert!(b.z.y < 0.0, "positive pitch tilts the view down");
        let level = Pose::new(Vec3::ZERO, 0.0, 0.0, 0.0);
        assert_eq!(level.basis.y, v3(0.0, -1.0, 0.0));
        let q = v3(1.0, 2.0, 3.0);
        assert!((p.basis.apply(p.to_camera(q)) + p.origin - q).length() < 1e-5);
    }
}
