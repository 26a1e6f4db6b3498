//! The per-frame costs the live loop adds around inference, for a 640x480 camera: pixel-format
//! conversion (YUYV, NV12 with a padded stride, MJPEG decode) and drawing the HUD (two
//! 320-pixel panes), in frames per second.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use edge_depth_benches::sample_image;
use edge_depth_hud::{Hud, HudInfo, Layout};
use edge_depth_runtime::live::FrameStatus;
use edge_depth_runtime::postprocess::DepthMap;
use edge_depth_runtime::source::camera::{
    encode_jpeg, encode_nv12, encode_yuyv, to_rgb, PixelFormat, RawFrame,
};

fn camera(c: &mut Criterion) {
    let img =
        image::imageops::resize(&sample_image(), 640, 480, image::imageops::FilterType::Triangle);
    let mut group = c.benchmark_group("camera_640x480");
    group.throughput(Throughput::Elements(1));
    group.sample_size(20);
    let frames = [
        RawFrame {
            format: PixelFormat::Yuyv,
            width: 640,
            height: 480,
            stride: 1280,
            data: encode_yuyv(&img, 1280),
        },
        RawFrame {
            format: PixelFormat::Nv12,
            width: 640,
            height: 480,
            stride: 704,
            data: encode_nv12(&img, 704),
        },
        RawFrame {
            format: PixelFormat::Mjpeg,
            width: 640,
            height: 480,
            stride: 0,
            data: encode_jpeg(&img, 85).expect("jpeg"),
        },
    ];
    for raw in &frames {
        group.bench_function(format!("{}_to_rgb", raw.format), |b| {
            b.iter(|| to_rgb(raw).expect("decode"))
        });
    }
    let depth =
        DepthMap::new(320, 96, (0..320 * 96).map(|i| 0.05 + (i / 320) as f32 / 96.0).collect())
            .unwrap();
    let status = FrameStatus {
        latency_ms: 30.0,
        infer_ms: 25.0,
        budget_ms: Some(33.3),
        missed: false,
        fps: 30.0,
        frames: 1,
        dropped: 0,
        misses: 0,
    };
    let hud = Hud::new(
        HudInfo { model: "tiny.onnx".into(), precision: "fp32".into() },
        Layout::SideBySide,
    );
    group.bench_function("hud_render_side_by_side", |b| {
        b.iter(|| hud.render(&img, &depth, &status))
    });
    group.finish();
}

criterion_group!(benches, camera);
criterion_main!(benches);
