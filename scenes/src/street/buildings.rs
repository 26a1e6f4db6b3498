//! Buildings along one side: a row of boxes with facades, varied widths, heights and setbacks,
//! gaps between some, roof storeys and shop awnings, front-yard hedges, fences and trees, and
//! an optional taller row behind.

use rand::Rng;

use crate::facade::{Facade, WallFinish};
use crate::materials::Material;
use crate::math::{v3, Vec3};
use crate::scene::{Kind, Primitive};
use crate::shapes::Shape;
use crate::street::palette::{self, pick};
use crate::street::style::District;
use crate::street::{props, Plan};

pub fn side<R: Rng>(plan: &Plan, side: usize, rng: &mut R, out: &mut Vec<Primitive>) {
    let st = plan.style;
    let s = Plan::sign(side);
    let front = plan.frontage(side);
    for (z0, z1) in plan.segments() {
        let mut z = z0 + rng.gen_range(0.0..3.0);
        while z < z1 - 4.0 {
            if rng.gen_bool(st.gap_chance as f64) {
                let gap = rng.gen_range(3.0..14.0);
                if rng.gen_bool(0.4) {
                    let base = v3(s * (front + rng.gen_range(1.5..6.0)), 0.0, z + gap * 0.5);
                    let scale = rng.gen_range(0.8..1.3);
                    props::tree(rng, base, scale, out);
                }
                z += gap;
                continue;
            }
            let width = rng.gen_range(st.widths.0..st.widths.1).min(z1 - z - 0.5);
            if width < 4.0 {
                break;
            }
            let setback = rng.gen_range(st.setbacks.0..=st.setbacks.1);
            let depth = rng.gen_range(st.depths.0..st.depths.1);
            let height = building_height(rng, st.heights, st.district);
            let near = front + setback;
            let (min, max) = slab_x(s, near, near + depth, z, z + width, height);
            let facade = facade(rng, plan, min, max);
            out.push(Primitive {
                shape: Shape::Box { min, max },
                material: Material::Facade(facade),
                kind: Kind::Building,
            });
            extras(plan, side, rng, (near, depth, z, width, height), facade, out);
            z += width
                + match st.district {
                    District::Urban => {
                        if rng.gen_bool(0.7) {
                            0.0
                        } else {
                            rng.gen_range(0.2..1.5)
                        }
                    }
                    _ => rng.gen_range(0.5..4.0),
                };
        }
        if st.back_row {
            back_row(plan, side, rng, (z0, z1), out);
        }
    }
}

/// Heights skewed towards the low end, with the occasional tower.
fn building_height<R: Rng>(rng: &mut R, range: (f32, f32), district: District) -> f32 {
    let u: f32 = rng.gen();
    let h = range.0 + (range.1 - range.0) * u * u;
    if district == District::Urban && rng.gen_bool(0.06) {
        h * rng.gen_range(1.5..2.5)
    } else {
        h
    }
}

/// The box between distances `a` and `b` from the axis on side `s`, from z0 to z1, `height` tall.
fn slab_x(s: f32, a: f32, b: f32, z0: f32, z1: f32, height: f32) -> (Vec3, Vec3) {
    (v3((s * a).min(s * b), 0.0, z0), v3((s * a).max(s * b), height, z1))
}

fn facade<R: Rng>(rng: &mut R, plan: &Plan, min: Vec3, max: Vec3) -> Facade {
    let st = plan.style;
    let (finish, wall) = palette::wall(rng, st.finishes);
    let floor_height = rng.gen_range(2.8..3.6);
    let curtain = finish == WallFinish::CurtainWall;
    let shopfront = rng.gen_bool(st.shopfront_chance as f64) && max.y > 6.0;
    Facade {
        wall,
        trim: palette::pick_varied(rng, &palette::TRIM, 0.1),
        glass: if curtain { wall } else { pick(rng, &palette::GLASS) },
        finish,
        min,
        max,
        floor_height,
        ground_floor: floor_height
            * if shopfront { rng.gen_range(1.2..1.5) } else { rng.gen_range(0.9..1.2) },
        bay: if curtain { rng.gen_range(1.2..2.0) } else { rng.gen_range(1.8..3.8) },
        window: if curtain {
            (1.0, 1.0)
        } else {
            (rng.gen_range(0.3..0.7), rng.gen_range(0.38..0.65))
        },
        shopfront,
        bands: rng.gen_bool(0.4),
        seed: rng.gen(),
    }
}

/// Roof storeys, awnings and front-yard details of one building.
fn extras<R: Rng>(
    plan: &Plan,
    side: usize,
    rng: &mut R,
    (near, depth, z, width, height): (f32, f32, f32, f32, f32),
    facade: Facade,
    out: &mut Vec<Primitive>,
) {
    let st = plan.style;
    let s = Plan::sign(side);
    if rng.gen_bool(0.3) && width > 8.0 {
        // A set-back top storey or a pitched-roof stand-in (two narrowing steps).
        let steps = if st.district == District::Residential { 2 } else { 1 };
        let roof = palette::pick_varied(
            rng,
            &[v3(0.25, 0.1, 0.07), v3(0.15, 0.15, 0.16), facade.wall * 0.8],
            0.1,
        );
        let mut inset = rng.gen_range(1.0..3.0_f32).min(depth * 0.3);
        let mut y = height;
        for _ in 0..steps {
            let h = if steps == 2 { rng.gen_range(0.8..1.4) } else { rng.gen_range(2.5..3.5) };
            let (min, max) = slab_x(
                s,
                near + inset,
                near + depth - inset,
                z + inset.min(width * 0.2),
                z + width - inset.min(width * 0.2),
                y + h,
            );
            let min = v3(min.x, y, min.z);
            out.push(Primitive {
                shape: Shape::Box { min, max },
                material: Material::Plain { color: roof, grain: 0.2, seed: rng.gen() },
                kind: Kind::Building,
            });
            y += h;
            inset += depth * 0.15;
        }
    }
    if facade.shopfront && rng.gen_bool(0.4) {
        let y0 = facade.ground_floor - 0.8;
        let (min, max) =
            slab_x(s, near - rng.gen_range(0.8..1.6), near, z + 0.5, z + width - 0.5, y0 + 0.25);
        let colour = pick(
            rng,
            &[v3(0.5, 0.08, 0.05), v3(0.08, 0.25, 0.1), v3(0.1, 0.1, 0.3), v3(0.6, 0.55, 0.45)],
        );
        out.push(Primitive {
            shape: Shape::Box { min: v3(min.x, y0, min.z), max },
            material: Material::Plain { color: colour, grain: 0.1, seed: rng.gen() },
            kind: Kind::Building,
        });
    }
    let front = plan.frontage(side);
    let yard = near - front;
    if yard > 1.5 {
        if rng.gen_bool(st.hedge_chance as f64) {
            props::hedge(rng, s, front + 0.2, z + 0.3, z + width - 0.3, out);
        } else if rng.gen_bool(st.fence_chance as f64) {
            props::fence(rng, s * (front + 0.15), z, z + width, out);
        }
        if yard > 3.0 && rng.gen_bool(st.yard_trees as f64) {
            let base = v3(
                s * (front + yard * rng.gen_range(0.4..0.6)),
                0.0,
                z + rng.gen_range(1.0..width - 1.0),
            );
            let scale = rng.gen_range(0.7..1.2_f32).min(yard / 4.0).max(0.5);
            props::tree(rng, base, scale, out);
        }
    }
}

/// Taller buildings 25-45 m behind the street front, seen above and between the front row.
fn back_row<R: Rng>(
    plan: &Plan,
    side: usize,
    rng: &mut R,
    (z0, z1): (f32, f32),
    out: &mut Vec<Primitive>,
) {
    let st = plan.style;
    let s = Plan::sign(side);
    let mut z = z0 - rng.gen_range(0.0..10.0);
    while z < z1 {
        let width = rng.gen_range(15.0..40.0_f32).min(z1 - z);
        if width < 5.0 {
            break;
        }
        let near = plan.frontage(side) + st.setbacks.1 + st.depths.1 + rng.gen_range(5.0..20.0);
        let height = rng.gen_range(st.heights.1 * 0.8..st.heights.1 * 1.8);
        let (min, max) = slab_x(s, near, near + rng.gen_range(15.0..30.0), z, z + width, height);
        let facade = facade(rng, plan, min, max);
        out.push(Primitive {
            shape: Shape::Box { min, max },
            material: Material::Facade(Facade { shopfront: false, ..facade }),
            kind: Kind::Building,
        });
        z += width + rng.gen_range(2.0..15.0);
    }
}
