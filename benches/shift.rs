//! Texture shifts (OpenCV stylization / pencilSketch ports) on a KITTI-sized frame, 1242x375,
//! single thread: the cost of building a shifted evaluation set. The style network
//! (multistyle26.onnx through tract) is timed too when `scripts/fetch-style-model` has fetched it.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use edge_depth_eval::shift::style::{default_model_path, StyleNet};
use edge_depth_eval::shift::{pencil_sketch, watercolor};

fn shifts(c: &mut Criterion) {
    let img = image::imageops::resize(
        &edge_depth_benches::sample_image(),
        1242,
        375,
        image::imageops::FilterType::Triangle,
    );
    let mut group = c.benchmark_group("shift_1242x375");
    group.throughput(Throughput::Elements(1));
    group.sample_size(10);
    group.bench_function("watercolor", |b| b.iter(|| watercolor(&img)));
    group.bench_function("pencil", |b| b.iter(|| pencil_sketch(&img)));
    match StyleNet::load(&default_model_path(), 1) {
        Ok(net) => {
            net.stylize(&img, 0).expect("style transfer"); // optimise the plan outside the timing
            group.bench_function("style", |b| b.iter(|| net.stylize(&img, 0).unwrap()));
        }
        Err(e) => eprintln!("style not timed: {e}"),
    }
    group.finish();
}

criterion_group!(benches, shifts);
criterion_main!(benches);
