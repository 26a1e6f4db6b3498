//! Analytic ray–primitive intersections. Each returns the exact ray parameter of the nearest
//! entry point in `(EPS, t_max)` and the outward normal there, so depth is exact up to f32.

use crate::math::{v3, Ray, Vec3};

/// Hits closer than this (metres) are ignored: keeps shadow rays off their own surface.
pub const EPS: f32 = 1e-3;

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// Axis-aligned box.
    Box { min: Vec3, max: Vec3 },
    /// Vertical capped cylinder standing on `base` (centre of its bottom disc).
    CylinderY { base: Vec3, radius: f32, height: f32 },
    /// Capped cylinder along the x axis (wheels, whose axles cross the street).
    CylinderX { centre: Vec3, radius: f32, half_length: f32 },
    /// Axis-aligned ellipsoid (tree crowns, bushes).
    Ellipsoid { centre: Vec3, radii: Vec3 },
}

/// Where a ray meets a shape.
#[derive(Debug, Clone, Copy)]
pub struct ShapeHit {
    pub t: f32,
    pub normal: Vec3,
}

impl Shape {
    pub fn bounds(&self) -> (Vec3, Vec3) {
        match *self {
            Shape::Box { min, max } => (min, max),
            Shape::CylinderY { base, radius, height } => {
                (base - v3(radius, 0.0, radius), base + v3(radius, height, radius))
            }
            Shape::CylinderX { centre, radius, half_length } => {
                let e = v3(half_length, radius, radius);
                (centre - e, centre + e)
            }
            Shape::Ellipsoid { centre, radii } => (centre - radii, centre + radii),
        }
    }

    /// The same shape moved by `d`.
    pub fn translated(&self, d: Vec3) -> Shape {
        match *self {
            Shape::Box { min, max } => Shape::Box { min: min + d, max: max + d },
            Shape::CylinderY { base, radius, height } => {
                Shape::CylinderY { base: base + d, radius, height }
            }
            Shape::CylinderX { centre, radius, half_length } => {
                Shape::CylinderX { centre: centre + d, radius, half_length }
            }
            Shape::Ellipsoid { centre, radii } => Shape::Ellipsoid { centre: centre + d, radii },
        }
    }

    pub fn intersect(&self, ray: &Ray, t_max: f32) -> Option<ShapeHit> {
        match *self {
            Shape::Box { min, max } => hit_box(ray, min, max, t_max),
            Shape::CylinderY { base, radius, height } => {
                hit_cylinder(ray, base, radius, height, t_max, Axis::Y)
            }
            Shape::CylinderX { centre, radius, half_length } => {
                let base = centre - v3(half_length, 0.0, 0.0);
                hit_cylinder(ray, base, radius, 2.0 * half_length, t_max, Axis::X)
            }
            Shape::Ellipsoid { centre, radii } => hit_ellipsoid(ray, centre, radii, t_max),
        }
    }
}

/// The slab test; `(t_near, t_far)` of the ray's overlap with the box, unclipped.
pub fn slab(ray: &Ray, min: Vec3, max: Vec3) -> (f32, f32) {
    let t1 = (min - ray.origin).mul_elem(ray.inv_dir);
    let t2 = (max - ray.origin).mul_elem(ray.inv_dir);
    let near = t1.min(t2).max_elem();
    let far = t1.max(t2);
    (near, far.x.min(far.y).min(far.z))
}

fn hit_box(ray: &Ray, min: Vec3, max: Vec3, t_max: f32) -> Option<ShapeHit> {
    let (near, far) = slab(ray, min, max);
    // A ray starting inside a box sees no surface of it: solids are only seen from outside.
    if near > far || near <= EPS || near >= t_max {
        return None;
    }
    let t1 = (min - ray.origin).mul_elem(ray.inv_dir);
    let t2 = (max - ray.origin).mul_elem(ray.inv_dir);
    let entry = t1.min(t2);
    let normal = if entry.x >= entry.y && entry.x >= entry.z {
        v3(-ray.dir.x.signum(), 0.0, 0.0)
    } else if entry.y >= entry.z {
        v3(0.0, -ray.dir.y.signum(), 0.0)
    } else {
        v3(0.0, 0.0, -ray.dir.z.signum())
    };
    Some(ShapeHit { t: near, normal })
}

#[derive(Clone, Copy)]
enum Axis {
    X,
    Y,
}

/// A capped cylinder from `base` along `axis` for `length`.
fn hit_cylinder(
    ray: &Ray,
    base: Vec3,
    radius: f32,
    length: f32,
    t_max: f32,
    axis: Axis,
) -> Option<ShapeHit> {
    // Work in (along, a, b) coordinates: `along` is the axis, (a, b) the cross-section plane.
    let split = |v: Vec3| match axis {
        Axis::Y => (v.y, v.x, v.z),
        Axis::X => (v.x, v.y, v.z),
    };
    let join = |along: f32, a: f32, b: f32| match axis {
        Axis::Y => v3(a, along, b),
        Axis::X => v3(along, a, b),
    };
    let (o_al, oa, ob) = split(ray.origin - base);
    let (d_al, da, db) = split(ray.dir);
    let mut best: Option<ShapeHit> = None;

    let qa = da * da + db * db;
    if qa > 1e-12 {
        let qb = oa * da + ob * db;
        let qc = oa * oa + ob * ob - radius * radius;
        let disc = qb * qb - qa * qc;
        if disc >= 0.0 {
            let t = (-qb - disc.sqrt()) / qa;
            let along = o_al + t * d_al;
            if t > EPS && t < t_max && (0.0..=length).contains(&along) {
                let (a, b) = (oa + t * da, ob + t * db);
                best = Some(ShapeHit { t, normal: join(0.0, a, b) * (1.0 / radius) });
            }
        }
    }
    if d_al.abs() > 1e-12 {
        for (cap, sign) in [(0.0, -1.0), (length, 1.0)] {
            let t = (cap - o_al) / d_al;
            if t > EPS && t < best.map_or(t_max, |h| h.t) {
                let (a, b) = (oa + t * da, ob + t * db);
                if a * a + b * b <= radius * radius {
                    best = Some(ShapeHit { t, normal: join(sign, 0.0, 0.0) });
                }
            }
        }
    }
    best
}

fn hit_ellipsoid(ray: &Ray, centre: Vec3, radii: Vec3, t_max: f32) -> Option<ShapeHit> {
    // Scale space so the ellipsoid is the unit sphere; t is unchanged by the scaling.
    let inv = v3(1.0 / radii.x, 1.0 / radii.y, 1.0 / radii.z);
    let o = (ray.origin - centre).mul_elem(inv);
    let d = ray.dir.mul_elem(inv);
    let a = d.dot(d);
    let b = o.dot(d);
    let c = o.dot(o) - 1.0;
    let disc = b * b - a * c;
    if disc < 0.0 || c < 0.0 {
        return None;
    }
    let t = (-b - disc.sqrt()) / a;
    if t <= EPS || t >= t_max {
        return None;
    }
    let p = o + d * t;
    Some(ShapeHit { t, normal: p.mul_elem(inv).normalized() })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ray(o: Vec3, d: Vec3) -> Ray {
        Ray::new(o, d)
    }

    #[test]
    fn box_hit_is_exact_with_the_face_normal() {
        let b = Shape::Box { min: v3(-1.0, 0.0, 10.0), max: v3(1.0, 2.0, 12.0) };
        let h = b.intersect(&ray(v3(0.0, 1.0, 0.0), v3(0.0, 0.0, 1.0)), 100.0).unwrap();
        assert!((h.t - 10.0).abs() < 1e-5 && h.normal == v3(0.0, 0.0, -1.0), "{h:?}");
        assert!(
            b.intersect(&ray(v3(0.0, 1.0, 0.0), v3(0.0, 0.0, 1.0)), 9.0).is_none(),
            "beyond t_max"
        );
        assert!(
            b.intersect(&ray(v3(0.0, 3.0, 0.0), v3(0.0, 0.0, 1.0)), 100.0).is_none(),
            "above the box"
        );
        let side = b.intersect(&ray(v3(5.0, 1.0, 11.0), v3(-1.0, 0.0, 0.0)), 100.0).unwrap();
        assert!((side.t - 4.0).abs() < 1e-5 && side.normal == v3(1.0, 0.0, 0.0));
    }

    #[test]
    fn cylinders_hit_side_and_caps() {
        let pole = Shape::CylinderY { base: v3(0.0, 0.0, 10.0), radius: 0.5, height: 3.0 };
        let h = pole.intersect(&ray(v3(0.0, 1.0, 0.0), v3(0.0, 0.0, 1.0)), 100.0).unwrap();
        assert!(
            (h.t - 9.5).abs() < 1e-5 && (h.normal - v3(0.0, 0.0, -1.0)).length() < 1e-5,
            "{h:?}"
        );
        let top = pole.intersect(&ray(v3(0.1, 10.0, 10.0), v3(0.0, -1.0, 0.0)), 100.0).unwrap();
        assert!((top.t - 7.0).abs() < 1e-5 && top.normal == v3(0.0, 1.0, 0.0), "{top:?}");
        let wheel = Shape::CylinderX { centre: v3(0.0, 0.3, 5.0), radius: 0.3, half_length: 0.1 };
        let h = wheel.intersect(&ray(v3(-3.0, 0.3, 5.0), v3(1.0, 0.0, 0.0)), 100.0).unwrap();
        assert!((h.t - 2.9).abs() < 1e-5 && h.normal == v3(-1.0, 0.0, 0.0), "{h:?}");
    }

    #[test]
    fn ellipsoid_hit_and_normal() {
        let e = Shape::Ellipsoid { centre: v3(0.0, 5.0, 20.0), radii: v3(2.0, 1.0, 4.0) };
        let h = e.intersect(&ray(v3(0.0, 5.0, 0.0), v3(0.0, 0.0, 1.0)), 100.0).unwrap();
        assert!(
            (h.t - 16.0).abs() < 1e-4 && (h.normal - v3(0.0, 0.0, -1.0)).length() < 1e-5,
            "{h:?}"
        );
        let up = e.intersect(&ray(v3(0.0, 0.0, 20.0), v3(0.0, 1.0, 0.0)), 100.0).unwrap();
        assert!((up.t - 4.0).abs() < 1e-4);
    }
}
