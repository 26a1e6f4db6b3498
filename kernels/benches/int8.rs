//! Kernel-level int8 benchmarks on the shapes that dominate MonoFormer-hybrid at 640x192:
//! a fusion-decoder 3x3 conv (256 -> 256 on 160x48), a ResNet 1x1 conv, a stride-2 3x3 conv,
//! and the ViT-B MLP / QKV products (481 tokens). Throughput is reported in elements = MACs,
//! so criterion's "elem/s" reads as multiply-adds per second.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use edge_depth_kernels::{ActivationQuant, Conv2dGeometry, Isa, QConv2d, QLinear};

fn pool(threads: usize) -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap()
}

fn pattern(n: usize, scale: f32) -> Vec<f32> {
    (0..n).map(|i| ((i * 7919 % 255) as f32 - 127.0) * scale).collect()
}

/// The family under test: EDGE_DEPTH_KERNELS, or the best this CPU runs.
fn family() -> Isa {
    let isa = Isa::select().unwrap_or_else(|e| panic!("{e}"));
    eprintln!("CPU: {}; kernel family: {isa}", edge_depth_kernels::isa::cpu_model());
    isa
}

fn conv(c: &mut Criterion, name: &str, geo: Conv2dGeometry) {
    let isa = family();
    let q = ActivationQuant::int8(0.05, 0);
    let [kh, kw] = geo.kernel;
    let w: Vec<i8> =
        (0..geo.out_channels * geo.in_channels * kh * kw).map(|i| (i * 31 % 255) as i8).collect();
    let kernel = QConv2d::new(geo.clone(), q, w, &[0.01], None, isa).unwrap();
    let (ho, wo) = kernel.output_hw();
    let x = pattern(geo.in_channels * geo.height * geo.width, 0.05);
    let mut out = vec![0f32; geo.out_channels * ho * wo];
    let mut group = c.benchmark_group(format!("{name}/{}", kernel.kernel_name()));
    group.sample_size(20).throughput(Throughput::Elements(geo.macs()));
    for threads in [1, 2] {
        let p = pool(threads);
        group.bench_function(format!("{threads}t"), |b| {
            b.iter(|| p.install(|| kernel.run(&x, &mut out, threads)).unwrap())
        });
    }
    group.finish();
}

fn linear(c: &mut Criterion, name: &str, m: usize, k: usize, n: usize) {
    let isa = family();
    let q = ActivationQuant::int8(0.05, 0);
    let w: Vec<i8> = (0..k * n).map(|i| (i * 31 % 255) as i8).collect();
    let kernel = QLinear::new(k, n, q, w, &[0.01], None, isa).unwrap();
    let x = pattern(m * k, 0.05);
    let mut out = vec![0f32; m * n];
    let mut group = c.benchmark_group(format!("{name}/{}", kernel.kernel_name()));
    group.sample_size(20).throughput(Throughput::Elements((m * k * n) as u64));
    for threads in [1, 2] {
        let p = pool(threads);
        group.bench_function(format!("{threads}t"), |b| {
            b.iter(|| p.install(|| kernel.run(&x, m, &mut out, threads)).unwrap())
        });
    }
    group.finish();
}

fn kernels(c: &mut Criterion) {
    let g = |ci, co, h, w, k, s, p| Conv2dGeometry {
        in_channels: ci,
        out_channels: co,
        height: h,
        width: w,
        kernel: [k, k],
        stride: [s, s],
        dilation: [1, 1],
        pads: [p; 4],
    };
    conv(c, "conv3x3_256_160x48", g(256, 256, 48, 160, 3, 1, 1));
    conv(c, "conv1x1_256to1024_40x12", g(256, 1024, 12, 40, 1, 1, 0));
    conv(c, "conv3x3s2_128_80x24", g(128, 128, 48, 160, 3, 2, 1));
    linear(c, "matmul_481x768x3072", 481, 768, 3072);
    linear(c, "matmul_481x3072x768", 481, 3072, 768);
}

criterion_group!(benches, kernels);
criterion_main!(benches);
