//! Street furniture and vegetation: street lights, signs, trees, hedges, fences, bins,
//! bollards, planters and utility boxes.

use rand::Rng;

use crate::materials::Material;
use crate::math::{v3, Vec3};
use crate::scene::{Kind, Primitive};
use crate::shapes::Shape;
use crate::street::palette::{self, pick, vary};
use crate::street::{at_height, exponential, Plan, Strip, CURB_WIDTH};

fn push(out: &mut Vec<Primitive>, shape: Shape, material: Material, kind: Kind) {
    out.push(Primitive { shape, material, kind });
}

fn metal(color: Vec3) -> Material {
    Material::Metal { color }
}

/// Poles with an arm over the road and a lamp head, on the sides the style asks for.
pub fn lights<R: Rng>(
    plan: &Plan,
    side: usize,
    rng: &mut R,
    strip: &mut Strip,
    out: &mut Vec<Primitive>,
) {
    let st = plan.style;
    if st.light_sides & (1 << side) == 0 {
        return;
    }
    let s = Plan::sign(side);
    let x = s * (plan.curb(side) + CURB_WIDTH + 0.35);
    let height = rng.gen_range(6.5..9.5);
    let arm = rng.gen_range(1.0..2.5);
    let colour = plan.style.pole_color;
    let mut z = plan.span.0 + rng.gen_range(0.0..st.light_spacing.1);
    while z < plan.span.1 {
        if !plan.crosses(z, z, 3.0) && strip.take(z, 1.5) {
            let base = v3(x, 0.0, z);
            push(out, Shape::CylinderY { base, radius: 0.1, height }, metal(colour), Kind::Pole);
            let (a, b) = (x, x - s * arm);
            push(
                out,
                Shape::Box {
                    min: v3(a.min(b), height - 0.12, z - 0.05),
                    max: v3(a.max(b), height, z + 0.05),
                },
                metal(colour),
                Kind::Pole,
            );
            let (c, d) = (b, b - s * 0.6);
            push(
                out,
                Shape::Box {
                    min: v3(c.min(d), height - 0.28, z - 0.16),
                    max: v3(c.max(d), height - 0.06, z + 0.16),
                },
                metal(v3(0.6, 0.6, 0.58)),
                Kind::Pole,
            );
        }
        z += rng.gen_range(st.light_spacing.0..st.light_spacing.1);
    }
}

/// Trees in the sidewalk (or just behind it when it is narrow).
pub fn street_trees<R: Rng>(
    plan: &Plan,
    side: usize,
    rng: &mut R,
    strip: &mut Strip,
    out: &mut Vec<Primitive>,
) {
    let Some((lo, hi)) = plan.style.tree_spacing else { return };
    let s = Plan::sign(side);
    let sidewalk = plan.style.sides[side].sidewalk;
    let curb = plan.curb(side);
    let offset = if sidewalk > 2.2 {
        CURB_WIDTH + sidewalk * rng.gen_range(0.4..0.6)
    } else {
        CURB_WIDTH + sidewalk + 0.8
    };
    let mut z = plan.span.0 + rng.gen_range(0.0..hi);
    while z < plan.span.1 {
        if !plan.crosses(z, z, 4.0) && strip.take(z, 2.0) {
            // Crowns may overhang the road, but not reach the driving lanes.
            let scale = rng.gen_range(0.8..1.3_f32).min((offset + 0.6) / 2.4);
            tree(rng, v3(s * (curb + offset), 0.0, z), scale, out);
        }
        z += rng.gen_range(lo..hi);
    }
}

/// A tree at `base`: a trunk and one to three ellipsoid crowns (or a stacked conifer).
pub fn tree<R: Rng>(rng: &mut R, base: Vec3, scale: f32, out: &mut Vec<Primitive>) {
    let bark = Material::Bark { color: vary(rng, v3(0.18, 0.13, 0.09), 0.2), seed: rng.gen() };
    let leaves = Material::Foliage {
        color: palette::pick_varied(rng, &palette::FOLIAGE, 0.15),
        seed: rng.gen(),
    };
    let trunk = rng.gen_range(1.8..3.4) * scale;
    let radius = rng.gen_range(0.1..0.2) * scale;
    push(out, Shape::CylinderY { base, radius, height: trunk + 0.5 }, bark, Kind::Vegetation);
    if rng.gen_bool(0.2) {
        let mut y = trunk * 0.6;
        let mut r = rng.gen_range(1.2..1.8) * scale;
        for _ in 0..3 {
            let ry = r * 1.3;
            push(
                out,
                Shape::Ellipsoid { centre: at_height(base, y + ry), radii: v3(r, ry, r) },
                leaves,
                Kind::Vegetation,
            );
            y += ry * 1.1;
            r *= 0.7;
        }
        return;
    }
    let rx = rng.gen_range(1.3..2.4) * scale;
    let ry = rng.gen_range(1.3..2.4) * scale;
    let centre = at_height(base, trunk + ry * 0.75);
    push(
        out,
        Shape::Ellipsoid { centre, radii: v3(rx, ry, rx * rng.gen_range(0.8..1.2)) },
        leaves,
        Kind::Vegetation,
    );
    for _ in 0..rng.gen_range(0..3) {
        let off = v3(
            rng.gen_range(-0.6..0.6) * rx,
            rng.gen_range(0.0..0.6) * ry,
            rng.gen_range(-0.6..0.6) * rx,
        );
        let r = rng.gen_range(0.5..0.8);
        push(
            out,
            Shape::Ellipsoid { centre: centre + off, radii: v3(rx * r, ry * r, rx * r) },
            leaves,
            Kind::Vegetation,
        );
    }
}

/// Signs on short poles near the curb, facing the approaching traffic.
pub fn signs<R: Rng>(plan: &Plan, rng: &mut R, strips: &mut [Strip; 2], out: &mut Vec<Primitive>) {
    let rate = plan.style.sign_per_100m / 100.0;
    let mut z = plan.span.0 + exponential(rng, rate);
    while z < plan.span.1 {
        let side = usize::from(rng.gen_bool(0.7));
        let s = Plan::sign(side);
        if !plan.crosses(z, z, 1.0) && strips[side].take(z, 1.0) {
            let x = s * (plan.curb(side) + CURB_WIDTH + 0.3);
            let h = rng.gen_range(2.1..2.7);
            push(
                out,
                Shape::CylinderY { base: v3(x, 0.0, z), radius: 0.035, height: h },
                metal(v3(0.45, 0.45, 0.46)),
                Kind::Pole,
            );
            let (w, ph) = if rng.gen_bool(0.7) { (0.6, 0.6) } else { (0.9, 0.5) };
            let (face, border) = pick_sign(rng);
            push(
                out,
                Shape::Box {
                    min: v3(x - w * 0.5, h - ph, z - 0.05),
                    max: v3(x + w * 0.5, h, z - 0.02),
                },
                Material::Sign { face, border },
                Kind::Pole,
            );
        }
        z += exponential(rng, rate);
    }
}

fn pick_sign<R: Rng>(rng: &mut R) -> (Vec3, Vec3) {
    let white = v3(0.8, 0.8, 0.78);
    match rng.gen_range(0..5) {
        0 => (white, v3(0.6, 0.03, 0.03)),
        1 => (v3(0.04, 0.12, 0.5), white),
        2 => (v3(0.75, 0.6, 0.05), v3(0.03, 0.03, 0.03)),
        3 => (v3(0.05, 0.3, 0.12), white),
        _ => (v3(0.6, 0.03, 0.03), white),
    }
}

/// Bins, bollards, planters and utility boxes along the sidewalks.
pub fn clutter<R: Rng>(
    plan: &Plan,
    rng: &mut R,
    strips: &mut [Strip; 2],
    out: &mut Vec<Primitive>,
) {
    let rate = plan.style.clutter_per_100m / 100.0;
    let mut z = plan.span.0 + exponential(rng, rate);
    while z < plan.span.1 {
        let side = usize::from(rng.gen_bool(0.5));
        let s = Plan::sign(side);
        let near_curb = plan.curb(side) + CURB_WIDTH + rng.gen_range(0.3..0.7);
        let by_wall = plan.frontage(side) - rng.gen_range(0.5..1.0);
        if plan.crosses(z, z, 2.0) || !strips[side].take(z, 1.0) {
            z += exponential(rng, rate);
            continue;
        }
        let x = s * if rng.gen_bool(0.6) { near_curb } else { by_wall.max(near_curb) };
        match rng.gen_range(0..5) {
            0 => {
                let c = pick(
                    rng,
                    &[
                        v3(0.05, 0.2, 0.08),
                        v3(0.2, 0.2, 0.2),
                        v3(0.05, 0.1, 0.35),
                        v3(0.45, 0.3, 0.05),
                    ],
                );
                push(
                    out,
                    Shape::Box {
                        min: v3(x - 0.3, 0.0, z - 0.35),
                        max: v3(x + 0.3, 1.05, z + 0.35),
                    },
                    Material::Plain { color: c, grain: 0.1, seed: rng.gen() },
                    Kind::Clutter,
                );
            }
            1 => {
                let c = pick(rng, &[v3(0.1, 0.1, 0.1), v3(0.3, 0.3, 0.3), v3(0.05, 0.15, 0.08)]);
                push(
                    out,
                    Shape::CylinderY { base: v3(x, 0.0, z), radius: 0.28, height: 0.9 },
                    metal(c),
                    Kind::Clutter,
                );
            }
            2 => {
                let x = s * (plan.curb(side) + CURB_WIDTH + 0.3);
                for k in 0..rng.gen_range(3..6) {
                    let base = v3(x, 0.0, z + k as f32 * 1.5);
                    push(
                        out,
                        Shape::CylinderY { base, radius: 0.07, height: 0.9 },
                        metal(plan.style.pole_color),
                        Kind::Clutter,
                    );
                }
            }
            3 => {
                let stone = Material::Plain {
                    color: vary(rng, v3(0.45, 0.44, 0.42), 0.1),
                    grain: 0.2,
                    seed: rng.gen(),
                };
                push(
                    out,
                    Shape::Box { min: v3(x - 0.5, 0.0, z - 0.6), max: v3(x + 0.5, 0.55, z + 0.6) },
                    stone,
                    Kind::Clutter,
                );
                let leaves =
                    Material::Foliage { color: pick(rng, &palette::FOLIAGE), seed: rng.gen() };
                push(
                    out,
                    Shape::Ellipsoid { centre: v3(x, 0.75, z), radii: v3(0.5, 0.4, 0.6) },
                    leaves,
                    Kind::Vegetation,
                );
            }
            _ => {
                let c = vary(rng, v3(0.4, 0.42, 0.4), 0.15);
                push(
                    out,
                    Shape::Box { min: v3(x - 0.25, 0.0, z - 0.4), max: v3(x + 0.25, 1.3, z + 0.4) },
                    metal(c),
                    Kind::Clutter,
                );
            }
        }
        z += exponential(rng, rate);
    }
}

/// A hedge along the front of a lot, `from` metres from the axis on side `s`.
pub fn hedge<R: Rng>(rng: &mut R, s: f32, from: f32, z0: f32, z1: f32, out: &mut Vec<Primitive>) {
    let depth = rng.gen_range(0.5..1.0);
    let height = rng.gen_range(0.6..1.6);
    let (a, b) = (s * from, s * (from + depth));
    let leaves = Material::Foliage {
        color: palette::pick_varied(rng, &palette::FOLIAGE, 0.15),
        seed: rng.gen(),
    };
    push(
        out,
        Shape::Box { min: v3(a.min(b), 0.0, z0), max: v3(a.max(b), height, z1) },
        leaves,
        Kind::Vegetation,
    );
}

/// A post-and-rail fence along z at `x`.
pub fn fence<R: Rng>(rng: &mut R, x: f32, z0: f32, z1: f32, out: &mut Vec<Primitive>) {
    let height = rng.gen_range(0.8..1.5);
    let colour =
        pick(rng, &[v3(0.7, 0.7, 0.68), v3(0.3, 0.2, 0.12), v3(0.1, 0.1, 0.1), v3(0.4, 0.4, 0.4)]);
    let paint = Material::Plain { color: colour, grain: 0.15, seed: rng.gen() };
    let posts = ((z1 - z0) / 2.0).ceil().max(1.0) as i32;
    for k in 0..=posts {
        let z = z0 + (z1 - z0) * k as f32 / posts as f32;
        push(
            out,
            Shape::Box { min: v3(x - 0.05, 0.0, z - 0.05), max: v3(x + 0.05, height, z + 0.05) },
            paint,
            Kind::Clutter,
        );
    }
    for y in [height * 0.45, height - 0.12] {
        push(
            out,
            Shape::Box { min: v3(x - 0.03, y, z0), max: v3(x + 0.03, y + 0.1, z1) },
            paint,
            Kind::Clutter,
        );
    }
}
