//! Texture shifts (OpenCV stylization / pencilSketch ports) on a KITTI-sized frame, 1242x375,
//! single thread: the cost of building a shifted evaluation set.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use edge_depth_eval::shift::{pencil_sketch, watercolor};

fn shifts(c: &mut Criterion) {
    let img = image::imageops::resize(&edge_depth_benches::sample_image(), 1242, 375, image::imageops::FilterType::Triangle);
    let mut group = c.benchmark_group("shift_1242x375");
    group.throughput(Throughput::Elements(1));
    group.sample_size(10);
    group.bench_function("watercolor", |b| b.iter(|| watercolor(&img)));
    group.bench_function("pencil", |b| b.iter(|| pencil_sketch(&img)));
    group.finish();
}

criterion_group!(benches, shifts);
criterion_main!(benches);
