//! The drift-vs-latency scatter plot of a budgets run, drawn straight into an RGB image: no
//! system font or plotting library is needed on the board or in CI. Tick labels use a built-in
//! 3x5 digit font, words embedded-graphics' built-in 6x10 font. The axes are x = p95 latency
//! (ms), y = drift abs_rel against fp32, each with its title; every budget is a dashed vertical
//! line labelled with its value; colour is precision (fp32 blue, int8 orange), marker shape is
//! input size, both explained in a legend; every point is labelled with its target's name.

use image::{Rgb, RgbImage};

pub const WIDTH: u32 = 720;
pub const HEIGHT: u32 = 480;
const LEFT: i64 = 80;
const RIGHT: i64 = 24;
const TOP: i64 = 24;
const BOTTOM: i64 = 56;

pub const FP32_COLOUR: Rgb<u8> = Rgb([31, 119, 180]);
pub const INT8_COLOUR: Rgb<u8> = Rgb([255, 127, 14]);
const OTHER_COLOUR: Rgb<u8> = Rgb([44, 160, 44]);
const AXIS: Rgb<u8> = Rgb([40, 40, 40]);
const GRID: Rgb<u8> = Rgb([225, 225, 225]);
const BUDGET: Rgb<u8> = Rgb([200, 40, 40]);

/// One point: latency, drift, precision, which size (marker) it is.
#[derive(Debug, Clone)]
pub struct Point {
    pub p95_ms: f64,
    pub drift: f64,
    pub precision: String,
    pub size_index: usize,
    /// The target's name, written beside the point.
    pub label: String,
    /// The input size (`320x96`), for the legend of marker shapes.
    pub size: String,
}

/// Words in embedded-graphics' 6x10 font, top-left at (x, y).
fn words(img: &mut RgbImage, x: i64, y: i64, s: &str, c: Rgb<u8>) {
    use embedded_graphics::mono_font::{ascii::FONT_6X10, MonoTextStyle};
    use embedded_graphics::pixelcolor::Rgb888;
    use embedded_graphics::prelude::*;
    use embedded_graphics::text::{Baseline, Text};
    let style = MonoTextStyle::new(&FONT_6X10, Rgb888::new(c[0], c[1], c[2]));
    let mut canvas = edge_depth_hud::RgbCanvas::new(img);
    let origin = Point::new(x as i32, y as i32);
    let _ = Text::with_baseline(s, origin, style, Baseline::Top).draw(&mut canvas);
}

/// The pixel width of `s` in [`words`]' font.
fn words_width(s: &str) -> i64 {
    6 * s.chars().count() as i64
}

/// Words turned a quarter anticlockwise (the y axis title), centred on (x, cy).
fn words_up(img: &mut RgbImage, x: i64, cy: i64, s: &str, c: Rgb<u8>) {
    let w = words_width(s) as u32;
    let mut strip = RgbImage::from_pixel(w.max(1), 10, Rgb([255, 255, 255]));
    words(&mut strip, 0, 0, s, c);
    let up = image::imageops::rotate270(&strip);
    let top = cy - w as i64 / 2;
    for (px, py, p) in up.enumerate_pixels() {
        if *p != Rgb([255, 255, 255]) {
            put(img, x + px as i64, top + py as i64, *p);
        }
    }
}

pub fn colour_of(precision: &str) -> Rgb<u8> {
    match precision {
        "fp32" => FP32_COLOUR,
        "int8" => INT8_COLOUR,
        _ => OTHER_COLOUR,
    }
}

/// 3x5 glyphs, one row per 3-bit number (top row first).
fn glyph(c: char) -> Option<[u8; 5]> {
    Some(match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        '-' => [0, 0, 7, 0, 0],
        'e' => [0, 7, 7, 4, 7],
        _ => return None,
    })
}

const SCALE: i64 = 2;

fn text_width(s: &str) -> i64 {
    s.chars().count() as i64 * 4 * SCALE
}

fn put(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, c);
    }
}

fn text(img: &mut RgbImage, x: i64, y: i64, s: &str, c: Rgb<u8>) {
    for (i, ch) in s.chars().enumerate() {
        let Some(rows) = glyph(ch) else { continue };
        for (r, bits) in rows.iter().enumerate() {
            for col in 0..3 {
                if bits & (4 >> col) != 0 {
                    for dy in 0..SCALE {
                        for dx in 0..SCALE {
                            put(
                                img,
                                x + (i as i64 * 4 + col) * SCALE + dx,
                                y + r as i64 * SCALE + dy,
                                c,
                            );
                        }
                    }
                }
            }
        }
    }
}

fn hline(img: &mut RgbImage, x0: i64, x1: i64, y: i64, c: Rgb<u8>) {
    for x in x0..=x1 {
        put(img, x, y, c);
    }
}

fn vline(img: &mut RgbImage, x: i64, y0: i64, y1: i64, c: Rgb<u8>, dashed: bool) {
    for y in y0..=y1 {
        if !dashed || (y / 4) % 2 == 0 {
            put(img, x, y, c);
        }
    }
}

fn marker(img: &mut RgbImage, cx: i64, cy: i64, shape: usize, c: Rgb<u8>) {
    let r = 6i64;
    for dy in -r..=r {
        for dx in -r..=r {
            let inside = match shape % 4 {
                0 => dx * dx + dy * dy <= r * r,
                1 => dx.abs() < r && dy.abs() < r,
                2 => dx.abs() + dy.abs() <= r,
                _ => dy >= -r && dx.abs() * 2 <= dy + r,
            };
            if inside {
                put(img, cx + dx, cy + dy, c);
            }
        }
    }
}

/// Four or five round tick values covering `0..=max`.
fn ticks(max: f64) -> (Vec<f64>, f64) {
    let raw = max / 4.0;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    let n = (max / step).ceil() as usize;
    ((0..=n).map(|i| i as f64 * step).collect(), n as f64 * step)
}

fn label(v: f64) -> String {
    if v == 0.0 {
        "0".into()
    } else if v.abs() >= 0.01 {
        let s = format!("{v:.3}");
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        format!("{v:.0e}")
    }
}

/// Draws the plot; `budgets_ms` are drawn as dashed vertical lines.
pub fn drift_vs_latency(points: &[Point], budgets_ms: &[f64]) -> RgbImage {
    let mut img = RgbImage::from_pixel(WIDTH, HEIGHT, Rgb([255, 255, 255]));
    let finite = |v: f64| if v.is_finite() { v } else { 0.0 };
    let x_max = points
        .iter()
        .map(|p| finite(p.p95_ms))
        .chain(budgets_ms.iter().copied().map(finite))
        .fold(0.0, f64::max);
    let y_max = points.iter().map(|p| finite(p.drift)).fold(0.0, f64::max);
    let (xt, x_end) = ticks(if x_max > 0.0 { x_max * 1.05 } else { 1.0 });
    let (yt, y_end) = ticks(if y_max > 0.0 { y_max * 1.1 } else { 1e-3 });
    let (x0, x1, y0, y1) = (LEFT, WIDTH as i64 - RIGHT, HEIGHT as i64 - BOTTOM, TOP);
    let px = |v: f64| x0 + ((v / x_end) * (x1 - x0) as f64).round() as i64;
    let py = |v: f64| y0 - ((v / y_end) * (y0 - y1) as f64).round() as i64;
    for &t in &yt {
        hline(&mut img, x0, x1, py(t), GRID);
        let l = label(t);
        text(&mut img, x0 - 8 - text_width(&l), py(t) - 5, &l, AXIS);
    }
    for &t in &xt {
        vline(&mut img, px(t), y1, y0, GRID, false);
        let l = label(t);
        text(&mut img, px(t) - text_width(&l) / 2, y0 + 10, &l, AXIS);
    }
    hline(&mut img, x0, x1, y0, AXIS);
    vline(&mut img, x0, y1, y0, AXIS, false);
    for &b in budgets_ms.iter().filter(|b| b.is_finite() && **b > 0.0) {
        vline(&mut img, px(b), y1, y0, BUDGET, true);
    }
    for &b in budgets_ms.iter().filter(|b| b.is_finite() && **b > 0.0) {
        let l = format!("budget {}ms", label(b));
        words(&mut img, px(b) - words_width(&l) - 3, y1 + 2, &l, BUDGET);
    }
    for p in points {
        let (x, y) = (px(finite(p.p95_ms)), py(finite(p.drift)));
        marker(&mut img, x, y, p.size_index, colour_of(&p.precision));
        words(&mut img, x + 7, y - 11, &p.label, AXIS);
    }
    let title = "p95 latency per frame (ms)";
    words(&mut img, (x0 + x1) / 2 - words_width(title) / 2, y0 + 24, title, AXIS);
    words_up(&mut img, 8, (y0 + y1) / 2, "drift abs_rel vs fp32", AXIS);
    legend(&mut img, points, x1);
    img
}

/// Colour = precision, shape = input size: one line each, top right.
fn legend(img: &mut RgbImage, points: &[Point], right: i64) {
    let mut precisions: Vec<&str> = points.iter().map(|p| p.precision.as_str()).collect();
    precisions.dedup();
    precisions.sort_unstable();
    precisions.dedup();
    let mut sizes: Vec<(usize, &str)> =
        points.iter().map(|p| (p.size_index, p.size.as_str())).collect();
    sizes.sort_unstable();
    sizes.dedup_by_key(|s| s.0);
    let rows = precisions.len() + sizes.len();
    let (w, x, mut y) = (150, right - 150 - 8, TOP + 8);
    for yy in y - 4..y + 14 * rows as i64 + 2 {
        hline(img, x - 6, x + w, yy, Rgb([250, 250, 250]));
    }
    for p in precisions {
        marker(img, x, y + 4, 0, colour_of(p));
        words(img, x + 10, y, p, AXIS);
        y += 14;
    }
    for (s, size) in sizes {
        marker(img, x, y + 4, s, AXIS);
        words(img, x + 10, y, &format!("input {size}"), AXIS);
        y += 14;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_round_and_cover_the_range() {
        let (t, end) = ticks(93.0);
        assert_eq!(t, vec![0.0, 25.0, 50.0, 75.0, 100.0]);
        assert_eq!(end, 100.0);
        assert_eq!(label(0.0125), "0.013");
        assert_eq!(label(50.0), "50");
    }

    #[test]
    fn points_land_where_their_values_say() {
        let pts = [
            Point {
                p95_ms: 10.0,
                drift: 0.0,
                precision: "fp32".into(),
                size_index: 0,
                label: "tiny-fp32".into(),
                size: "320x96".into(),
            },
            Point {
                p95_ms: 5.0,
                drift: 0.02,
                precision: "int8".into(),
                size_index: 1,
                label: "tiny-int8".into(),
                size: "160x64".into(),
            },
        ];
        let img = drift_vs_latency(&pts, &[20.0]);
        // The x axis runs to 30 (the 20 ms budget plus 5 %, rounded up to a tick of 10): the
        // fp32 point sits on the x axis a third of the way.
        let x_fp32 = LEFT + ((WIDTH as i64 - RIGHT - LEFT) as f64 / 3.0).round() as i64;
        assert_eq!(*img.get_pixel(x_fp32 as u32, (HEIGHT as i64 - BOTTOM - 2) as u32), FP32_COLOUR);
        assert!(img.pixels().any(|p| *p == INT8_COLOUR));
        assert!(img.pixels().any(|p| *p == BUDGET));
        // Words: the axis titles, the legend and the point labels add dark pixels beyond the
        // digits, the axes and the markers.
        let without_words = {
            let mut i = RgbImage::from_pixel(WIDTH, HEIGHT, Rgb([255, 255, 255]));
            words(&mut i, 0, 0, "", AXIS);
            i
        };
        assert!(without_words.pixels().all(|p| *p == Rgb([255, 255, 255])));
        let below_axis = (0..WIDTH)
            .flat_map(|x| (HEIGHT - BOTTOM as u32 + 20..HEIGHT).map(move |y| (x, y)))
            .filter(|&(x, y)| *img.get_pixel(x, y) == AXIS)
            .count();
        assert!(below_axis > 50, "the x axis title is drawn ({below_axis} pixels)");
        let left_of_axis = (0..20)
            .flat_map(|x| (0..HEIGHT).map(move |y| (x, y)))
            .filter(|&(x, y)| *img.get_pixel(x, y) == AXIS)
            .count();
        assert!(left_of_axis > 50, "the y axis title is drawn ({left_of_axis} pixels)");
    }
}
