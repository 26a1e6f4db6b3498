//! Cars, vans and trucks from a few boxes and wheel cylinders: parked along the curbs and
//! moving in the lanes (oncoming, same direction, a lead car ahead of the recording car).

use rand::Rng;

use crate::materials::Material;
use crate::math::v3;
use crate::scene::{Kind, Primitive};
use crate::shapes::Shape;
use crate::street::palette::{self, pick};
use crate::street::{exponential, Mover, Plan};

/// A vehicle centred at `(x, z)` on the road, pointing along `facing` (+1 or -1 in z);
/// returns its parts and its length.
pub fn vehicle<R: Rng>(rng: &mut R, x: f32, z: f32, facing: f32) -> (Vec<Primitive>, f32) {
    let paint = palette::pick_varied(rng, &palette::CARS, 0.05);
    let seed = rng.gen();
    let body = Material::CarBody { color: paint, facing, seed };
    let glass = Material::Glass {
        tint: pick(rng, &[v3(0.02, 0.025, 0.03), v3(0.04, 0.05, 0.05), v3(0.01, 0.01, 0.015)]),
    };
    let kind = rng.gen_range(0..20);
    // length, width, clearance, body height, cabin height, cabin start and end (fractions from the rear)
    let (len, wid, clear, body_h, cabin_h, c0, c1) = match kind {
        0..=10 => (
            rng.gen_range(4.0..4.9),
            rng.gen_range(1.7..1.85),
            0.3,
            rng.gen_range(0.55..0.7),
            rng.gen_range(0.45..0.55),
            0.18,
            0.68,
        ),
        11..=14 => (
            rng.gen_range(3.6..4.2),
            rng.gen_range(1.65..1.8),
            0.3,
            rng.gen_range(0.55..0.7),
            rng.gen_range(0.5..0.6),
            0.05,
            0.68,
        ),
        15..=17 => (
            rng.gen_range(4.4..4.9),
            rng.gen_range(1.8..1.95),
            0.38,
            rng.gen_range(0.7..0.85),
            rng.gen_range(0.55..0.65),
            0.05,
            0.7,
        ),
        18 => (
            rng.gen_range(4.8..5.4),
            rng.gen_range(1.9..2.0),
            0.35,
            rng.gen_range(1.4..1.7),
            rng.gen_range(0.4..0.5),
            0.75,
            0.85,
        ),
        _ => (
            rng.gen_range(6.5..9.0),
            rng.gen_range(2.3..2.5),
            0.45,
            rng.gen_range(2.2..2.8),
            0.0,
            0.0,
            0.0,
        ),
    };
    let mut parts = Vec::new();
    let (rear, front) = (z - facing * len * 0.5, z + facing * len * 0.5);
    let along = |f: f32| rear + (front - rear) * f;
    let zspan = |a: f32, b: f32| (a.min(b), a.max(b));
    let half = wid * 0.5;

    if kind == 19 {
        // A box truck: a cab at the front and a tall cargo box behind it.
        let (cz0, cz1) = zspan(along(0.78), along(1.0));
        parts.push(part(
            Shape::Box { min: v3(x - half, clear, cz0), max: v3(x + half, clear + 1.9, cz1) },
            body,
        ));
        let (gz0, gz1) = zspan(along(0.9), along(1.0));
        parts.push(part(
            Shape::Box {
                min: v3(x - half + 0.05, clear + 1.1, gz0),
                max: v3(x + half - 0.05, clear + 1.75, gz1 + 0.01),
            },
            glass,
        ));
        let cargo = Material::Plain {
            color: palette::pick_varied(
                rng,
                &[v3(0.75, 0.75, 0.73), v3(0.6, 0.6, 0.6), v3(0.4, 0.1, 0.05)],
                0.05,
            ),
            grain: 0.1,
            seed,
        };
        let (bz0, bz1) = zspan(along(0.0), along(0.76));
        parts.push(part(
            Shape::Box {
                min: v3(x - half, clear + 0.1, bz0),
                max: v3(x + half, clear + body_h + 0.6, bz1),
            },
            cargo,
        ));
    } else {
        let (bz0, bz1) = zspan(rear, front);
        parts.push(part(
            Shape::Box { min: v3(x - half, clear, bz0), max: v3(x + half, clear + body_h, bz1) },
            body,
        ));
        let (gz0, gz1) = zspan(along(c0), along(c1));
        let top = clear + body_h + cabin_h;
        parts.push(part(
            Shape::Box {
                min: v3(x - half + 0.08, clear + body_h, gz0),
                max: v3(x + half - 0.08, top - 0.05, gz1),
            },
            glass,
        ));
        parts.push(part(
            Shape::Box {
                min: v3(x - half + 0.1, top - 0.05, gz0 + 0.05),
                max: v3(x + half - 0.1, top, gz1 - 0.05),
            },
            body,
        ));
    }
    let radius = clear + 0.02 + if kind == 19 { 0.05 } else { 0.0 };
    let wheel_base = if kind == 19 { (0.12, 0.88) } else { (0.17, 0.83) };
    for f in [wheel_base.0, wheel_base.1] {
        for side in [-1.0, 1.0] {
            let centre = v3(x + side * (half - 0.1), radius, along(f));
            parts
                .push(part(Shape::CylinderX { centre, radius, half_length: 0.12 }, Material::Tyre));
        }
    }
    (parts, len)
}

fn part(shape: Shape, material: Material) -> Primitive {
    Primitive { shape, material, kind: Kind::Vehicle }
}

/// Cars parked in the parking lanes, leaving room at cross streets and zebra crossings.
pub fn parked<R: Rng>(plan: &Plan, rng: &mut R, out: &mut Vec<Primitive>) {
    let road = plan.road;
    for side in 0..2 {
        let width = if side == 0 { road.parking.0 } else { road.parking.1 };
        if width <= 0.0 {
            continue;
        }
        let s = Plan::sign(side);
        let x = s * (road.lanes_per_direction as f32 * road.lane_width + width * 0.5);
        let mut z = plan.span.0;
        while z < plan.span.1 {
            let slot = rng.gen_range(5.2..7.0);
            if !plan.crosses(z, z + slot, 6.0) && rng.gen_bool(plan.style.parked_density as f64) {
                let facing = if rng.gen_bool(0.9) { s } else { -s };
                let jitter = rng.gen_range(-0.15..0.15);
                let (parts, _) = vehicle(rng, x + jitter, z + slot * 0.5, facing);
                out.extend(parts);
            }
            z += slot;
        }
    }
}

/// Moving traffic: oncoming cars in the left lanes, cars in the other right lanes, and maybe a
/// lead car in the recording car's lane that never comes closer than 9 m.
pub fn traffic<R: Rng>(plan: &Plan, rng: &mut R) -> Vec<Mover> {
    let road = plan.road;
    let ego = plan.ego;
    let rate = plan.style.traffic_per_100m / 100.0;
    let mut movers = Vec::new();
    // Cars must cover the street over the whole sequence, including those that drive into view.
    let reach = plan.span.1 + ego.frames as f32 * 1.6;
    for k in 0..road.lanes_per_direction {
        let lane = road.lane_centre(k);
        if rate > 0.0 {
            let speed = -rng.gen_range(0.7..1.5);
            let mut z = plan.span.0 + exponential(rng, rate);
            while z < reach {
                let x = -lane + rng.gen_range(-0.2..0.2);
                let (parts, len) = vehicle(rng, x, z, -1.0);
                movers.push(Mover { parts, speed });
                z += len + 8.0 + exponential(rng, rate);
            }
        }
        if (lane - ego.lane_x).abs() > road.lane_width * 0.5 && rate > 0.0 {
            let speed = rng.gen_range(0.5..1.6);
            let mut z = plan.span.0 + exponential(rng, rate);
            while z < reach {
                let x = lane + rng.gen_range(-0.2..0.2);
                let (parts, len) = vehicle(rng, x, z, 1.0);
                movers.push(Mover { parts, speed });
                z += len + 10.0 + exponential(rng, rate);
            }
        }
    }
    if plan.style.lead_car {
        let gap = rng.gen_range(12.0..35.0);
        let frames = ego.frames.max(1) as f32;
        let slowest = ego.speed - (gap - 9.0) / frames;
        let speed = rng.gen_range(slowest.max(0.0)..=ego.speed + 0.3);
        let (mut parts, len) = vehicle(rng, ego.lane_x, 0.0, 1.0);
        // Place the rear `gap` metres ahead of the camera.
        let d = v3(0.0, 0.0, ego.start_z + gap + len * 0.5);
        for p in &mut parts {
            p.shape = p.shape.translated(d);
        }
        movers.push(Mover { parts, speed });
    }
    movers
}
