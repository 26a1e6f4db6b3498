//! Colour palettes (linear albedo) for walls, trim, glass, cars, signs and vegetation.

use rand::Rng;

use crate::facade::WallFinish;
use crate::math::{v3, Vec3};

pub const BRICK: [Vec3; 6] = [
    v3(0.33, 0.11, 0.06),
    v3(0.42, 0.18, 0.09),
    v3(0.28, 0.14, 0.09),
    v3(0.48, 0.28, 0.17),
    v3(0.22, 0.09, 0.06),
    v3(0.55, 0.42, 0.3),
];

pub const PLASTER: [Vec3; 10] = [
    v3(0.68, 0.6, 0.44),
    v3(0.74, 0.73, 0.68),
    v3(0.72, 0.57, 0.28),
    v3(0.66, 0.42, 0.36),
    v3(0.42, 0.52, 0.58),
    v3(0.56, 0.37, 0.14),
    v3(0.44, 0.44, 0.43),
    v3(0.48, 0.57, 0.42),
    v3(0.62, 0.5, 0.42),
    v3(0.3, 0.27, 0.24),
];

pub const CONCRETE: [Vec3; 4] =
    [v3(0.38, 0.38, 0.36), v3(0.52, 0.5, 0.47), v3(0.27, 0.27, 0.28), v3(0.45, 0.41, 0.36)];

pub const SIDING: [Vec3; 5] = [
    v3(0.7, 0.7, 0.68),
    v3(0.35, 0.45, 0.55),
    v3(0.5, 0.5, 0.48),
    v3(0.4, 0.5, 0.38),
    v3(0.6, 0.55, 0.4),
];

pub const CURTAIN: [Vec3; 4] =
    [v3(0.05, 0.1, 0.14), v3(0.06, 0.12, 0.09), v3(0.12, 0.09, 0.06), v3(0.08, 0.08, 0.09)];

pub const TRIM: [Vec3; 6] = [
    v3(0.75, 0.74, 0.7),
    v3(0.1, 0.1, 0.1),
    v3(0.3, 0.2, 0.12),
    v3(0.5, 0.5, 0.5),
    v3(0.2, 0.25, 0.2),
    v3(0.6, 0.55, 0.45),
];

pub const GLASS: [Vec3; 4] =
    [v3(0.03, 0.04, 0.05), v3(0.05, 0.06, 0.07), v3(0.02, 0.03, 0.03), v3(0.07, 0.07, 0.06)];

/// Car colours, with the common greys and white drawn more often.
pub const CARS: [Vec3; 14] = [
    v3(0.75, 0.75, 0.74),
    v3(0.78, 0.78, 0.76),
    v3(0.45, 0.46, 0.47),
    v3(0.5, 0.5, 0.5),
    v3(0.2, 0.2, 0.21),
    v3(0.03, 0.03, 0.035),
    v3(0.04, 0.04, 0.05),
    v3(0.45, 0.03, 0.03),
    v3(0.04, 0.08, 0.3),
    v3(0.03, 0.05, 0.12),
    v3(0.05, 0.18, 0.08),
    v3(0.65, 0.5, 0.04),
    v3(0.5, 0.42, 0.3),
    v3(0.3, 0.15, 0.07),
];

pub const FOLIAGE: [Vec3; 5] = [
    v3(0.08, 0.2, 0.05),
    v3(0.12, 0.25, 0.06),
    v3(0.06, 0.15, 0.05),
    v3(0.18, 0.24, 0.07),
    v3(0.2, 0.16, 0.05),
];

pub fn pick<R: Rng>(rng: &mut R, from: &[Vec3]) -> Vec3 {
    from[rng.gen_range(0..from.len())]
}

/// A colour from `from`, varied by up to `amount` per channel.
pub fn pick_varied<R: Rng>(rng: &mut R, from: &[Vec3], amount: f32) -> Vec3 {
    let c = pick(rng, from);
    vary(rng, c, amount)
}

/// A colour varied by up to `amount` per channel (relative), so no two buildings match.
pub fn vary<R: Rng>(rng: &mut R, c: Vec3, amount: f32) -> Vec3 {
    let mut f = || 1.0 + rng.gen_range(-amount..=amount);
    v3(c.x * f(), c.y * f(), c.z * f())
}

/// A wall finish and its colour; `weights` favour finishes (plaster, brick, panels, siding, curtain).
pub fn wall<R: Rng>(rng: &mut R, weights: [f32; 5]) -> (WallFinish, Vec3) {
    let total: f32 = weights.iter().sum();
    let mut x = rng.gen_range(0.0..total);
    let mut k = 0;
    while k < 4 && x >= weights[k] {
        x -= weights[k];
        k += 1;
    }
    let (finish, from): (WallFinish, &[Vec3]) = match k {
        0 => (WallFinish::Plaster, &PLASTER),
        1 => (WallFinish::Brick, &BRICK),
        2 => (WallFinish::Panels, &CONCRETE),
        3 => (WallFinish::Siding, &SIDING),
        _ => (WallFinish::CurtainWall, &CURTAIN),
    };
    (finish, pick_varied(rng, from, 0.12))
}
