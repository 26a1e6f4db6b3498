//! What a surface looks like where a ray meets it: albedo and a gloss factor (the share of sky
//! it mirrors), from procedural textures evaluated at the world-space hit point. Textures are
//! fixed to the world, so their grain shrinks with distance (a texture-gradient cue), and no
//! colour depends on distance from the camera.

use crate::facade::Facade;
use crate::math::{v3, Vec3};
use crate::noise::{fbm2, fbm3, hash2, unit, value2, value3};
use crate::road::detail;
use crate::shapes::Shape;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Surface {
    pub albedo: Vec3,
    /// Fraction of the mirrored sky added on top of the diffuse light (glass, car paint).
    pub gloss: f32,
}

impl Surface {
    pub fn matte(albedo: Vec3) -> Surface {
        Surface { albedo, gloss: 0.0 }
    }
}

/// The ground beside a sidewalk, up to the buildings.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum LotGround {
    Grass,
    Gravel,
    Paving,
    Dirt,
}

/// Sidewalk slabs from the curb out to `|x| = curb_x + width`, then the lot ground.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pavement {
    pub curb_x: f32,
    pub width: f32,
    pub slab: f32,
    pub color: Vec3,
    pub lot: LotGround,
    pub lot_color: Vec3,
    pub seed: u32,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Material {
    /// A flat colour with blotches of relative amplitude `grain`.
    Plain {
        color: Vec3,
        grain: f32,
        seed: u32,
    },
    Facade(Facade),
    Pavement(Pavement),
    /// A car body; `facing` is +1 for a car pointing along +z, -1 along -z (where its lights go).
    CarBody {
        color: Vec3,
        facing: f32,
        seed: u32,
    },
    Glass {
        tint: Vec3,
    },
    Tyre,
    Bark {
        color: Vec3,
        seed: u32,
    },
    Foliage {
        color: Vec3,
        seed: u32,
    },
    Metal {
        color: Vec3,
    },
    /// A sign plate facing -z: `face` with a `border`, plain metal behind.
    Sign {
        face: Vec3,
        border: Vec3,
    },
}

impl Material {
    /// The surface at world point `p` with outward normal `n` on `shape`.
    pub fn surface(&self, shape: &Shape, p: Vec3, n: Vec3, footprint: f32) -> Surface {
        match *self {
            Material::Plain { color, grain, seed } => {
                let (a, b) = face_coords(p, n);
                Surface::matte(
                    color * (1.0 - grain + 2.0 * grain * fbm2(a * 0.7, b * 0.7, 3, seed)),
                )
            }
            Material::Facade(f) => f.surface(p, n, footprint),
            Material::Pavement(pv) => pavement(&pv, p, n, footprint),
            Material::CarBody { color, facing, seed } => car_body(shape, color, facing, seed, p, n),
            Material::Glass { tint } => Surface { albedo: tint, gloss: 0.45 },
            Material::Tyre => tyre(shape, p, n),
            Material::Bark { color, seed } => {
                let streak = value2(p.x * 13.0 + p.z * 13.0, p.y * 1.5, seed);
                Surface::matte(color * (0.7 + 0.5 * streak))
            }
            Material::Foliage { color, seed } => {
                let leaves = (value3(p.x * 7.0, p.y * 7.0, p.z * 7.0, seed) - 0.5)
                    * detail(0.15, footprint)
                    + 0.5;
                let clumps = fbm3(p.x * 0.9, p.y * 0.9, p.z * 0.9, 3, seed ^ 0x77);
                let shade = 0.45 + 0.5 * clumps + 0.35 * leaves;
                Surface::matte(v3(
                    color.x * shade,
                    color.y * (shade + 0.1 * leaves),
                    color.z * shade,
                ))
            }
            Material::Metal { color } => Surface { albedo: color, gloss: 0.08 },
            Material::Sign { face, border } => sign(shape, face, border, p, n),
        }
    }
}

/// Two coordinates in the plane of an axis-aligned face.
fn face_coords(p: Vec3, n: Vec3) -> (f32, f32) {
    if n.y.abs() > 0.5 {
        (p.x, p.z)
    } else if n.x.abs() > n.z.abs() {
        (p.z, p.y)
    } else {
        (p.x, p.y)
    }
}

fn pavement(pv: &Pavement, p: Vec3, n: Vec3, footprint: f32) -> Surface {
    if n.y < 0.5 {
        // The faces of the raised ground where it ends at a cross street: concrete.
        return Surface::matte(pv.color * (0.8 + 0.2 * value2(p.x * 3.0, p.y * 3.0, pv.seed)));
    }
    let across = p.x.abs() - pv.curb_x;
    let stain = 0.8 + 0.35 * fbm2(p.x * 0.4, p.z * 0.4, 3, pv.seed);
    if across < pv.width {
        let (a, b) = (across / pv.slab, p.z / pv.slab);
        let (fa, fb) = (a - a.floor(), b - b.floor());
        let joint = fa.min(1.0 - fa).min(fb.min(1.0 - fb)) * pv.slab < 0.012 && footprint < 0.03;
        let tone = 0.88 + 0.24 * unit(hash2(a.floor() as i32, b.floor() as i32, pv.seed));
        let grit = 1.0
            + 0.16 * (value2(p.x * 20.0, p.z * 20.0, pv.seed ^ 9) - 0.5) * detail(0.05, footprint);
        let c = if joint { pv.color * 0.6 } else { pv.color * (tone * grit) };
        return Surface::matte(c * stain);
    }
    let fine = (value2(p.x * 11.0, p.z * 11.0, pv.seed ^ 3) - 0.5) * detail(0.09, footprint) + 0.5;
    let c = match pv.lot {
        LotGround::Grass => {
            let patch = fbm2(p.x * 0.25, p.z * 0.25, 3, pv.seed ^ 5);
            pv.lot_color.lerp(v3(0.2, 0.17, 0.08), 0.4 * patch) * (0.75 + 0.5 * fine)
        }
        LotGround::Gravel => {
            pv.lot_color
                * (1.0
                    + 0.6
                        * (value2(p.x * 30.0, p.z * 30.0, pv.seed ^ 4) - 0.5)
                        * detail(0.03, footprint))
        }
        LotGround::Paving => {
            let (a, b) = (p.x / 0.3, p.z / 0.3);
            let joint = (a - a.floor()).min(b - b.floor()) < 0.06;
            pv.lot_color
                * if joint {
                    0.65
                } else {
                    0.85 + 0.3 * unit(hash2(a.floor() as i32, b.floor() as i32, pv.seed))
                }
        }
        LotGround::Dirt => {
            pv.lot_color * (0.7 + 0.3 * fine + 0.3 * fbm2(p.x * 0.6, p.z * 0.6, 2, pv.seed))
        }
    };
    Surface::matte(c * stain)
}

fn car_body(shape: &Shape, color: Vec3, facing: f32, seed: u32, p: Vec3, n: Vec3) -> Surface {
    let paint =
        Surface { albedo: color * (0.92 + 0.08 * value2(p.x * 2.0, p.z * 2.0, seed)), gloss: 0.12 };
    let Shape::Box { min, max } = *shape else { return paint };
    if n.z.abs() < 0.5 {
        return paint;
    }
    // Front and rear faces: lights near the corners, a plate or grille in the middle.
    let front = n.z * facing > 0.0;
    let (w, h) = (max.x - min.x, max.y - min.y);
    let (a, b) = ((p.x - min.x) / w, (p.y - min.y) / h);
    let lamp = !(0.22..=0.78).contains(&a) && (0.5..0.85).contains(&b) && (0.03..0.97).contains(&a);
    if lamp {
        let c = if front { v3(0.85, 0.85, 0.8) } else { v3(0.6, 0.04, 0.03) };
        return Surface { albedo: c, gloss: 0.3 };
    }
    if (0.38..0.62).contains(&a) && (0.2..0.45).contains(&b) {
        return Surface::matte(if front { v3(0.05, 0.05, 0.05) } else { v3(0.8, 0.8, 0.75) });
    }
    paint
}

fn tyre(shape: &Shape, p: Vec3, n: Vec3) -> Surface {
    let rubber = Surface::matte(v3(0.035, 0.035, 0.04));
    let Shape::CylinderX { centre, radius, .. } = *shape else { return rubber };
    if n.x.abs() < 0.5 {
        return rubber;
    }
    // The side of the wheel: a metal rim inside the tyre.
    let r = ((p.y - centre.y).powi(2) + (p.z - centre.z).powi(2)).sqrt() / radius;
    if r < 0.62 {
        let spokes = ((p.z - centre.z).atan2(p.y - centre.y) * 5.0).sin() > 0.3 || r < 0.2;
        Surface {
            albedo: if spokes { v3(0.45, 0.45, 0.47) } else { v3(0.08, 0.08, 0.09) },
            gloss: 0.1,
        }
    } else {
        rubber
    }
}

fn sign(shape: &Shape, face: Vec3, border: Vec3, p: Vec3, n: Vec3) -> Surface {
    let metal = Surface { albedo: v3(0.4, 0.4, 0.42), gloss: 0.05 };
    let Shape::Box { min, max } = *shape else { return metal };
    if n.z > -0.5 {
        return metal;
    }
    let (a, b) = ((p.x - min.x) / (max.x - min.x), (p.y - min.y) / (max.y - min.y));
    let edge = a.min(1.0 - a).min(b.min(1.0 - b));
    Surface { albedo: if edge < 0.12 { border } else { face }, gloss: 0.1 }
}
