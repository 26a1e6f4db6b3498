//! Frame throughput of the tiny configuration at its default 320x96, 1 and 2 threads:
//! preprocess + network, the figure `edge-depth run` reports as latency.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use edge_depth_benches::{sample_image, session_for};
use edge_depth_models::Config;

fn tiny(c: &mut Criterion) {
    let dir = tempfile::tempdir().expect("tempdir");
    let img = sample_image();
    let mut group = c.benchmark_group("tiny_320x96");
    group.throughput(Throughput::Elements(1));
    group.sample_size(20);
    for threads in [1, 2] {
        let session = session_for(&Config::tiny(), dir.path(), threads);
        group.bench_function(format!("fp32_{threads}thread"), |b| {
            b.iter(|| session.infer(&img).expect("infer"))
        });
    }
    group.finish();
}

criterion_group!(benches, tiny);
criterion_main!(benches);
