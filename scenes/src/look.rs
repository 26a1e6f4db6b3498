//! A sequence's light and camera response: sun, sky, haze, exposure, white balance, sensor
//! noise. Radiance is linear RGB; `develop` turns it into 8-bit sRGB-like values.

use crate::math::{smoothstep, Vec3};
use crate::noise::{fbm2, hash3, unit};

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Look {
    /// Unit vector towards the sun.
    pub sun_dir: Vec3,
    /// Sun irradiance (colour x intensity) on a surface facing it.
    pub sun: Vec3,
    pub zenith: Vec3,
    pub horizon: Vec3,
    /// Scale of the sky's diffuse light.
    pub ambient: f32,
    /// Cloud cover 0..1 (1 with `overcast`).
    pub clouds: f32,
    pub overcast: bool,
    /// Distance (m) at which haze hides 63% of a surface; large = mild.
    pub haze_distance: f32,
    pub exposure: f32,
    pub white_balance: Vec3,
    /// Sensor noise, standard deviation in 8-bit levels.
    pub noise: f32,
    pub vignette: f32,
    pub seed: u32,
}

impl Look {
    /// Sky radiance in direction `dir` (unit), sun disc and clouds included.
    pub fn sky(&self, dir: Vec3) -> Vec3 {
        let up = dir.y.max(0.0);
        let mut c = self.horizon.lerp(self.zenith, smoothstep(0.0, 0.45, up).sqrt());
        if !self.overcast {
            let cos_sun = dir.dot(self.sun_dir);
            let glow = (cos_sun.max(0.0)).powf(24.0) * 0.6 + (cos_sun.max(0.0)).powf(600.0) * 6.0;
            c = c + self.sun * glow * (1.0 - self.clouds * 0.7);
            if cos_sun > 0.99996 {
                c = c + self.sun * 40.0;
            }
        }
        if self.clouds > 0.0 && dir.y > 0.01 {
            // Clouds on a plane far above: their texture shrinks towards the horizon.
            let (u, w) = (dir.x / dir.y, dir.z / dir.y);
            let n = fbm2(u * 0.6 + 13.0, w * 0.6, 5, self.seed ^ 0xc10d);
            let cover = smoothstep(1.0 - self.clouds, 1.0 - self.clouds + 0.25, n)
                * smoothstep(0.01, 0.12, dir.y);
            let lit = if self.overcast {
                self.horizon * 0.95
            } else {
                self.horizon * 1.15 + self.sun * 0.08
            };
            let shade = 0.8 + 0.4 * fbm2(u * 2.0, w * 2.0, 3, self.seed ^ 0x5eed);
            c = c.lerp(lit * shade, cover);
        }
        c
    }

    /// Diffuse light from the sky and the ground on a surface with unit normal `n`.
    pub fn ambient_light(&self, n: Vec3) -> Vec3 {
        let sky = self.horizon.lerp(self.zenith, 0.5) * (0.55 + 0.45 * n.y);
        let bounce = (self.horizon * 0.25 + self.sun * 0.05) * (0.5 - 0.5 * n.y);
        (sky + bounce) * self.ambient
    }

    /// Mixes haze into radiance `c` seen at distance `t` along `dir`: the horizon's colour,
    /// brighter towards the sun (no clouds: haze sits below them).
    pub fn haze(&self, c: Vec3, t: f32, dir: Vec3) -> Vec3 {
        let amount = 1.0 - (-t / self.haze_distance).exp();
        let towards_sun =
            if self.overcast { 0.0 } else { dir.dot(self.sun_dir).max(0.0).powi(8) * 0.3 };
        c.lerp(self.horizon + self.sun * towards_sun, amount)
    }

    /// Camera response for pixel (i, j) of a `w x h` image: vignetting, exposure, white
    /// balance, a filmic shoulder, gamma, and noise seeded by `frame_seed`.
    pub fn develop(
        &self,
        c: Vec3,
        i: usize,
        j: usize,
        w: usize,
        h: usize,
        frame_seed: u32,
    ) -> [u8; 3] {
        let (dx, dy) = ((i as f32 + 0.5) / w as f32 - 0.5, (j as f32 + 0.5) / h as f32 - 0.5);
        let vig = 1.0 - self.vignette * (dx * dx + dy * dy * 0.5);
        let e = c.mul_elem(self.white_balance) * (self.exposure * vig);
        let mut out = [0u8; 3];
        for (k, o) in out.iter_mut().enumerate() {
            let x = e[k].max(0.0);
            let mapped = 1.0 - (-1.6 * x).exp();
            let g = mapped.powf(1.0 / 2.2) * 255.0;
            // Two uniform draws: roughly Gaussian, zero mean.
            let r = unit(hash3(i as i32, j as i32, k as i32, frame_seed))
                + unit(hash3(j as i32, i as i32, k as i32 + 5, frame_seed))
                - 1.0;
            *o = (g + r * self.noise * 2.45).round().clamp(0.0, 255.0) as u8;
        }
        out
    }
}
