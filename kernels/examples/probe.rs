//! Development aid: times one resize and one attention at MonoFormer shapes.
use edge_depth_kernels::attention::{attention, AttentionShape};
use edge_depth_kernels::resize::{Bilinear, CoordinateMode};
fn main() {
    use edge_depth_kernels::{ActivationQuant, Conv2dGeometry, Isa, QConv2d};
    let geo = Conv2dGeometry { in_channels: 256, out_channels: 256, height: 48, width: 160, kernel: [3, 3], stride: [1, 1], dilation: [1, 1], pads: [1; 4] };
    let w: Vec<i8> = (0..256 * 256 * 9).map(|i| (i * 31 % 255) as i8).collect();
    let k = QConv2d::new(geo.clone(), ActivationQuant::int8(0.05, 0), w, &[0.01], None, Isa::detect()).unwrap();
    let x: Vec<f32> = (0..256 * 48 * 160).map(|i| ((i * 7919 % 255) as f32 - 127.0) * 0.05).collect();
    let mut y = vec![0f32; 256 * 48 * 160];
    // The minimum of many runs: robust to the other processes on this shared machine.
    let mut best = f64::MAX;
    for _ in 0..20 {
        let t = std::time::Instant::now();
        k.run(&x, &mut y, 1).unwrap();
        best = best.min(t.elapsed().as_secs_f64() * 1e3);
    }
    println!("conv {}: min {best:.2} ms, {:.1} GMAC/s", k.kernel_name(), geo.macs() as f64 / best / 1e6);
    if std::env::args().any(|a| a == "conv") { return; }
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

#[allow(dead_code)]
fn conv_probe() {}
