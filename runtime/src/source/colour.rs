//! BT.601 Y'CbCr <-> RGB, once for every source that delivers YUV (Y4M files, V4L2 YUYV and
//! NV12 buffers), so one pixel converts the same way whichever way it arrived.
//!
//! The matrix is derived from KR and KB rather than typed in, so the limited- and full-range
//! variants cannot drift apart, and evaluated in 16.16 fixed point: a camera frame converts at
//! integer speed and every result is within one code of the exact (f64) conversion.

const KR: f64 = 0.299;
const KB: f64 = 0.114;
const KG: f64 = 1.0 - KR - KB;
const ONE: f64 = (1 << 16) as f64;

/// A positive weight in 16.16 fixed point, rounded to nearest.
const fn fixed(x: f64) -> i32 {
    (x * ONE + 0.5) as i32
}

/// Which Y and C code ranges a stream uses. V4L2's YUYV/NV12 and Y4M without `XCOLOR=...JPEG`
/// default to limited ("studio") range: Y in 16..=235, Cb/Cr in 16..=240.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Range {
    Limited,
    Full,
}

/// One BT.601 decoder for a range: the per-channel weights in 16.16 fixed point.
#[derive(Clone, Copy, Debug)]
pub struct Bt601 {
    y_offset: i32,
    y_scale: i32,
    r_v: i32,
    g_u: i32,
    g_v: i32,
    b_u: i32,
}

impl Bt601 {
    pub const fn new(range: Range) -> Self {
        let (y_offset, y_scale, c_scale) = Self::range_scales(range);
        Bt601 {
            y_offset: y_offset as i32,
            y_scale: fixed(y_scale),
            r_v: fixed(c_scale * 2.0 * (1.0 - KR)),
            g_u: fixed(c_scale * 2.0 * KB * (1.0 - KB) / KG),
            g_v: fixed(c_scale * 2.0 * KR * (1.0 - KR) / KG),
            b_u: fixed(c_scale * 2.0 * (1.0 - KB)),
        }
    }

    /// Y offset, Y scale and chroma scale that map the range's codes onto 0..255.
    const fn range_scales(range: Range) -> (f64, f64, f64) {
        match range {
            Range::Full => (0.0, 1.0, 1.0),
            Range::Limited => (16.0, 255.0 / 219.0, 255.0 / 224.0),
        }
    }

    /// One pixel; codes outside the range clamp to 0..=255 instead of wrapping.
    #[inline]
    pub fn rgb(&self, y: u8, u: u8, v: u8) -> [u8; 3] {
        let luma = (y as i32 - self.y_offset) * self.y_scale;
        let (u, v) = (u as i32 - 128, v as i32 - 128);
        // + 0.5 then floor: rounds to nearest (all terms stay far inside i32).
        let px = |x: i32| ((x + (1 << 15)) >> 16).clamp(0, 255) as u8;
        [px(luma + self.r_v * v), px(luma - self.g_u * u - self.g_v * v), px(luma + self.b_u * u)]
    }

    /// The exact conversion in f64, before rounding: what [`Bt601::rgb`] approximates.
    #[cfg(test)]
    fn rgb_exact(range: Range, y: u8, u: u8, v: u8) -> [f64; 3] {
        let (y_offset, y_scale, c_scale) = Self::range_scales(range);
        let luma = (y as f64 - y_offset) * y_scale;
        let (u, v) = ((u as f64 - 128.0) * c_scale, (v as f64 - 128.0) * c_scale);
        [
            luma + 2.0 * (1.0 - KR) * v,
            luma - 2.0 * KB * (1.0 - KB) / KG * u - 2.0 * KR * (1.0 - KR) / KG * v,
            luma + 2.0 * (1.0 - KB) * u,
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_code_is_within_one_of_the_exact_conversion() {
        for range in [Range::Limited, Range::Full] {
            let m = Bt601::new(range);
            let (mut off, mut worst) = (0usize, 0.0f64);
            for y in 0..=255u8 {
                for u in 0..=255u8 {
                    for v in 0..=255u8 {
                        let got = m.rgb(y, u, v);
                        let want = Bt601::rgb_exact(range, y, u, v).map(|c| c.clamp(0.0, 255.0));
                        for (g, w) in got.iter().zip(want) {
                            let e = (*g as f64 - w).abs();
                            worst = worst.max(e);
                            off += (*g as f64 != w.round()) as usize;
                        }
                    }
                }
            }
            // Each 16.16 weight is within 2^-17 of its exact value and multiplies at most ~280
            // codes, so a result may miss the exact one by 0.5 + 0.003 (rounding the other way
            // only where the exact value sits that close to a half).
            assert!(worst < 0.5 + 0.004, "{range:?}: worst {worst}");
            assert!(
                off < 256 * 256 * 256 / 1000,
                "{range:?}: {off} channels rounded the other way"
            );
        }
    }

    #[test]
    fn known_colours() {
        let limited = Bt601::new(Range::Limited);
        assert_eq!(limited.rgb(16, 128, 128), [0, 0, 0]);
        assert_eq!(limited.rgb(235, 128, 128), [255, 255, 255]);
        // BT.601 full red is Y 81.48, Cb 90.2, Cr 240: with Y rounded down to 81, red is 254.4.
        assert_eq!(limited.rgb(81, 90, 240), [254, 0, 0]);
        assert_eq!(limited.rgb(82, 90, 240), [255, 1, 0]);
        assert_eq!(limited.rgb(255, 255, 255), [255, 125, 255]);
        let full = Bt601::new(Range::Full);
        assert_eq!(full.rgb(0, 128, 128), [0, 0, 0]);
        assert_eq!(full.rgb(255, 128, 128), [255, 255, 255]);
        assert_eq!(full.rgb(128, 128, 128), [128, 128, 128]);
    }
}
