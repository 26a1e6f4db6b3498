//! `--serve ADDR`: an MJPEG-over-HTTP preview, so a headless board can be watched from a
//! browser. `GET /` is a page showing the stream, `GET /stream` the stream itself
//! (`multipart/x-mixed-replace`, one JPEG part per HUD frame, the format browsers play
//! natively), `GET /frame.jpg` the latest frame alone.
//!
//! The server only keeps the latest encoded frame; each client thread sends whatever is
//! newest when it is ready, so a slow client skips frames instead of queueing them, and
//! frames are only encoded while someone watches.

use std::io::{BufRead, BufReader, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use edge_depth_runtime::live::FrameStatus;
use edge_depth_runtime::{Error, Result};
use image::RgbImage;

use crate::HudOutput;

const MAX_CLIENTS: usize = 8;
const JPEG_QUALITY: u8 = 80;
const BOUNDARY: &str = "edge-depth-frame";

#[derive(Default)]
struct Latest {
    seq: u64,
    jpeg: Option<Arc<Vec<u8>>>,
}

#[derive(Default)]
struct Shared {
    latest: Mutex<Latest>,
    changed: Condvar,
    stop: AtomicBool,
    clients: AtomicUsize,
}

impl Shared {
    /// Waits for a frame newer than `seen`; `None` when the server stops.
    fn wait_newer(&self, seen: u64) -> Option<(u64, Arc<Vec<u8>>)> {
        let mut latest = self.latest.lock().unwrap_or_else(|p| p.into_inner());
        loop {
            if self.stop.load(Ordering::Relaxed) {
                return None;
            }
            if latest.seq > seen {
                if let Some(j) = &latest.jpeg {
                    return Some((latest.seq, j.clone()));
                }
            }
            latest = self.changed.wait_timeout(latest, Duration::from_millis(200)).unwrap_or_else(|p| p.into_inner()).0;
        }
    }
}

pub struct PreviewServer {
    addr: SocketAddr,
    shared: Arc<Shared>,
    acceptor: Option<JoinHandle<()>>,
}

impl PreviewServer {
    /// Listens on `addr` (`127.0.0.1:8080`; port 0 picks a free one).
    pub fn bind(addr: &str) -> Result<Self> {
        let listener = TcpListener::bind(addr).map_err(|e| Error::bad_source(format!("--serve {addr}"), format!("cannot listen: {e}")))?;
        let local = listener.local_addr().map_err(|e| Error::bad_source(addr, e.to_string()))?;
        // Non-blocking accept, polled, so dropping the server can stop the thread.
        listener.set_nonblocking(true).map_err(|e| Error::bad_source(addr, e.to_string()))?;
        let shared = Arc::new(Shared::default());
        let acceptor = {
            let shared = shared.clone();
            std::thread::Builder::new()
                .name("edge-depth-preview".into())
                .spawn(move || accept_loop(listener, shared))
                .map_err(|e| Error::bad_source(addr, format!("cannot start the preview thread: {e}")))?
        };
        Ok(PreviewServer { addr: local, shared, acceptor: Some(acceptor) })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// Clients currently connected.
    pub fn clients(&self) -> usize {
        self.shared.clients.load(Ordering::Relaxed)
    }

    /// Publishes one JPEG as the latest frame.
    pub fn publish_jpeg(&self, jpeg: Vec<u8>) {
        let mut latest = self.shared.latest.lock().unwrap_or_else(|p| p.into_inner());
        latest.seq += 1;
        latest.jpeg = Some(Arc::new(jpeg));
        self.shared.changed.notify_all();
    }
}

impl HudOutput for PreviewServer {
    fn show(&mut self, hud: &RgbImage, _: &FrameStatus) -> Result<()> {
        // Encoding costs milliseconds per frame: skip it while nobody watches.
        if self.clients() == 0 {
            return Ok(());
        }
        let mut jpeg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, JPEG_QUALITY)
            .encode_image(hud)
            .map_err(|e| Error::bad_frame("preview", format!("JPEG encoding: {e}")))?;
        self.publish_jpeg(jpeg);
        Ok(())
    }
}

impl Drop for PreviewServer {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        self.shared.changed.notify_all();
        if let Some(t) = self.acceptor.take() {
            let _ = t.join();
        }
    }
}

fn accept_loop(listener: TcpListener, shared: Arc<Shared>) {
    while !shared.stop.load(Ordering::Relaxed) {
        match listener.accept() {
            Ok((stream, _)) => {
                let shared = shared.clone();
                let _ = std::thread::Builder::new().name("edge-depth-preview-client".into()).spawn(move || {
                    let _ = serve_client(stream, &shared);
                });
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => std::thread::sleep(Duration::from_millis(25)),
            Err(_) => std::thread::sleep(Duration::from_millis(100)),
        }
    }
}

/// Counts a client while it is connected.
struct ClientGuard<'a>(&'a Shared);

impl Drop for ClientGuard<'_> {
    fn drop(&mut self) {
        self.0.clients.fetch_sub(1, Ordering::Relaxed);
    }
}

const PAGE: &str = "<!doctype html><title>edge-depth</title><body style=\"margin:0;background:#111\"><img src=\"/stream\" style=\"width:100%\"></body>";

fn serve_client(stream: TcpStream, shared: &Shared) -> std::io::Result<()> {
    stream.set_nonblocking(false)?;
    stream.set_read_timeout(Some(Duration::from_secs(5)))?;
    stream.set_write_timeout(Some(Duration::from_secs(5)))?;
    let mut reader = BufReader::new(stream.try_clone()?);
    let mut request = String::new();
    reader.read_line(&mut request)?;
    // Skip the headers; nothing in them changes the answer.
    let mut header = String::new();
    while reader.read_line(&mut header)? > 2 {
        header.clear();
    }
    let mut out = stream;
    let path = request.split_whitespace().nth(1).unwrap_or("");
    if shared.clients.fetch_add(1, Ordering::Relaxed) >= MAX_CLIENTS {
        shared.clients.fetch_sub(1, Ordering::Relaxed);
        return out.write_all(b"HTTP/1.1 503 Service Unavailable\r\nConnection: close\r\nContent-Length: 0\r\n\r\n");
    }
    let _guard = ClientGuard(shared);
    match path {
        "/" | "/index.html" => write!(
            out,
            "HTTP/1.1 200 OK\r\nContent-Type: text/html\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{PAGE}",
            PAGE.len()
        ),
        "/frame.jpg" => {
            let Some((_, jpeg)) = shared.wait_newer(0) else { return Ok(()) };
            write!(out, "HTTP/1.1 200 OK\r\nContent-Type: image/jpeg\r\nContent-Length: {}\r\nConnection: close\r\n\r\n", jpeg.len())?;
            out.write_all(&jpeg)
        }
        "/stream" => {
            write!(
                out,
                "HTTP/1.1 200 OK\r\nContent-Type: multipart/x-mixed-replace; boundary={BOUNDARY}\r\nCache-Control: no-cache\r\nConnection: close\r\n\r\n"
            )?;
            let mut seen = 0;
            while let Some((seq, jpeg)) = shared.wait_newer(seen) {
                seen = seq;
                write!(out, "--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {}\r\n\r\n", jpeg.len())?;
                out.write_all(&jpeg)?;
                out.write_all(b"\r\n")?;
                out.flush()?;
            }
            Ok(())
        }
        _ => out.write_all(b"HTTP/1.1 404 Not Found\r\nConnection: close\r\nContent-Length: 0\r\n\r\n"),
    }
}
