//! The HUD against golden PNGs, and its outputs: framebuffer geometry on a plain file, PNG
//! snapshots, and the MJPEG preview read by a real HTTP client over loopback.
//!
//! Regenerate the goldens after an intended change with `EDGE_DEPTH_BLESS=1`.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use edge_depth_hud::{
    FbGeometry, FramebufferOutput, Hud, HudInfo, HudOutput, Layout, PreviewServer, SnapshotOutput,
};
use edge_depth_runtime::live::FrameStatus;
use edge_depth_runtime::postprocess::DepthMap;
use image::RgbImage;

fn samples() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../samples")
}

fn camera() -> RgbImage {
    let img = image::open(samples().join("chelsea.jpg")).unwrap().to_rgb8();
    image::imageops::resize(&img, 160, 120, image::imageops::FilterType::Triangle)
}

/// A depth map shaped like a road scene: far at the top, near at the bottom, with a nearer
/// square in the middle. Deterministic, unlike a network's output across CPUs.
fn depth() -> DepthMap {
    let (w, h) = (80, 48);
    let inverse = (0..w * h)
        .map(|i| {
            let (x, y) = (i % w, i / w);
            let ground = 0.02 + 0.5 * (y as f32 / h as f32);
            if (30..50).contains(&x) && (14..34).contains(&y) {
                0.8
            } else {
                ground
            }
        })
        .collect();
    DepthMap::new(w, h, inverse).unwrap()
}

fn status(missed: bool) -> FrameStatus {
    FrameStatus {
        latency_ms: if missed { 48.5 } else { 21.3 },
        infer_ms: 18.0,
        budget_ms: Some(33.3),
        missed,
        fps: 29.7,
        frames: 120,
        dropped: 7,
        misses: 2,
    }
}

fn hud(layout: Layout) -> Hud {
    let mut h = Hud::new(HudInfo { model: "tiny.onnx".into(), precision: "fp32".into() }, layout);
    h.pane_width = 160;
    h
}

/// Compares with `tests/golden/NAME`; channels may differ by 2 (image resampling rounds
/// differently across CPUs), no more.
fn assert_golden(name: &str, img: &RgbImage) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden").join(name);
    if std::env::var_os("EDGE_DEPTH_BLESS").is_some() {
        img.save(&path).unwrap();
        eprintln!("wrote {}", path.display());
        return;
    }
    let golden = image::open(&path)
        .unwrap_or_else(|e| panic!("{}: {e} (EDGE_DEPTH_BLESS=1 writes it)", path.display()))
        .to_rgb8();
    assert_eq!(golden.dimensions(), img.dimensions(), "{name}: size");
    let worst = golden
        .as_raw()
        .iter()
        .zip(img.as_raw())
        .map(|(a, b)| (*a as i32 - *b as i32).abs())
        .max()
        .unwrap();
    if worst > 2 {
        let out = std::env::temp_dir().join(format!("actual_{name}"));
        img.save(&out).unwrap();
        panic!(
            "{name} differs from the golden by up to {worst} levels; actual image in {}",
            out.display()
        );
    }
}

#[test]
fn side_by_side_hud_matches_golden() {
    let img = hud(Layout::SideBySide).render(&camera(), &depth(), &status(false));
    assert_eq!(img.dimensions(), (320, 146));
    assert_golden("side_by_side.png", &img);
}

#[test]
fn overlay_hud_with_a_missed_deadline_matches_golden() {
    let img = hud(Layout::Overlay).render(&camera(), &depth(), &status(true));
    assert_eq!(img.dimensions(), (160, 146));
    assert_golden("overlay_miss.png", &img);
}

fn count_colour(img: &RgbImage, top: u32, rgb: [u8; 3]) -> usize {
    img.enumerate_pixels().filter(|(_, y, p)| *y >= top && p.0 == rgb).count()
}

#[test]
fn latency_turns_red_on_a_miss() {
    let h = hud(Layout::SideBySide);
    let ok = h.render(&camera(), &depth(), &status(false));
    let miss = h.render(&camera(), &depth(), &status(true));
    let (green, red) = ([96, 220, 96], [255, 64, 48]);
    assert!(count_colour(&ok, 120, green) > 20 && count_colour(&ok, 120, red) == 0);
    assert!(count_colour(&miss, 120, red) > 20 && count_colour(&miss, 120, green) == 0);
}

#[test]
fn framebuffer_writes_pixels_with_the_device_stride_and_depth() {
    let dir = tempfile::tempdir().unwrap();
    let img = RgbImage::from_fn(20, 10, |x, y| image::Rgb([x as u8 * 10, y as u8 * 20, 200]));
    for (bpp, stride) in [(32u32, 40 * 4 + 24), (24, 40 * 3), (16, 40 * 2 + 8)] {
        let fb = dir.path().join(format!("fb{bpp}"));
        std::fs::write(&fb, vec![0xEEu8; stride * 30]).unwrap();
        let g = FbGeometry { width: 40, height: 30, bits_per_pixel: bpp, stride };
        let mut out = FramebufferOutput::with_geometry(&fb, g).unwrap();
        out.show(&img, &status(false)).unwrap();
        let bytes = std::fs::read(&fb).unwrap();
        assert_eq!(bytes.len(), stride * 30);
        // Centred: image (0,0) lands at screen (10,10); check image pixel (3,4).
        let at = (10 + 4) * stride + (10 + 3) * (bpp as usize / 8);
        let [r, g, b] = img.get_pixel(3, 4).0;
        match bpp {
            32 => assert_eq!(&bytes[at..at + 4], &[b, g, r, 0xFF]),
            24 => assert_eq!(&bytes[at..at + 3], &[b, g, r]),
            _ => {
                let v = u16::from_le_bytes([bytes[at], bytes[at + 1]]);
                assert_eq!(v, ((r as u16 >> 3) << 11) | ((g as u16 >> 2) << 5) | (b as u16 >> 3));
            }
        }
        // Outside the image the screen is cleared to black.
        assert_eq!(bytes[0], 0);
    }
}

#[test]
fn framebuffer_of_another_depth_or_bad_geometry_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let fb = dir.path().join("fb0");
    std::fs::write(&fb, vec![0u8; 64 * 64]).unwrap();
    let err = FramebufferOutput::with_geometry(
        &fb,
        FbGeometry { width: 64, height: 64, bits_per_pixel: 8, stride: 64 },
    )
    .err()
    .unwrap()
    .to_string();
    assert!(err.contains("fb0") && err.contains("8 bits per pixel"), "{err}");
    let err = FramebufferOutput::with_geometry(
        &fb,
        FbGeometry { width: 64, height: 64, bits_per_pixel: 32, stride: 64 },
    )
    .err()
    .unwrap()
    .to_string();
    assert!(err.contains("stride") && err.contains("256"), "{err}");

    // Geometry from a sysfs-style folder, and a device without one.
    let sys = dir.path().join("sys");
    std::fs::create_dir(&sys).unwrap();
    std::fs::write(sys.join("virtual_size"), "800,480\n").unwrap();
    std::fs::write(sys.join("bits_per_pixel"), "16\n").unwrap();
    std::fs::write(sys.join("stride"), "1600\n").unwrap();
    let g = FbGeometry::from_sysfs_dir(&fb, &sys).unwrap();
    assert_eq!(g, FbGeometry { width: 800, height: 480, bits_per_pixel: 16, stride: 1600 });
    let err = FramebufferOutput::open(dir.path().join("fb9")).err().unwrap().to_string();
    assert!(err.contains("fb9") && err.contains("not a framebuffer"), "{err}");
}

#[test]
fn snapshots_every_n_frames_are_written_atomically() {
    let dir = tempfile::tempdir().unwrap();
    let mut out = SnapshotOutput::new(dir.path().join("snaps"), 3).unwrap();
    let img = RgbImage::new(8, 4);
    for frames in 1..=7 {
        out.show(&img, &FrameStatus { frames, ..status(false) }).unwrap();
    }
    let mut names: Vec<String> = std::fs::read_dir(dir.path().join("snaps"))
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    names.sort();
    assert_eq!(names, ["hud_000003.png", "hud_000006.png"]);
    assert!(SnapshotOutput::new(dir.path(), 0).is_err());
}

/// Reads one multipart part's JPEG from a lazy response.
fn next_part(body: &mut impl Iterator<Item = Result<(u8, usize), minreq::Error>>) -> Vec<u8> {
    let mut head = Vec::new();
    while !head.ends_with(b"\r\n\r\n") {
        head.push(
            body.next().expect("stream ended in part headers").expect("reading the stream").0,
        );
    }
    let head = String::from_utf8_lossy(&head).to_ascii_lowercase();
    assert!(
        head.contains("--edge-depth-frame") && head.contains("content-type: image/jpeg"),
        "{head}"
    );
    let len: usize = head
        .lines()
        .find_map(|l| l.strip_prefix("content-length:"))
        .expect("content-length")
        .trim()
        .parse()
        .unwrap();
    (0..len).map(|_| body.next().unwrap().unwrap().0).collect()
}

#[test]
fn preview_streams_hud_frames_as_mjpeg_over_http() {
    let mut server = PreviewServer::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}", server.local_addr());
    let img = hud(Layout::SideBySide).render(&camera(), &depth(), &status(false));

    let client = {
        let url = url.clone();
        std::thread::spawn(move || {
            let mut resp =
                minreq::get(format!("{url}/stream")).with_timeout(20).send_lazy().unwrap();
            assert_eq!(resp.status_code, 200);
            let ctype = resp.headers.get("content-type").cloned().unwrap_or_default();
            assert!(ctype.starts_with("multipart/x-mixed-replace"), "{ctype}");
            let first = next_part(&mut resp);
            let second = next_part(&mut resp);
            (first, second)
        })
    };
    // Publish frames until the client has read two (bounded: 20 s at most).
    let deadline = Instant::now() + Duration::from_secs(20);
    while !client.is_finished() && Instant::now() < deadline {
        server.show(&img, &status(false)).unwrap();
        std::thread::sleep(Duration::from_millis(20));
    }
    let (first, second) = client.join().unwrap();
    for jpeg in [first, second] {
        let decoded =
            image::load_from_memory_with_format(&jpeg, image::ImageFormat::Jpeg).unwrap().to_rgb8();
        assert_eq!(decoded.dimensions(), img.dimensions());
    }

    let page = minreq::get(format!("{url}/")).with_timeout(10).send().unwrap();
    assert!(page.as_str().unwrap().contains("/stream"));
    let single = minreq::get(format!("{url}/frame.jpg")).with_timeout(10).send().unwrap();
    assert_eq!(single.headers.get("content-type").map(String::as_str), Some("image/jpeg"));
    assert_eq!(image::load_from_memory(single.as_bytes()).unwrap().width(), 320);
    assert_eq!(
        minreq::get(format!("{url}/nope")).with_timeout(10).send().unwrap().status_code,
        404
    );
}

#[test]
fn preview_on_a_taken_address_names_it() {
    let first = PreviewServer::bind("127.0.0.1:0").unwrap();
    let addr = first.local_addr().to_string();
    let err = PreviewServer::bind(&addr).err().unwrap().to_string();
    assert!(err.contains(&addr) && err.contains("cannot listen"), "{err}");
}

/// One raw HTTP exchange: sends `request`, reads until the server closes (bounded: 10 s).
/// Returns (status line, header block lower-cased, body).
fn raw_http(addr: std::net::SocketAddr, request: &str) -> (String, String, Vec<u8>) {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    s.write_all(request.as_bytes()).unwrap();
    let mut all = Vec::new();
    let _ = s.read_to_end(&mut all);
    let split = all.windows(4).position(|w| w == b"\r\n\r\n").map_or(all.len(), |p| p + 4);
    let head = String::from_utf8_lossy(&all[..split]).into_owned();
    let status = head.lines().next().unwrap_or("").to_owned();
    (status, head.to_ascii_lowercase(), all[split.min(all.len())..].to_vec())
}

/// Reads a response's status line and headers only (for streams, which do not end).
fn stream_status(s: &mut std::net::TcpStream) -> String {
    use std::io::Read;
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let mut head = Vec::new();
    let mut byte = [0u8];
    while !head.ends_with(b"\r\n\r\n") && head.len() < 4096 {
        match s.read(&mut byte) {
            Ok(1) => head.push(byte[0]),
            _ => break,
        }
    }
    String::from_utf8_lossy(&head).lines().next().unwrap_or("").to_owned()
}

/// Row 16: the stream cap answered every path with 503; other methods got 200 and the page;
/// HEAD got a body; `/stream?x=1` was a 404.
#[test]
fn row_16_status_codes_methods_head_queries_and_the_stream_cap() {
    use std::io::Write;
    use std::sync::atomic::{AtomicBool, Ordering};
    let server =
        std::sync::Arc::new(std::sync::Mutex::new(PreviewServer::bind("127.0.0.1:0").unwrap()));
    let addr = server.lock().unwrap().local_addr();
    let publishing = std::sync::Arc::new(AtomicBool::new(true));
    let publisher = {
        let (server, publishing) = (server.clone(), publishing.clone());
        std::thread::spawn(move || {
            let img = hud(Layout::SideBySide).render(&camera(), &depth(), &status(false));
            let mut jpeg = Vec::new();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 80)
                .encode_image(&img)
                .unwrap();
            while publishing.load(Ordering::Relaxed) {
                server.lock().unwrap().publish_jpeg(jpeg.clone());
                std::thread::sleep(Duration::from_millis(50));
            }
        })
    };
    for method in ["POST", "PUT", "DELETE", "TRACE", "PATCH"] {
        let (status, head, body) =
            raw_http(addr, &format!("{method} / HTTP/1.1\r\nHost: x\r\nContent-Length: 0\r\n\r\n"));
        assert!(status.starts_with("HTTP/1.1 405"), "{method}: {status}");
        assert!(head.contains("allow: get, head") && body.is_empty(), "{method}: {head}");
    }
    let (status, head, body) = raw_http(addr, "HEAD / HTTP/1.1\r\nHost: x\r\n\r\n");
    assert!(
        status.starts_with("HTTP/1.1 200")
            && head.contains("content-type: text/html")
            && body.is_empty(),
        "{status} {head} {} bytes",
        body.len()
    );
    // GET waits for the publisher's first frame; HEAD then describes it.
    assert_eq!(
        minreq::get(format!("http://{addr}/frame.jpg"))
            .with_timeout(10)
            .send()
            .unwrap()
            .status_code,
        200
    );
    let (status, head, body) = raw_http(addr, "HEAD /frame.jpg?t=1 HTTP/1.1\r\n\r\n");
    assert!(
        status.starts_with("HTTP/1.1 200") && head.contains("image/jpeg") && body.is_empty(),
        "{status}"
    );
    let (status, _, body) = raw_http(addr, "GET /index.html?from=bookmark HTTP/1.0\r\n\r\n");
    assert!(
        status.starts_with("HTTP/1.1 200") && String::from_utf8_lossy(&body).contains("/stream"),
        "{status}"
    );
    let (status, _, _) = raw_http(addr, "GET /nope?x HTTP/1.1\r\n\r\n");
    assert!(status.starts_with("HTTP/1.1 404"), "{status}");
    let (status, _, _) = raw_http(addr, "GET / HTTP/3\r\n\r\n");
    assert!(status.starts_with("HTTP/1.1 505"), "{status}");
    let (status, _, _) = raw_http(addr, "nonsense\r\n\r\n");
    assert!(status.starts_with("HTTP/1.1 400"), "{status}");

    // 50 stream clients: MAX_STREAMS play, the rest get 503; the page and single frames still work.
    let mut streams = Vec::new();
    for _ in 0..50 {
        let mut s = std::net::TcpStream::connect(addr).unwrap();
        s.write_all(b"GET /stream?x=1 HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
        streams.push(s);
    }
    let statuses: Vec<String> = streams.iter_mut().map(stream_status).collect();
    let playing = statuses.iter().filter(|s| s.starts_with("HTTP/1.1 200")).count();
    let refused = statuses.iter().filter(|s| s.starts_with("HTTP/1.1 503")).count();
    assert_eq!(
        (playing, refused),
        (edge_depth_hud::preview::MAX_STREAMS, 50 - edge_depth_hud::preview::MAX_STREAMS),
        "{statuses:?}"
    );
    let page = minreq::get(format!("http://{addr}/")).with_timeout(10).send().unwrap();
    assert_eq!(page.status_code, 200);
    let frame = minreq::get(format!("http://{addr}/frame.jpg")).with_timeout(10).send().unwrap();
    assert_eq!(frame.status_code, 200);
    assert!(image::load_from_memory(frame.as_bytes()).is_ok());
    drop(streams);
    publishing.store(false, Ordering::Relaxed);
    publisher.join().unwrap();
}
