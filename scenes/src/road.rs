//! The road: the ground plane `y = 0` with asphalt, lane markings, zebra crossings and cross
//! streets. Coordinates: x to the right of the street axis, z along it.

use crate::materials::Surface;
use crate::math::{smoothstep, v3, Vec3};
use crate::noise::{fbm2, hash2, unit, value2};

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CentreLine {
    DashedWhite,
    DoubleYellow,
    DashedYellow,
    None,
}

/// A street crossing ours between `z0` and `z1`, with no sidewalk or buildings in between.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct CrossStreet {
    pub z0: f32,
    pub z1: f32,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Road {
    pub lanes_per_direction: u32,
    pub lane_width: f32,
    /// Parking lane widths on the left and the right (0: none).
    pub parking: (f32, f32),
    pub centre: CentreLine,
    /// Dash and gap lengths of dashed lines.
    pub dash: (f32, f32),
    pub edge_lines: bool,
    pub line_width: f32,
    pub paint: Vec3,
    /// How worn the paint is, 0..1.
    pub wear: f32,
    pub asphalt: Vec3,
    /// Relative amplitude of the asphalt grain and blotches.
    pub grain: f32,
    /// Share of 6 m cells with a repair patch.
    pub patches: f32,
    pub cross_streets: Vec<CrossStreet>,
    pub zebras: bool,
    pub seed: u32,
}

/// How much of a texture detail of size `feature` survives at `footprint` metres per pixel
/// (the supersampling cannot resolve finer grain; averaging it away avoids sparkle).
pub fn detail(feature: f32, footprint: f32) -> f32 {
    1.0 - smoothstep(0.5 * feature, 2.0 * feature, footprint)
}

impl Road {
    /// Distance from the street axis to the curb on the left and on the right.
    pub fn edges(&self) -> (f32, f32) {
        let lanes = self.lanes_per_direction as f32 * self.lane_width;
        (lanes + self.parking.0, lanes + self.parking.1)
    }

    /// The x of the centre of the right-hand driving lane `k` (0 = next to the centre line).
    pub fn lane_centre(&self, k: u32) -> f32 {
        (k as f32 + 0.5) * self.lane_width
    }

    pub fn cross_street_at(&self, z: f32) -> Option<CrossStreet> {
        self.cross_streets.iter().copied().find(|c| z >= c.z0 && z <= c.z1)
    }

    pub fn surface(&self, p: Vec3, footprint: f32) -> Surface {
        let tar = self.asphalt_at(p, footprint);
        let paint = self.marking(p);
        if paint <= 0.0 {
            return Surface::matte(tar);
        }
        let worn = 1.0 - self.wear * fbm2(p.x * 1.3, p.z * 0.4, 3, self.seed ^ 0x31);
        Surface::matte(tar.lerp(self.paint_at(p), (paint * worn).clamp(0.0, 1.0)))
    }

    fn asphalt_at(&self, p: Vec3, footprint: f32) -> Vec3 {
        let s = self.seed;
        let aggregate = (value2(p.x * 28.0, p.z * 28.0, s) - 0.5) * detail(0.035, footprint);
        let mid = (value2(p.x * 2.0, p.z * 2.0, s ^ 1) - 0.5) * detail(0.5, footprint);
        let blotch = fbm2(p.x * 0.12, p.z * 0.12, 3, s ^ 2) - 0.5;
        let mut c =
            self.asphalt * (1.0 + self.grain * (0.9 * aggregate + 0.35 * mid + 0.8 * blotch));
        // Repair patches: rectangles of newer (darker) or older (lighter) tar in some 6 m cells.
        let (cx, cz) = ((p.x / 6.0).floor() as i32, (p.z / 6.0).floor() as i32);
        let h = hash2(cx, cz, s ^ 3);
        if unit(h) < self.patches {
            let (fx, fz) = (p.x / 6.0 - cx as f32, p.z / 6.0 - cz as f32);
            let (a, b) = (0.15 + 0.3 * unit(h >> 3), 0.1 + 0.3 * unit(h >> 7));
            if fx > a && fx < a + 0.4 && fz > b && fz < b + 0.5 {
                c = c * if h & 1 == 0 { 0.7 } else { 1.25 };
            }
        }
        // Cracks: thin dark lines along the ridges of a noise field.
        let crack = (fbm2(p.x * 0.5, p.z * 0.5, 3, s ^ 4) - 0.5).abs();
        if crack < 0.006 * detail(0.02, footprint) {
            c = c * 0.6;
        }
        // Darker wheel tracks in the driving lanes.
        let lane = self.lane_width;
        let fx = (p.x.abs() / lane).fract();
        if p.x.abs() < self.lanes_per_direction as f32 * lane
            && ((fx - 0.25).abs() < 0.07 || (fx - 0.75).abs() < 0.07)
        {
            c = c * 0.9;
        }
        c
    }

    /// Paint coverage 0..1 at `p`.
    fn marking(&self, p: Vec3) -> f32 {
        let (left, right) = self.edges();
        let edge = if p.x < 0.0 { left } else { right };
        let w = self.line_width;
        let line = |x0: f32| if (p.x - x0).abs() < w * 0.5 { 1.0 } else { 0.0 };
        let dashed = |x0: f32| {
            let period = self.dash.0 + self.dash.1;
            if p.z.rem_euclid(period) < self.dash.0 {
                line(x0)
            } else {
                0.0
            }
        };
        if let Some(c) = self.cross_street_at(p.z) {
            // The crossing street's centre line.
            let mid = (c.z0 + c.z1) * 0.5;
            let along = p.x.rem_euclid(self.dash.0 + self.dash.1) < self.dash.0;
            return if (p.z - mid).abs() < w * 0.5 && along && p.x.abs() > edge.min(3.0) {
                1.0
            } else {
                0.0
            };
        }
        if p.x.abs() > edge {
            return 0.0;
        }
        if self.zebras {
            if self.cross_streets.iter().any(|c| p.z > c.z0 - 5.0 && p.z < c.z0 - 1.0) {
                return if (p.x + 0.25).rem_euclid(1.0) < 0.5 { 1.0 } else { 0.0 };
            }
            // Stop line across our half just before the crossing.
            if self.cross_streets.iter().any(|c| p.z > c.z0 - 6.0 && p.z < c.z0 - 5.5) && p.x > 0.0
            {
                return 1.0;
            }
        }
        let lanes = self.lanes_per_direction;
        let mut paint: f32 = match self.centre {
            CentreLine::DashedWhite | CentreLine::DashedYellow => dashed(0.0),
            CentreLine::DoubleYellow => line(-w * 0.9).max(line(w * 0.9)),
            CentreLine::None => 0.0,
        };
        for k in 1..lanes {
            let x0 = k as f32 * self.lane_width;
            paint = paint.max(dashed(x0)).max(dashed(-x0));
        }
        if self.edge_lines {
            let x0 = lanes as f32 * self.lane_width;
            let inset = |park: f32| if park > 0.0 { x0 } else { x0 - 0.35 };
            paint = paint.max(line(inset(self.parking.1))).max(line(-inset(self.parking.0)));
        }
        paint
    }

    /// Paint colour at `p`: yellow for the yellow centre-line styles, `paint` elsewhere.
    fn paint_at(&self, p: Vec3) -> Vec3 {
        match self.centre {
            CentreLine::DoubleYellow | CentreLine::DashedYellow if p.x.abs() < 0.5 => {
                v3(0.75, 0.55, 0.1)
            }
            _ => self.paint,
        }
    }
}
