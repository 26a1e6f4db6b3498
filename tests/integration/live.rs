//! The live loop on recorded camera buffers: YUYV, NV12 and MJPEG frames made from the real
//! sample photos, replayed with camera timing through real tract sessions. Covers frame
//! dropping under a slow model, unplug and return, bad buffers, Ctrl-C and a memory soak.

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use edge_depth_models::{self as models, Config, Weights};
use edge_depth_runtime::live::{
    run_live, FrameStatus, LiveEvent, LiveOptions, LiveSink, LiveSummary, SlotPolicy,
};
use edge_depth_runtime::postprocess::DepthMap;
use edge_depth_runtime::session::{Session, SessionOptions};
use edge_depth_runtime::source::camera::{
    encode_jpeg, encode_nv12, encode_yuyv, CameraSource, Outage, PixelFormat, RawFrame,
    RecordedCapture,
};
use edge_depth_runtime::source::FrameSource;
use edge_depth_runtime::{Frame, Result};
use edge_depth_tests::samples_dir;
use image::RgbImage;

fn tiny_session(dir: &Path, width: usize, height: usize) -> Session {
    let cfg = Config::tiny().with_size(width, height);
    let built = models::build(&cfg, Weights::seeded(3), "seed:3").expect("build");
    let path = dir.join("tiny.onnx");
    std::fs::write(&path, models::encode(&built.model)).expect("write onnx");
    Session::load(&path, &SessionOptions { threads: 1, ..Default::default() }).expect("session")
}

/// The four sample photos at a camera size.
fn camera_images(w: u32, h: u32) -> Vec<RgbImage> {
    ["astronaut", "chelsea", "coffee", "rocket"]
        .iter()
        .map(|n| {
            let img = image::open(samples_dir().join(format!("{n}.jpg"))).unwrap().to_rgb8();
            image::imageops::resize(&img, w, h, image::imageops::FilterType::Triangle)
        })
        .collect()
}

/// What a camera delivering `format` would put in its buffers; raw formats get a padded stride
/// as many drivers use.
fn record(format: PixelFormat, img: &RgbImage) -> RawFrame {
    let (w, h) = img.dimensions();
    let (stride, data) = match format {
        PixelFormat::Yuyv => (w as usize * 2 + 32, encode_yuyv(img, w as usize * 2 + 32)),
        PixelFormat::Nv12 => (w as usize + 16, encode_nv12(img, w as usize + 16)),
        PixelFormat::Mjpeg => (0, encode_jpeg(img, 90).unwrap()),
    };
    RawFrame { format, width: w, height: h, stride, data }
}

fn camera(buffers: Vec<RawFrame>, fps: f64, total: Option<usize>) -> RecordedCapture {
    RecordedCapture::new("test-camera", buffers, fps, total)
}

/// Keeps what it was shown, so tests can look at the decoded frames and statuses.
#[derive(Clone, Default)]
struct Collect(Arc<Mutex<Vec<(Frame, FrameStatus)>>>);

impl LiveSink for Collect {
    fn show(&mut self, frame: &Frame, _: &DepthMap, status: &FrameStatus) -> Result<()> {
        self.0.lock().unwrap().push((frame.clone(), status.clone()));
        Ok(())
    }
}

#[derive(Default)]
struct Events {
    lost: usize,
    back: Vec<Duration>,
    skipped: Vec<String>,
    stats: usize,
}

fn live(
    session: &Session,
    source: impl FrameSource + Send + 'static,
    sinks: &mut [Box<dyn LiveSink>],
    opts: LiveOptions,
    stop: &AtomicBool,
) -> (LiveSummary, Events) {
    let mut ev = Events::default();
    let summary = run_live(session, Box::new(source), sinks, &opts, stop, |e| match e {
        LiveEvent::DeviceLost(_) => ev.lost += 1,
        LiveEvent::Reconnected { after, .. } => ev.back.push(after),
        LiveEvent::Skipped(m) => ev.skipped.push(m.to_owned()),
        LiveEvent::Stats(_) => ev.stats += 1,
        LiveEvent::Frame(..) => {}
    })
    .expect("live run");
    (summary, ev)
}

fn mean_abs_diff(a: &RgbImage, b: &RgbImage) -> f64 {
    let sum: u64 = a
        .as_raw()
        .iter()
        .zip(b.as_raw())
        .map(|(x, y)| (*x as i32 - *y as i32).unsigned_abs() as u64)
        .sum();
    sum as f64 / a.as_raw().len() as f64
}

#[test]
fn every_camera_format_is_decoded_and_inferred() {
    let dir = tempfile::tempdir().unwrap();
    let session = tiny_session(dir.path(), 64, 32);
    let images = camera_images(96, 64);
    for format in PixelFormat::ALL {
        let buffers = images.iter().map(|i| record(format, i)).collect();
        let seen = Collect::default();
        let mut sinks: Vec<Box<dyn LiveSink>> = vec![Box::new(seen.clone())];
        let opts = LiveOptions { policy: SlotPolicy::Wait, ..LiveOptions::default() };
        let (s, ev) = live(
            &session,
            CameraSource::new(camera(buffers, 200.0, Some(8))),
            &mut sinks,
            opts,
            &AtomicBool::new(false),
        );
        assert_eq!(
            (s.stats.frames, s.stats.captured, s.stats.bad_frames, s.stats.dropped),
            (8, 8, 0, 0),
            "{format}: {:?}",
            ev.skipped
        );
        let seen = seen.0.lock().unwrap();
        for (i, (frame, _)) in seen.iter().enumerate() {
            assert_eq!(frame.name, format!("frame_{i:06}"));
            // The decoded frame is the photo the buffer was made from (chroma subsampling and
            // JPEG cost a few levels, a mix-up or a stride error costs tens).
            let err = mean_abs_diff(&frame.rgb, &images[i % 4]);
            assert!(err < 8.0, "{format} frame {i}: mean error {err}");
        }
    }
}

#[test]
fn a_slow_model_drops_frames_and_never_queues() {
    let dir = tempfile::tempdir().unwrap();
    let session = tiny_session(dir.path(), 128, 64);
    let buffers = camera_images(96, 64).iter().map(|i| record(PixelFormat::Yuyv, i)).collect();
    // A 1000 fps camera: any real inference is slower than one frame interval.
    let opts = LiveOptions {
        policy: SlotPolicy::LatestWins,
        max_frames: Some(15),
        budget: Some(Duration::from_nanos(1)),
        ..LiveOptions::default()
    };
    let (s, _) = live(
        &session,
        CameraSource::new(camera(buffers, 1000.0, None)),
        &mut [],
        opts,
        &AtomicBool::new(false),
    );
    let st = &s.stats;
    eprintln!("1000 fps camera, tiny 128x64: {st:?}");
    assert_eq!(st.frames, 15);
    assert!(st.dropped > 0, "a camera faster than the model must drop: {st:?}");
    // Every captured frame was either inferred, dropped, or is the one left in the slot.
    let unaccounted = st.captured - st.frames - st.dropped;
    assert!(unaccounted <= 1, "frames queued up: {st:?}");
    assert_eq!(st.deadline_misses, 15, "every frame takes longer than 1 ns");
}

#[test]
fn an_unplugged_camera_is_reconnected_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let session = tiny_session(dir.path(), 64, 32);
    let buffers = camera_images(96, 64).iter().map(|i| record(PixelFormat::Mjpeg, i)).collect();
    let outage = Outage { after_frames: 5, duration: Duration::from_millis(300) };
    let source = CameraSource::new(camera(buffers, 100.0, Some(20)).with_outage(outage));
    let opts = LiveOptions {
        policy: SlotPolicy::Wait,
        backoff_initial: Duration::from_millis(20),
        backoff_max: Duration::from_millis(80),
        ..LiveOptions::default()
    };
    let seen = Collect::default();
    let mut sinks: Vec<Box<dyn LiveSink>> = vec![Box::new(seen.clone())];
    let (s, ev) = live(&session, source, &mut sinks, opts, &AtomicBool::new(false));
    assert_eq!((s.stats.disconnects, s.stats.reconnects), (1, 1));
    assert_eq!(ev.lost, 1);
    assert_eq!(ev.back.len(), 1);
    assert!(
        ev.back[0] >= Duration::from_millis(300),
        "reopened before the device was back: {:?}",
        ev.back
    );
    assert_eq!(s.stats.frames, 20, "all frames before and after the outage were processed");
    assert!(!s.interrupted);
    assert_eq!(seen.0.lock().unwrap().last().unwrap().0.name, "frame_000019");
}

#[test]
fn truncated_and_wrong_size_buffers_are_skipped_and_counted() {
    let dir = tempfile::tempdir().unwrap();
    let session = tiny_session(dir.path(), 64, 32);
    let images = camera_images(96, 64);
    let good = record(PixelFormat::Mjpeg, &images[0]);
    let mut truncated = good.clone();
    truncated.data.truncate(truncated.data.len() / 2);
    let wrong_size = RawFrame { width: 640, height: 480, ..good.clone() };
    let mut short_yuyv = record(PixelFormat::Yuyv, &images[1]);
    short_yuyv.data.truncate(1000);
    let buffers = vec![
        good.clone(),
        truncated,
        record(PixelFormat::Nv12, &images[2]),
        wrong_size,
        short_yuyv,
        good,
    ];
    let opts = LiveOptions { policy: SlotPolicy::Wait, ..LiveOptions::default() };
    let (s, ev) = live(
        &session,
        CameraSource::new(camera(buffers, 200.0, Some(6))),
        &mut [],
        opts,
        &AtomicBool::new(false),
    );
    assert_eq!((s.stats.frames, s.stats.bad_frames), (3, 3), "{:?}", ev.skipped);
    assert_eq!(ev.skipped.len(), 3);
    assert!(ev.skipped[0].contains("truncated JPEG"), "{}", ev.skipped[0]);
    assert!(ev.skipped[1].contains("640x480"), "{}", ev.skipped[1]);
    assert!(ev.skipped[2].contains("truncated frame"), "{}", ev.skipped[2]);
    assert!(
        ev.skipped.iter().all(|m| m.contains("test-camera")),
        "messages name the device: {:?}",
        ev.skipped
    );
}

#[test]
fn stop_flag_ends_an_endless_camera_with_final_stats() {
    let dir = tempfile::tempdir().unwrap();
    let session = tiny_session(dir.path(), 64, 32);
    let buffers = camera_images(96, 64).iter().map(|i| record(PixelFormat::Nv12, i)).collect();
    let stop = Arc::new(AtomicBool::new(false));
    let stopper = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(400));
            stop.store(true, Ordering::Relaxed);
        })
    };
    let opts = LiveOptions { stats_every: Duration::from_millis(100), ..LiveOptions::default() };
    let (s, ev) =
        live(&session, CameraSource::new(camera(buffers, 60.0, None)), &mut [], opts, &stop);
    stopper.join().unwrap();
    assert!(s.interrupted);
    assert!(s.stats.frames > 0 && s.stats.captured >= s.stats.frames);
    assert!(ev.stats >= 1, "periodic stats were reported");
    assert!(s.stats.latency.count as u64 == s.stats.frames && s.stats.latency.p50_ms > 0.0);
}

fn resident_bytes() -> u64 {
    let statm = std::fs::read_to_string("/proc/self/statm").expect("/proc/self/statm");
    let pages: u64 = statm.split_whitespace().nth(1).unwrap().parse().unwrap();
    pages * 4096
}

/// Threads of this process whose name starts with `prefix` (the live loop's capture thread, the
/// preview's pool): other tests of this binary run beside the soak and start threads of their own.
fn threads_named(prefix: &str) -> usize {
    std::fs::read_dir("/proc/self/task")
        .map(|tasks| {
            tasks
                .filter_map(|t| std::fs::read_to_string(t.ok()?.path().join("comm")).ok())
                .filter(|c| c.starts_with(prefix))
                .count()
        })
        .unwrap_or(0)
}

/// Samples resident memory and edge-depth's threads every `.1` frames.
struct MemoryProbe(Arc<Mutex<Vec<(u64, usize)>>>, u64);

impl LiveSink for MemoryProbe {
    fn show(&mut self, _: &Frame, _: &DepthMap, status: &FrameStatus) -> Result<()> {
        if status.frames.is_multiple_of(self.1) {
            self.0.lock().unwrap().push((resident_bytes(), threads_named("edge-depth")));
        }
        Ok(())
    }
}

/// A preview viewer on a slow link: reads `/stream` 512 bytes every 20 ms until `stop`; returns
/// the bytes it got.
fn slow_viewer(
    addr: std::net::SocketAddr,
    stop: Arc<AtomicBool>,
) -> std::thread::JoinHandle<usize> {
    std::thread::spawn(move || {
        use std::io::{Read, Write};
        let Ok(mut s) = std::net::TcpStream::connect(addr) else { return 0 };
        let _ = s.set_read_timeout(Some(Duration::from_secs(5)));
        let _ = s.write_all(b"GET /stream HTTP/1.1\r\nHost: soak\r\n\r\n");
        let (mut got, mut buf) = (0, [0u8; 512]);
        while !stop.load(Ordering::Relaxed) {
            match s.read(&mut buf) {
                Ok(0) | Err(_) => break,
                Ok(n) => got += n,
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        got
    })
}

/// `total` camera buffers (YUYV and MJPEG from the sample photos) at 1000 fps through the camera
/// policy (the newest frame wins), the HUD and a preview with a slow viewer attached, the
/// camera vanishing for 50 ms every 2,500 buffers. Memory and thread count stay flat, and every
/// buffer is accounted for: inferred, dropped for a newer one, or bad.
fn soak_with_faults(total: usize, sample_every: u64) {
    let dir = tempfile::tempdir().unwrap();
    let session = tiny_session(dir.path(), 64, 32);
    let images = camera_images(64, 32);
    let buffers = images
        .iter()
        .map(|i| record(PixelFormat::Yuyv, i))
        .chain(images.iter().map(|i| record(PixelFormat::Mjpeg, i)))
        .collect();
    let samples = Arc::new(Mutex::new(Vec::new()));
    let info = edge_depth_hud::HudInfo { model: "tiny.onnx".into(), precision: "fp32".into() };
    let mut hud = edge_depth_hud::Hud::new(info, edge_depth_hud::Layout::SideBySide);
    hud.pane_width = 64;
    let snapshots = edge_depth_hud::SnapshotOutput::new(dir.path().join("snap"), 5000).unwrap();
    let preview = edge_depth_hud::PreviewServer::bind("127.0.0.1:0").unwrap();
    let viewer_stop = Arc::new(AtomicBool::new(false));
    let viewer = slow_viewer(preview.local_addr(), viewer_stop.clone());
    let mut sinks: Vec<Box<dyn LiveSink>> = vec![
        Box::new(edge_depth_hud::HudSink::new(hud, vec![Box::new(snapshots), Box::new(preview)])),
        Box::new(MemoryProbe(samples.clone(), sample_every)),
    ];
    let every = 2_500;
    let camera = camera(buffers, 1000.0, Some(total))
        .with_repeating_outage(every, Duration::from_millis(50));
    let opts = LiveOptions {
        budget: Some(Duration::from_millis(5)),
        backoff_initial: Duration::from_millis(10),
        backoff_max: Duration::from_millis(40),
        ..LiveOptions::default()
    };
    let (s, ev) =
        live(&session, CameraSource::new(camera), &mut sinks, opts, &AtomicBool::new(false));
    drop(sinks);
    viewer_stop.store(true, Ordering::Relaxed);
    let viewed = viewer.join().unwrap();
    let st = &s.stats;
    eprintln!(
        "soak of {total} buffers: {} inferred, {} dropped, {} bad, {} deadline misses, {} outages ({} reconnects), {:.1} s; the slow viewer read {viewed} bytes",
        st.frames, st.dropped, st.bad_frames, st.deadline_misses, st.disconnects, st.reconnects, st.elapsed_s
    );
    assert_eq!(
        st.captured + st.bad_frames,
        total as u64,
        "every buffer the camera delivered was taken"
    );
    assert_eq!(
        st.frames + st.dropped,
        st.captured,
        "every captured frame was inferred or dropped for a newer one"
    );
    assert_eq!(st.bad_frames, 0);
    assert!(st.deadline_misses <= st.frames);
    let outages = (total / every) as u64;
    assert_eq!(
        (st.disconnects, st.reconnects, ev.lost as u64),
        (outages, outages, outages),
        "the camera vanished and came back every {every} buffers"
    );
    assert!(viewed > 0, "the slow viewer was served");
    let samples = samples.lock().unwrap();
    assert!(
        samples.len() as u64 == st.frames / sample_every && samples.len() >= 3,
        "{} samples of {} frames",
        samples.len(),
        st.frames
    );
    // After the first sample (allocator and tract warm), memory must not grow.
    let first = samples[0].0;
    let peak = samples.iter().map(|s| s.0).max().unwrap();
    eprintln!(
        "resident memory every {sample_every} frames (MiB): {:?}",
        samples.iter().map(|s| s.0 / (1 << 20)).collect::<Vec<_>>()
    );
    assert!(
        peak - first < 4 << 20,
        "resident memory grew from {first} to {peak} bytes over {total} buffers"
    );
    // No thread may be left behind: the count ends at its lowest and never climbs. One more at
    // a single sampling instant (seen in CI: 10, 10, 11, 10, ...) is a short-lived thread
    // caught alive, not a leak; a leak stays and grows with every outage. The first sample is
    // the warm-up, as for memory: on a loaded machine start-up threads were still exiting
    // there (12, 11, 10, 10, ...).
    let threads: Vec<usize> = samples.iter().map(|s| s.1).collect();
    let least = threads.iter().copied().min().unwrap_or(0);
    assert!(
        threads.last() == Some(&least) && threads[1..].iter().all(|&t| t <= least + 1),
        "edge-depth threads changed during the run: {threads:?}"
    );
    assert_eq!(
        std::fs::read_dir(dir.path().join("snap")).unwrap().count() as u64,
        st.frames / 5000,
        "a snapshot every 5000 frames"
    );
}

#[test]
fn soak_ten_thousand_frames_with_outages_and_a_slow_viewer_in_flat_memory() {
    soak_with_faults(10_000, 200);
}

/// The long soak (about two minutes): `scripts/soak` runs it.
#[test]
#[ignore]
fn soak_hundred_thousand_frames_with_outages_and_a_slow_viewer_in_flat_memory() {
    soak_with_faults(100_000, 1000);
}
