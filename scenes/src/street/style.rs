//! The per-sequence street style: district type, road cross-section, building and street
//! furniture statistics, all drawn from the sequence's generator.

use rand::Rng;

use crate::materials::LotGround;
use crate::math::{v3, Vec3};
use crate::road::{CentreLine, Road};
use crate::street::palette::{self, vary};

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum District {
    /// Continuous mid- and high-rise blocks, shops, little green.
    Urban,
    /// Detached and terraced houses behind front yards, many trees.
    Residential,
    /// Wide low sheds and offices behind car parks and verges.
    Suburban,
}

/// One side of the street beyond the curb.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct SideStyle {
    pub sidewalk: f32,
    pub slab: f32,
    pub paving: Vec3,
    pub lot: LotGround,
    pub lot_color: Vec3,
}

#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Style {
    pub district: District,
    pub curb_height: f32,
    pub curb_color: Vec3,
    /// Left (x < 0) and right sides.
    pub sides: [SideStyle; 2],
    pub heights: (f32, f32),
    pub widths: (f32, f32),
    pub depths: (f32, f32),
    pub setbacks: (f32, f32),
    pub gap_chance: f32,
    pub shopfront_chance: f32,
    /// Weights of plaster, brick, panels, siding, curtain wall.
    pub finishes: [f32; 5],
    pub back_row: bool,
    pub parked_density: f32,
    /// Moving cars per 100 m in each direction's lanes.
    pub traffic_per_100m: f32,
    pub lead_car: bool,
    /// Street-tree spacing along the sidewalk (metres), when there are street trees.
    pub tree_spacing: Option<(f32, f32)>,
    pub yard_trees: f32,
    pub light_spacing: (f32, f32),
    /// 1 = right side only, 2 = left only, 3 = both.
    pub light_sides: u8,
    pub pole_color: Vec3,
    pub sign_per_100m: f32,
    pub clutter_per_100m: f32,
    pub hedge_chance: f32,
    pub fence_chance: f32,
    pub cross_street_per_100m: f32,
}

/// Draws a road cross-section.
pub fn road<R: Rng>(rng: &mut R, district: District, seed: u32) -> Road {
    let lanes =
        if rng.gen_bool(if district == District::Urban { 0.45 } else { 0.2 }) { 2 } else { 1 };
    let lane_width = rng.gen_range(2.9..3.6);
    let parking_chance = match district {
        District::Urban => 0.75,
        District::Residential => 0.65,
        District::Suburban => 0.3,
    };
    let mut parking = || if rng.gen_bool(parking_chance) { rng.gen_range(2.0..2.4) } else { 0.0 };
    let parking = (parking(), parking());
    let centre = match rng.gen_range(0..10) {
        0..=4 => CentreLine::DashedWhite,
        5..=6 => CentreLine::DoubleYellow,
        7 => CentreLine::DashedYellow,
        _ => CentreLine::None,
    };
    let grey = rng.gen_range(0.06..0.2);
    let tint = rng.gen_range(-0.01..0.015);
    Road {
        lanes_per_direction: lanes,
        lane_width,
        parking,
        centre,
        dash: (rng.gen_range(2.0..4.0), rng.gen_range(3.0..8.0)),
        edge_lines: rng.gen_bool(0.65),
        line_width: rng.gen_range(0.1..0.16),
        paint: vary(rng, v3(0.72, 0.72, 0.68), 0.08),
        wear: rng.gen_range(0.0..0.8),
        asphalt: v3(grey + tint, grey, grey - tint * 0.5),
        grain: rng.gen_range(0.2..0.7),
        patches: rng.gen_range(0.0..0.25),
        cross_streets: Vec::new(),
        zebras: rng.gen_bool(0.6),
        seed,
    }
}

fn side<R: Rng>(rng: &mut R, district: District) -> SideStyle {
    let (lot, lot_color) = match (district, rng.gen_range(0..4)) {
        (District::Urban, _) => (LotGround::Paving, vary(rng, v3(0.4, 0.38, 0.35), 0.15)),
        (_, 0) => (LotGround::Gravel, vary(rng, v3(0.35, 0.32, 0.27), 0.1)),
        (_, 1) => (LotGround::Dirt, vary(rng, v3(0.28, 0.2, 0.12), 0.15)),
        _ => (LotGround::Grass, palette::pick_varied(rng, &palette::FOLIAGE, 0.2)),
    };
    let sidewalk = match district {
        District::Urban => rng.gen_range(2.5..5.0),
        District::Residential => rng.gen_range(1.5..3.0),
        District::Suburban => rng.gen_range(1.2..2.5),
    };
    SideStyle {
        sidewalk,
        slab: rng.gen_range(0.4..1.2),
        paving: vary(rng, v3(0.42, 0.41, 0.39), 0.18),
        lot,
        lot_color,
    }
}

/// Draws the street style of a sequence.
pub fn style<R: Rng>(rng: &mut R, district: District) -> Style {
    let curb_height = rng.gen_range(0.1..0.18);
    let curb_color = vary(rng, v3(0.5, 0.49, 0.47), 0.1);
    let sides = [side(rng, district), side(rng, district)];
    let pole_color = palette::pick(
        rng,
        &[v3(0.35, 0.35, 0.36), v3(0.05, 0.05, 0.05), v3(0.06, 0.14, 0.08), v3(0.55, 0.55, 0.55)],
    );
    match district {
        District::Urban => Style {
            district,
            curb_height,
            curb_color,
            sides,
            heights: (9.0, rng.gen_range(18.0..40.0)),
            widths: (8.0, 30.0),
            depths: (10.0, 25.0),
            setbacks: (0.0, rng.gen_range(0.0..1.5)),
            gap_chance: rng.gen_range(0.02..0.12),
            shopfront_chance: rng.gen_range(0.3..0.8),
            finishes: [3.0, 2.0, 2.0, 0.2, 1.0],
            back_row: rng.gen_bool(0.6),
            parked_density: rng.gen_range(0.5..0.95),
            traffic_per_100m: rng.gen_range(0.5..3.0),
            lead_car: rng.gen_bool(0.5),
            tree_spacing: rng.gen_bool(0.4).then_some((8.0, 16.0)),
            yard_trees: 0.0,
            light_spacing: (18.0, 30.0),
            light_sides: rng.gen_range(1..=3),
            pole_color,
            sign_per_100m: rng.gen_range(1.0..4.0),
            clutter_per_100m: rng.gen_range(2.0..8.0),
            hedge_chance: 0.05,
            fence_chance: 0.05,
            cross_street_per_100m: rng.gen_range(0.2..0.8),
        },
        District::Residential => Style {
            district,
            curb_height,
            curb_color,
            sides,
            heights: (4.0, rng.gen_range(7.0..12.0)),
            widths: (6.0, 14.0),
            depths: (8.0, 14.0),
            setbacks: (1.5, rng.gen_range(4.0..9.0)),
            gap_chance: rng.gen_range(0.15..0.4),
            shopfront_chance: 0.05,
            finishes: [3.0, 2.5, 0.3, 2.0, 0.0],
            back_row: rng.gen_bool(0.3),
            parked_density: rng.gen_range(0.2..0.7),
            traffic_per_100m: rng.gen_range(0.0..1.2),
            lead_car: rng.gen_bool(0.3),
            tree_spacing: rng.gen_bool(0.7).then_some((7.0, 14.0)),
            yard_trees: rng.gen_range(0.2..0.8),
            light_spacing: (25.0, 40.0),
            light_sides: rng.gen_range(1..=3),
            pole_color,
            sign_per_100m: rng.gen_range(0.5..2.0),
            clutter_per_100m: rng.gen_range(1.0..5.0),
            hedge_chance: rng.gen_range(0.2..0.6),
            fence_chance: rng.gen_range(0.1..0.4),
            cross_street_per_100m: rng.gen_range(0.1..0.6),
        },
        District::Suburban => Style {
            district,
            curb_height,
            curb_color,
            sides,
            heights: (4.0, rng.gen_range(8.0..14.0)),
            widths: (15.0, 45.0),
            depths: (15.0, 40.0),
            setbacks: (4.0, rng.gen_range(8.0..20.0)),
            gap_chance: rng.gen_range(0.15..0.35),
            shopfront_chance: 0.1,
            finishes: [1.5, 0.7, 2.5, 2.0, 0.6],
            back_row: rng.gen_bool(0.2),
            parked_density: rng.gen_range(0.1..0.5),
            traffic_per_100m: rng.gen_range(0.2..1.5),
            lead_car: rng.gen_bool(0.4),
            tree_spacing: rng.gen_bool(0.5).then_some((9.0, 20.0)),
            yard_trees: rng.gen_range(0.0..0.5),
            light_spacing: (30.0, 45.0),
            light_sides: rng.gen_range(1..=3),
            pole_color,
            sign_per_100m: rng.gen_range(0.5..3.0),
            clutter_per_100m: rng.gen_range(0.5..3.0),
            hedge_chance: rng.gen_range(0.1..0.4),
            fence_chance: rng.gen_range(0.2..0.6),
            cross_street_per_100m: rng.gen_range(0.1..0.4),
        },
    }
}
