//! Building facades: a wall finish (plaster, brick, panels, siding, glass curtain wall) with a
//! grid of windows per floor, a ground floor with a door or a shop front, and trim bands.

use crate::materials::Surface;
use crate::math::{v3, Vec3};
use crate::noise::{fbm2, hash2, hash32, unit, value2};
use crate::road::detail;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WallFinish {
    Plaster,
    Brick,
    Panels,
    Siding,
    CurtainWall,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Facade {
    pub wall: Vec3,
    pub trim: Vec3,
    pub glass: Vec3,
    pub finish: WallFinish,
    /// The building box (windows are laid out from its corner and kept off its edges).
    pub min: Vec3,
    pub max: Vec3,
    pub floor_height: f32,
    pub ground_floor: f32,
    /// Window pitch along the facade.
    pub bay: f32,
    /// Window width and height as fractions of the bay and of the floor height.
    pub window: (f32, f32),
    pub shopfront: bool,
    pub bands: bool,
    pub seed: u32,
}

impl Facade {
    pub fn surface(&self, p: Vec3, n: Vec3, footprint: f32) -> Surface {
        if n.y.abs() > 0.5 {
            let g = 0.75 + 0.2 * fbm2(p.x * 0.3, p.z * 0.3, 3, self.seed);
            return Surface::matte(self.wall * (0.6 * g));
        }
        // `u` runs along the face from the box corner, `v` is the height.
        let along_z = n.x.abs() > n.z.abs();
        let (u, span) = if along_z {
            (p.z - self.min.z, self.max.z - self.min.z)
        } else {
            (p.x - self.min.x, self.max.x - self.min.x)
        };
        let v = p.y;
        let face_seed = self.seed
            ^ if along_z { 0x51 } else { 0xa3 }
            ^ if n.x + n.z > 0.0 { 0x1000 } else { 0 };
        let height = self.max.y - self.min.y;

        if self.bands && (v - (height - 0.35)).abs() < 0.35 {
            return Surface::matte(self.trim * 0.9);
        }
        if let Some(s) = self.opening(u, v, span, face_seed) {
            return s;
        }
        // A string course at every floor line.
        if self.bands
            && v >= self.ground_floor
            && (v - self.ground_floor).rem_euclid(self.floor_height) < 0.18
        {
            return Surface::matte(self.trim);
        }
        Surface::matte(self.finish_colour(u, v, face_seed, footprint))
    }

    /// Windows, doors and shop windows; `None` on plain wall.
    fn opening(&self, u: f32, v: f32, span: f32, seed: u32) -> Option<Surface> {
        let margin = 0.6;
        if u < margin || u > span - margin {
            return None;
        }
        if v < self.ground_floor {
            return self.ground_opening(u, v, span, seed);
        }
        let height = self.max.y - self.min.y;
        let floor = ((v - self.ground_floor) / self.floor_height).floor();
        if v > height - 0.6 {
            return None;
        }
        let fv = v - self.ground_floor - floor * self.floor_height;
        let (ww, wh) = (self.bay * self.window.0, self.floor_height * self.window.1);
        let sill = (self.floor_height - wh) * 0.55;
        // Centre the window grid on the face.
        let bays = ((span - 2.0 * margin) / self.bay).floor().max(1.0);
        let start = (span - bays * self.bay) * 0.5;
        let b = ((u - start) / self.bay).floor();
        if b < 0.0 || b >= bays {
            return None;
        }
        let fu = u - start - b * self.bay;
        let x0 = (self.bay - ww) * 0.5;
        if self.finish == WallFinish::CurtainWall {
            return Some(self.pane(
                b as i32,
                floor as i32,
                seed,
                fu.min(self.bay - fu) < 0.05 || fv < 0.08,
            ));
        }
        if !(x0..x0 + ww).contains(&fu) || !(sill..sill + wh).contains(&fv) {
            return None;
        }
        let frame = 0.06;
        let on_frame =
            fu - x0 < frame || x0 + ww - fu < frame || fv - sill < frame || sill + wh - fv < frame;
        // A mullion across the middle of tall windows.
        let mullion = (fu - (x0 + ww * 0.5)).abs() < 0.03 && ww > 1.0;
        Some(self.pane(b as i32, floor as i32, seed, on_frame || mullion))
    }

    fn ground_opening(&self, u: f32, v: f32, span: f32, seed: u32) -> Option<Surface> {
        let unit_w = self.bay * 2.0;
        let cell = (u / unit_w).floor();
        let fu = u - cell * unit_w;
        if self.shopfront {
            let pier = 0.35;
            if v > 0.45 && v < self.ground_floor - 0.7 && fu > pier && fu < unit_w - pier {
                let frame = (fu - pier < 0.05) || (unit_w - pier - fu < 0.05) || v < 0.5;
                return Some(self.pane(cell as i32, -1, seed, frame));
            }
            // The fascia above the shop windows.
            if v >= self.ground_floor - 0.7 && v < self.ground_floor - 0.2 {
                let h = hash2(cell as i32, 7, seed);
                return Some(Surface::matte(palette_sign(h)));
            }
            return None;
        }
        let door_cell = (unit(hash32(seed ^ 0x77)) * (span / unit_w).max(1.0)).floor();
        if cell == door_cell && v < 2.2 && (fu - unit_w * 0.5).abs() < 0.55 {
            let frame = (fu - unit_w * 0.5).abs() > 0.48 || v > 2.14;
            return Some(Surface::matte(if frame {
                self.trim
            } else {
                self.trim * 0.35 + v3(0.02, 0.015, 0.01)
            }));
        }
        None
    }

    /// A window pane (or its frame): dark glass reflecting the sky, some panes lit or curtained.
    fn pane(&self, col: i32, row: i32, seed: u32, frame: bool) -> Surface {
        if frame {
            return Surface::matte(self.trim);
        }
        let h = unit(hash2(col, row, seed ^ 0x9e37));
        let inside = if h < 0.15 {
            v3(0.35, 0.3, 0.22)
        } else if h < 0.3 {
            self.trim * 0.6
        } else {
            self.glass
        };
        Surface { albedo: inside * (0.8 + 0.4 * unit(hash2(row, col, seed))), gloss: 0.35 }
    }

    fn finish_colour(&self, u: f32, v: f32, seed: u32, footprint: f32) -> Vec3 {
        let stain = 0.85 + 0.3 * fbm2(u * 0.15, v * 0.3, 3, seed ^ 0x5a);
        let grain =
            1.0 + 0.1 * (value2(u * 9.0, v * 9.0, seed ^ 0x3c) - 0.5) * detail(0.1, footprint);
        let base = self.wall * (stain * grain);
        match self.finish {
            WallFinish::Plaster | WallFinish::CurtainWall => base,
            WallFinish::Brick => {
                let (bh, bw, mortar) = (0.075, 0.225, 0.012);
                let row = (v / bh).floor();
                let shift = if row as i32 % 2 == 0 { 0.0 } else { bw * 0.5 };
                let col = ((u + shift) / bw).floor();
                let (fu, fv) = (u + shift - col * bw, v - row * bh);
                let brick = base * (0.8 + 0.4 * unit(hash2(col as i32, row as i32, seed)));
                let mortar_colour = v3(0.55, 0.52, 0.48) * stain;
                // Joints thinner than a sample blend into the average brick-and-mortar colour.
                let resolved = detail(4.0 * mortar, footprint);
                let average = base.lerp(mortar_colour, 0.2);
                let sharp = if fu < mortar || fv < mortar { mortar_colour } else { brick };
                average.lerp(sharp, resolved)
            }
            WallFinish::Panels => {
                let (pw, ph) = (1.5, self.floor_height * 0.5);
                let (cu, cv) = ((u / pw).floor(), (v / ph).floor());
                let (fu, fv) = (u - cu * pw, v - cv * ph);
                if (fu < 0.02 || fv < 0.02) && footprint < 0.04 {
                    base * 0.55
                } else {
                    base * (0.9 + 0.2 * unit(hash2(cu as i32, cv as i32, seed)))
                }
            }
            WallFinish::Siding => {
                let fv = (v / 0.2).fract();
                base * if fv < 0.12 { 0.6 } else { 0.9 + 0.15 * fv }
            }
        }
    }
}

/// Shop fascia colours.
fn palette_sign(h: u32) -> Vec3 {
    const SIGNS: [Vec3; 6] = [
        v3(0.5, 0.05, 0.04),
        v3(0.05, 0.12, 0.4),
        v3(0.06, 0.3, 0.1),
        v3(0.6, 0.45, 0.05),
        v3(0.08, 0.08, 0.08),
        v3(0.7, 0.7, 0.68),
    ];
    SIGNS[(h % SIGNS.len() as u32) as usize]
}
