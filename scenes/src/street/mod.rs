//! Procedural streets: the layout of one sequence (road, sidewalks, buildings, street
//! furniture, trees, parked and moving cars), generated once from the sequence's generator and
//! instantiated per frame (moving cars advance, far geometry is culled).

use rand::Rng;

use crate::math::{v3, Vec3};
use crate::road::{CrossStreet, Road};
use crate::scene::{Primitive, Scene};

mod buildings;
mod ground;
pub mod palette;
mod props;
pub mod style;
mod vehicles;

pub use style::{District, Style};

/// Width of the curb stone between the road and the sidewalk slabs.
pub const CURB_WIDTH: f32 = 0.2;

/// Where the recording car drives: it starts at `start_z` in the lane centred at `lane_x` and
/// advances `speed` metres per frame for `frames` frames.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ego {
    pub start_z: f32,
    pub lane_x: f32,
    pub speed: f32,
    pub frames: u32,
}

/// Primitives that move along z by `speed` metres per frame (traffic).
#[derive(Debug, Clone, PartialEq)]
pub struct Mover {
    pub parts: Vec<Primitive>,
    pub speed: f32,
}

/// What the generators of each part share: the style, the road and the street's extent.
pub(crate) struct Plan<'a> {
    pub style: &'a Style,
    pub road: &'a Road,
    /// z range the street is built over.
    pub span: (f32, f32),
    pub ego: Ego,
}

impl Plan<'_> {
    /// -1 for the left side (index 0), +1 for the right (index 1).
    pub fn sign(side: usize) -> f32 {
        if side == 0 {
            -1.0
        } else {
            1.0
        }
    }

    /// Distance from the axis to the curb of `side`.
    pub fn curb(&self, side: usize) -> f32 {
        let (l, r) = self.road.edges();
        if side == 0 {
            l
        } else {
            r
        }
    }

    /// Distance from the axis to the back of the sidewalk, where the lots begin.
    pub fn frontage(&self, side: usize) -> f32 {
        self.curb(side) + CURB_WIDTH + self.style.sides[side].sidewalk
    }

    /// Whether `[z0, z1]` overlaps a cross street (widened by `margin`).
    pub fn crosses(&self, z0: f32, z1: f32, margin: f32) -> bool {
        self.road.cross_streets.iter().any(|c| z1 > c.z0 - margin && z0 < c.z1 + margin)
    }

    /// The stretches of street between cross streets.
    pub fn segments(&self) -> Vec<(f32, f32)> {
        let mut out = Vec::new();
        let mut z = self.span.0;
        for c in &self.road.cross_streets {
            out.push((z, c.z0));
            z = c.z1;
        }
        out.push((z, self.span.1));
        out
    }
}

/// Spans along z already taken on a side's curb strip (poles, trees, signs), to keep them apart.
#[derive(Debug, Default)]
pub(crate) struct Strip {
    taken: Vec<(f32, f32)>,
}

impl Strip {
    /// Takes `[z - half, z + half]` if it is free.
    pub fn take(&mut self, z: f32, half: f32) -> bool {
        if self.taken.iter().any(|&(a, b)| z + half > a && z - half < b) {
            return false;
        }
        self.taken.push((z - half, z + half));
        true
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Street {
    pub style: Style,
    pub road: Road,
    pub ego: Ego,
    statics: Vec<Primitive>,
    movers: Vec<Mover>,
}

impl Street {
    /// Generates a street of `district` over `span`; `place` puts the recording car on the road.
    pub fn generate<R: Rng>(
        rng: &mut R,
        district: District,
        span: (f32, f32),
        place: impl FnOnce(&Road) -> Ego,
    ) -> Street {
        let seed = rng.gen();
        let mut road = style::road(rng, district, seed);
        let ego = place(&road);
        let style = style::style(rng, district);
        road.cross_streets = cross_streets(rng, &style, span, ego.start_z);
        let plan = Plan { style: &style, road: &road, span, ego };

        let mut statics = Vec::new();
        ground::sidewalks(&plan, rng, &mut statics);
        let mut strips = [Strip::default(), Strip::default()];
        for (side, strip) in strips.iter_mut().enumerate() {
            buildings::side(&plan, side, rng, &mut statics);
            props::lights(&plan, side, rng, strip, &mut statics);
            props::street_trees(&plan, side, rng, strip, &mut statics);
        }
        props::signs(&plan, rng, &mut strips, &mut statics);
        props::clutter(&plan, rng, &mut strips, &mut statics);
        vehicles::parked(&plan, rng, &mut statics);
        let movers = vehicles::traffic(&plan, rng);
        Street { style, road, ego, statics, movers }
    }

    /// Number of static primitives and of moving objects.
    pub fn counts(&self) -> (usize, usize) {
        (self.statics.len(), self.movers.len())
    }

    /// The scene at `frame`, keeping what overlaps `z_window` (the rest cannot be seen).
    pub fn scene_at(&self, frame: u32, z_window: (f32, f32)) -> Scene {
        let keep = |p: &Primitive| {
            let (lo, hi) = p.shape.bounds();
            hi.z >= z_window.0 && lo.z <= z_window.1
        };
        let mut prims: Vec<Primitive> = self.statics.iter().filter(|p| keep(p)).copied().collect();
        for m in &self.movers {
            let d = v3(0.0, 0.0, m.speed * frame as f32);
            prims.extend(
                m.parts
                    .iter()
                    .map(|p| Primitive { shape: p.shape.translated(d), ..*p })
                    .filter(keep),
            );
        }
        Scene::new(self.road.clone(), prims)
    }
}

/// Cross streets at random along the street, none in the first 30 m ahead of the start.
fn cross_streets<R: Rng>(
    rng: &mut R,
    style: &Style,
    span: (f32, f32),
    start_z: f32,
) -> Vec<CrossStreet> {
    let mut out = Vec::new();
    let mut z = start_z + 30.0;
    let rate = style.cross_street_per_100m.max(1e-3) / 100.0;
    loop {
        z += 15.0 + exponential(rng, rate);
        let width = rng.gen_range(10.0..18.0);
        if z + width > span.1 - 20.0 {
            break;
        }
        out.push(CrossStreet { z0: z, z1: z + width });
        z += width + 25.0;
    }
    out
}

/// An exponentially distributed gap with `rate` events per metre.
pub(crate) fn exponential<R: Rng>(rng: &mut R, rate: f32) -> f32 {
    -(1.0 - rng.gen::<f32>()).ln() / rate
}

/// `base` with its y replaced.
pub(crate) fn at_height(base: Vec3, y: f32) -> Vec3 {
    v3(base.x, y, base.z)
}
