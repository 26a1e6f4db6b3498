//! One frame's world: the road plane plus the primitives standing on it, in a BVH.

use crate::bvh::Bvh;
use crate::materials::{Material, Surface};
use crate::math::{v3, Ray, Vec3};
use crate::road::Road;
use crate::shapes::{Shape, EPS};

/// What a pixel sees (kept per pixel for tests and statistics; not written to the dataset).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Kind {
    Sky,
    Road,
    Sidewalk,
    Building,
    Vehicle,
    Vegetation,
    Pole,
    Clutter,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Primitive {
    pub shape: Shape,
    pub material: Material,
    pub kind: Kind,
}

#[derive(Debug, Clone, Copy)]
pub struct Hit {
    pub t: f32,
    pub point: Vec3,
    /// Outward unit normal.
    pub normal: Vec3,
    /// Index of the primitive; `None` for the road plane.
    pub primitive: Option<usize>,
}

pub struct Scene {
    pub road: Road,
    shapes: Vec<Shape>,
    looks: Vec<(Material, Kind)>,
    bvh: Bvh,
}

impl Scene {
    pub fn new(road: Road, primitives: Vec<Primitive>) -> Scene {
        let shapes: Vec<Shape> = primitives.iter().map(|p| p.shape).collect();
        let looks = primitives.iter().map(|p| (p.material, p.kind)).collect();
        let bvh = Bvh::build(&shapes);
        Scene { road, shapes, looks, bvh }
    }

    pub fn len(&self) -> usize {
        self.shapes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.shapes.is_empty()
    }

    /// The nearest surface along `ray` before `t_max`.
    pub fn trace(&self, ray: &Ray, t_max: f32) -> Option<Hit> {
        let mut best = None;
        let mut limit = t_max;
        if ray.dir.y < 0.0 {
            let t = -ray.origin.y / ray.dir.y;
            if t > EPS && t < limit {
                limit = t;
                best =
                    Some(Hit { t, point: ray.at(t), normal: v3(0.0, 1.0, 0.0), primitive: None });
            }
        }
        if let Some((i, h)) = self.bvh.nearest(&self.shapes, ray, limit) {
            best = Some(Hit { t: h.t, point: ray.at(h.t), normal: h.normal, primitive: Some(i) });
        }
        if let Some(h) = best.as_mut() {
            // The road plane is exactly y = 0; keep its points there despite rounding.
            if h.primitive.is_none() {
                h.point.y = 0.0;
            }
        }
        best
    }

    /// Whether anything blocks `ray` before `t_max` (shadow and occlusion rays; the road plane
    /// never shadows: rays start on or above it).
    pub fn occluded(&self, ray: &Ray, t_max: f32) -> bool {
        self.bvh.any(&self.shapes, ray, t_max)
    }

    pub fn kind(&self, hit: &Hit) -> Kind {
        hit.primitive.map_or(Kind::Road, |i| self.looks[i].1)
    }

    /// The surface at a hit; `footprint` is the pixel's size there in metres.
    pub fn surface(&self, hit: &Hit, footprint: f32) -> Surface {
        match hit.primitive {
            None => self.road.surface(hit.point, footprint),
            Some(i) => self.looks[i].0.surface(&self.shapes[i], hit.point, hit.normal, footprint),
        }
    }
}
