//! Curbs and the raised ground beside the road: sidewalk slabs, then the lots up to and under
//! the buildings, one box per side and stretch between cross streets.

use rand::Rng;

use crate::materials::{Material, Pavement};
use crate::math::v3;
use crate::scene::{Kind, Primitive};
use crate::shapes::Shape;
use crate::street::{Plan, CURB_WIDTH};

/// How far the raised ground reaches from the curb (beyond the farthest buildings).
const GROUND_REACH: f32 = 160.0;

pub fn sidewalks<R: Rng>(plan: &Plan, rng: &mut R, out: &mut Vec<Primitive>) {
    let h = plan.style.curb_height;
    for side in 0..2 {
        let s = Plan::sign(side);
        let curb = plan.curb(side);
        let st = plan.style.sides[side];
        let pavement = Pavement {
            curb_x: curb + CURB_WIDTH,
            width: st.sidewalk,
            slab: st.slab,
            color: st.paving,
            lot: st.lot,
            lot_color: st.lot_color,
            seed: rng.gen(),
        };
        let curb_seed = rng.gen();
        for (z0, z1) in plan.segments() {
            let span_x = |a: f32, b: f32| (s * a).min(s * b)..(s * a).max(s * b);
            let cx = span_x(curb, curb + CURB_WIDTH);
            out.push(Primitive {
                shape: Shape::Box { min: v3(cx.start, 0.0, z0), max: v3(cx.end, h, z1) },
                material: Material::Plain {
                    color: plan.style.curb_color,
                    grain: 0.15,
                    seed: curb_seed,
                },
                kind: Kind::Sidewalk,
            });
            let gx = span_x(curb + CURB_WIDTH, curb + GROUND_REACH);
            out.push(Primitive {
                shape: Shape::Box { min: v3(gx.start, 0.0, z0), max: v3(gx.end, h, z1) },
                material: Material::Pavement(pavement),
                kind: Kind::Sidewalk,
            });
        }
    }
}
