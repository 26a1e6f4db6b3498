//! Radiance of a hit: Lambert diffuse under the sun (with a hard shadow ray) and the sky, a
//! mirrored sky for glossy surfaces, and distance haze.

use crate::look::Look;
use crate::math::{smoothstep, v3, Ray, Vec3};
use crate::scene::{Hit, Scene};

/// Shadow rays start this far off the surface.
const OFFSET: f32 = 2e-3;
/// Sun shadows are cast by objects within this distance (beyond, the sun is unblocked).
const SHADOW_REACH: f32 = 200.0;

pub fn shade(scene: &Scene, look: &Look, ray: &Ray, hit: &Hit, footprint: f32) -> Vec3 {
    let surface = scene.surface(hit, footprint);
    let mut n = hit.normal;
    if n.dot(ray.dir) > 0.0 {
        n = -n;
    }
    let lift = hit.point + n * OFFSET;

    let mut light = look.ambient_light(n) * ambient_occlusion(scene, hit, lift, n);
    let facing = n.dot(look.sun_dir);
    if facing > 0.0 && !scene.occluded(&Ray::new(lift, look.sun_dir), SHADOW_REACH) {
        light = light + look.sun * facing;
    }
    let mut c = surface.albedo.mul_elem(light);
    if surface.gloss > 0.0 {
        let r = ray.dir - n * (2.0 * ray.dir.dot(n));
        let fresnel = 0.3 + 0.7 * (1.0 + ray.dir.dot(n)).clamp(0.0, 1.0).powi(5);
        // Below the horizon a mirror sees the (dim) street.
        let env = if r.y > 0.0 { look.sky(r) } else { look.horizon * 0.18 };
        c = c + env * (surface.gloss * fresnel);
    }
    look.haze(c, hit.t, ray.dir)
}

/// A cheap stand-in for ambient occlusion: ground points under something (a car, a tree) lose
/// most of the sky light, and walls darken a little towards their foot.
fn ambient_occlusion(scene: &Scene, hit: &Hit, lift: Vec3, n: Vec3) -> f32 {
    if n.y > 0.9 {
        if scene.occluded(&Ray::new(lift, v3(0.0, 1.0, 0.0)), 2.5) {
            return 0.35;
        }
        return 1.0;
    }
    0.8 + 0.2 * smoothstep(0.0, 0.8, hit.point.y)
}
