//! Development aid: times one resize and one attention at MonoFormer shapes.
use edge_depth_kernels::attention::{attention, AttentionShape};
use edge_depth_kernels::resize::{Bilinear, CoordinateMode};
fn main() {
    let r = Bilinear::new(64, (48, 160), (96, 320), CoordinateMode::AlignCorners).unwrap();
    let x = vec![0.5f32; 64 * 48 * 160];
    let mut y = vec![0f32; 64 * 96 * 320];
    for _ in 0..3 {
        let t = std::time::Instant::now();
        r.run(&x, &mut y, 1).unwrap();
        println!("resize 64x48x160 -> 96x320: {:.2} ms", t.elapsed().as_secs_f64() * 1e3);
    }
    let s = AttentionShape { batch: 1, n: 1920, dk: 8, m: 1920, dv: 64 };
    let a = vec![0.01f32; 1920 * 8];
    let v = vec![0.5f32; 1920 * 64];
    let mut o = vec![0f32; 1920 * 64];
    for _ in 0..3 {
        let t = std::time::Instant::now();
        attention(s, 1.0, &a, &a, &v, &mut o, 1).unwrap();
        println!("attention {s:?}: {:.2} ms", t.elapsed().as_secs_f64() * 1e3);
    }
}
