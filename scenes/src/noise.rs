//! Integer hashes and value noise: the source of every procedural texture. Pure functions of
//! their inputs, so a scene renders to the same bytes on every run and thread.

/// A 32-bit integer mix (lowbias32 by Chris Wellons' hash-prospector constants).
pub fn hash32(mut x: u32) -> u32 {
    x ^= x >> 16;
    x = x.wrapping_mul(0x7feb_352d);
    x ^= x >> 15;
    x = x.wrapping_mul(0x846c_a68b);
    x ^= x >> 16;
    x
}

/// Hash of a 2D lattice point and a seed.
pub fn hash2(x: i32, y: i32, seed: u32) -> u32 {
    hash32(
        (x as u32).wrapping_mul(0x8da6_b343) ^ hash32((y as u32).wrapping_mul(0xd816_3841) ^ seed),
    )
}

/// Hash of a 3D lattice point and a seed.
pub fn hash3(x: i32, y: i32, z: i32, seed: u32) -> u32 {
    hash2(x, y, hash32((z as u32).wrapping_mul(0xcb1a_b31f) ^ seed))
}

/// Maps a hash to `[0, 1)`.
pub fn unit(h: u32) -> f32 {
    (h >> 8) as f32 * (1.0 / 16_777_216.0)
}

/// `x.floor()` as an integer and as a float; without SSE4.1 `floorf` is a library call, and
/// the noise calls it millions of times per frame.
#[inline]
fn floor(x: f32) -> (i32, f32) {
    let i = x as i32;
    let i = if (i as f32) > x { i - 1 } else { i };
    (i, i as f32)
}

fn fade(t: f32) -> f32 {
    t * t * (3.0 - 2.0 * t)
}

/// Value noise in `[0, 1)`, lattice spacing 1.
pub fn value2(x: f32, y: f32, seed: u32) -> f32 {
    let ((ix, fx), (iy, fy)) = (floor(x), floor(y));
    let (tx, ty) = (fade(x - fx), fade(y - fy));
    let c = |dx: i32, dy: i32| unit(hash2(ix + dx, iy + dy, seed));
    let a = c(0, 0) + (c(1, 0) - c(0, 0)) * tx;
    let b = c(0, 1) + (c(1, 1) - c(0, 1)) * tx;
    a + (b - a) * ty
}

/// 3D value noise in `[0, 1)`.
pub fn value3(x: f32, y: f32, z: f32, seed: u32) -> f32 {
    let ((ix, fx), (iy, fy), (iz, fz)) = (floor(x), floor(y), floor(z));
    let (tx, ty, tz) = (fade(x - fx), fade(y - fy), fade(z - fz));
    let c = |dx: i32, dy: i32, dz: i32| unit(hash3(ix + dx, iy + dy, iz + dz, seed));
    let lerp = |a: f32, b: f32, t: f32| a + (b - a) * t;
    let plane =
        |dz: i32| lerp(lerp(c(0, 0, dz), c(1, 0, dz), tx), lerp(c(0, 1, dz), c(1, 1, dz), tx), ty);
    lerp(plane(0), plane(1), tz)
}

/// Fractal sum of `octaves` of 2D value noise, normalised to `[0, 1)`.
pub fn fbm2(x: f32, y: f32, octaves: u32, seed: u32) -> f32 {
    let (mut sum, mut amp, mut norm, mut f) = (0.0, 1.0, 0.0, 1.0);
    for o in 0..octaves {
        sum += amp * value2(x * f, y * f, seed.wrapping_add(o * 7919));
        norm += amp;
        amp *= 0.5;
        f *= 2.03;
    }
    sum / norm
}

/// Fractal sum of 3D value noise, normalised to `[0, 1)`.
pub fn fbm3(x: f32, y: f32, z: f32, octaves: u32, seed: u32) -> f32 {
    let (mut sum, mut amp, mut norm, mut f) = (0.0, 1.0, 0.0, 1.0);
    for o in 0..octaves {
        sum += amp * value3(x * f, y * f, z * f, seed.wrapping_add(o * 7919));
        norm += amp;
        amp *= 0.5;
        f *= 2.03;
    }
    sum / norm
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_in_range_and_continuous() {
        for i in 0..1000 {
            let x = i as f32 * 0.137 - 50.0;
            let y = i as f32 * 0.071 + 3.0;
            let v = value2(x, y, 9);
            assert!((0.0..1.0).contains(&v), "{v}");
            let d = (value2(x + 1e-3, y, 9) - v).abs();
            assert!(d < 0.01, "jump {d} at {x}");
            assert!((0.0..1.0).contains(&fbm3(x, y, x * 0.5, 4, 2)));
        }
        assert_ne!(value2(0.5, 0.5, 1), value2(0.5, 0.5, 2), "the seed changes the noise");
    }
}
