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
    for s in [AttentionShape { batch: 1, n: 7680, dk: 8, m: 7680, dv: 64 }, AttentionShape { batch: 12, n: 481, dk: 64, m: 481, dv: 64 }, AttentionShape { batch: 12, n: 481, dk: 64, m: 481, dv: 0 }, AttentionShape { batch: 12, n: 481, dk: 0, m: 481, dv: 64 }] {
    let a = vec![0.01f32; s.batch * s.n * s.dk.max(s.dv)];
    let v = vec![0.5f32; s.batch * s.m * s.dv.max(s.dk)];
    let mut o = vec![0f32; s.batch * s.n * s.dv];
    for _ in 0..3 {
        let t = std::time::Instant::now();
        attention(s, 1.0, &a[..s.batch * s.n * s.dk], &a[..s.batch * s.dk * s.m], &v[..s.batch * s.m * s.dv], &mut o, 1).unwrap();
        let ms = t.elapsed().as_secs_f64() * 1e3;
        println!("attention {s:?}: {ms:.2} ms, {:.1} GMAC/s", s.macs() as f64 / ms / 1e6);
    }
    }
}
