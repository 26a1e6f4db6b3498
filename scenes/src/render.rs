//! Renders a frame: per pixel an N x N grid of colour samples (anti-aliasing) and one depth
//! ray through the pixel centre (so depth is never averaged across an edge). Rows in parallel.

use rayon::prelude::*;

use crate::camera::{Intrinsics, Pose};
use crate::look::Look;
use crate::scene::{Kind, Scene};
use crate::shading::shade;

/// Colour rays look this far (metres); the road plane is infinite, so this bounds the horizon.
const FAR: f32 = 20_000.0;

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct RenderOptions {
    /// Colour samples per pixel side (1 = none; 2 = 2x2).
    pub supersample: u32,
    /// Depth beyond this (metres) is written as 0, like the sky.
    pub max_depth: f32,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions { supersample: 2, max_depth: 120.0 }
    }
}

/// A rendered frame: 8-bit RGB, camera depth (z, metres; 0 = sky or beyond range) and what each
/// pixel centre sees.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
    pub depth: Vec<f32>,
    pub kinds: Vec<Kind>,
}

pub fn render(
    scene: &Scene,
    look: &Look,
    k: &Intrinsics,
    pose: &Pose,
    opts: &RenderOptions,
    frame_seed: u32,
) -> Frame {
    let (w, h) = (k.width, k.height);
    let mut rgb = vec![0u8; w * h * 3];
    let mut depth = vec![0f32; w * h];
    let mut kinds = vec![Kind::Sky; w * h];
    let n = opts.supersample.max(1);
    let offsets: Vec<f64> = (0..n).map(|s| (s as f64 + 0.5) / n as f64 - 0.5).collect();
    let inv_samples = 1.0 / (n * n) as f32;
    // Metres per pixel at unit depth, for texture filtering.
    let pixel_angle = (1.0 / k.fx) as f32;

    rgb.par_chunks_mut(w * 3)
        .zip(depth.par_chunks_mut(w))
        .zip(kinds.par_chunks_mut(w))
        .enumerate()
        .for_each(|(j, ((rgb_row, depth_row), kind_row))| {
            for i in 0..w {
                let centre = k.direction(i, j, 0.0, 0.0);
                let ray = pose.ray(centre);
                if let Some(hit) = scene.trace(&ray, FAR) {
                    // Ray parameter -> camera z: the ray's forward component is 1 before normalising.
                    let z = hit.t / centre.length();
                    if z <= opts.max_depth {
                        depth_row[i] = z;
                    }
                    kind_row[i] = scene.kind(&hit);
                }
                let mut c = crate::math::Vec3::ZERO;
                for &dv in &offsets {
                    for &du in &offsets {
                        let dir = k.direction(i, j, du, dv);
                        let ray = pose.ray(dir);
                        c = c + match scene.trace(&ray, FAR) {
                            Some(hit) => {
                                // A pixel stretches over a surface seen at a grazing angle.
                                let cos = ray.dir.dot(hit.normal).abs().max(0.15);
                                shade(scene, look, &ray, &hit, hit.t * pixel_angle / cos)
                            }
                            None => look.sky(ray.dir),
                        };
                    }
                }
                let px = look.develop(c * inv_samples, i, j, w, h, frame_seed);
                rgb_row[i * 3..i * 3 + 3].copy_from_slice(&px);
            }
        });
    Frame { width: w, height: h, rgb, depth, kinds }
}
