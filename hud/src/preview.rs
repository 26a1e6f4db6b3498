//! `--serve ADDR`: an MJPEG-over-HTTP preview, so a headless board can be watched from a
//! browser. `GET /` is a page showing the stream, `GET /stream` the stream itself
//! (`multipart/x-mixed-replace`, one JPEG part per HUD frame, the format browsers play
//! natively), `GET /frame.jpg` the latest frame alone. `HEAD` gives the same headers without a
//! body; query strings are ignored; other methods get 405.
//!
//! The server only keeps the latest encoded frame; each client sends whatever is newest when it
//! is ready, so a slow client skips frames instead of queueing them, and frames are only encoded
//! while someone watches.
//!
//! Why our own server rather than a crate: three read-only endpoints, no request bodies, no
//! keep-alive. What a server must get right here is the limits, and they fit in this file: a
//! fixed pool of [`POOL_THREADS`] threads started with the server (no thread per connection), a
//! bounded queue of accepted connections ([`MAX_PENDING`], beyond which the acceptor answers 503
//! at once and closes), a request line and header block read with hard byte caps
//! ([`MAX_REQUEST_LINE`], [`MAX_HEADER_BYTES`]) under one overall deadline ([`REQUEST_DEADLINE`],
//! however slowly the bytes trickle in), a cap on streams ([`MAX_STREAMS`], below the pool size so
//! `/` and `/frame.jpg` are still answered while streams run) and a deadline per streamed frame
//! ([`FRAME_WRITE_DEADLINE`]). An async HTTP stack (hyper on tokio) gives the same with an
//! executor, a reactor and far more code on a small ARM board for the sake of three endpoints.
//! The request parser is a pure function over bytes ([`parse_request`]), fuzzed with the others.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use edge_depth_runtime::live::FrameStatus;
use edge_depth_runtime::{Error, Result};
use image::RgbImage;

use crate::HudOutput;

/// Threads serving connections, started with the server: one slowloris client cannot make the
/// process start a thousand threads, and a board's few cores are not the preview's.
pub const POOL_THREADS: usize = 8;
/// Concurrent `/stream` clients: two threads of the pool stay free for `/` and `/frame.jpg`.
pub const MAX_STREAMS: usize = POOL_THREADS - 2;
/// Accepted connections waiting for a pool thread; past this the acceptor answers 503 and closes,
/// so waiting sockets (file descriptors) stay bounded too.
pub const MAX_PENDING: usize = 16;
/// Longest request line (`GET /path HTTP/1.1`): a browser's is well under 1 KiB. Past it: 414.
pub const MAX_REQUEST_LINE: usize = 8 * 1024;
/// Longest header block (all lines after the request line): browsers send 0.5-2 KiB. Past it: 431.
pub const MAX_HEADER_BYTES: usize = 16 * 1024;
/// The whole request (line and headers) must arrive within this, however slowly bytes trickle:
/// a browser sends it in one packet; a client that sends a byte every few seconds is dropped.
pub const REQUEST_DEADLINE: Duration = Duration::from_secs(2);
/// One response (a page, a frame, one part of the stream) must be taken by the client within
/// this; a client that reads slower is dropped instead of holding a pool thread.
pub const FRAME_WRITE_DEADLINE: Duration = Duration::from_secs(10);
/// `/frame.jpg` before the first frame: how long to wait for one before answering 503.
pub const FIRST_FRAME_WAIT: Duration = Duration::from_secs(5);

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
    /// Connections a pool thread is serving.
    clients: AtomicUsize,
    streams: AtomicUsize,
}

impl Shared {
    /// Waits for a frame newer than `seen`; `None` when the server stops or `until` passes.
    fn wait_newer(&self, seen: u64, until: Option<Instant>) -> Option<(u64, Arc<Vec<u8>>)> {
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
            if until.is_some_and(|u| Instant::now() >= u) {
                return None;
            }
            latest = self
                .changed
                .wait_timeout(latest, Duration::from_millis(200))
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
    }

    fn current(&self) -> Option<Arc<Vec<u8>>> {
        self.latest.lock().unwrap_or_else(|p| p.into_inner()).jpeg.clone()
    }
}

pub struct PreviewServer {
    addr: SocketAddr,
    shared: Arc<Shared>,
    threads: Vec<JoinHandle<()>>,
}

impl PreviewServer {
    /// Listens on `addr` (`127.0.0.1:8080`; port 0 picks a free one) and starts the pool.
    pub fn bind(addr: &str) -> Result<Self> {
        let hint = if addr.contains(':') {
            ""
        } else {
            " (ADDR is HOST:PORT, e.g. 127.0.0.1:8080, or 0.0.0.0:8080 for every interface)"
        };
        let listener = TcpListener::bind(addr).map_err(|e| {
            Error::bad_source(format!("--serve {addr}"), format!("cannot listen: {e}{hint}"))
        })?;
        let local = listener.local_addr().map_err(|e| Error::bad_source(addr, e.to_string()))?;
        // Non-blocking accept, polled, so dropping the server can stop the thread.
        listener.set_nonblocking(true).map_err(|e| Error::bad_source(addr, e.to_string()))?;
        let shared = Arc::new(Shared::default());
        let (queue, pending) = sync_channel::<TcpStream>(MAX_PENDING);
        let pending = Arc::new(Mutex::new(pending));
        let spawn = |name: &str, f: Box<dyn FnOnce() + Send>| {
            std::thread::Builder::new().name(name.into()).spawn(f).map_err(|e| {
                Error::bad_source(addr, format!("cannot start the preview threads: {e}"))
            })
        };
        let mut threads = Vec::with_capacity(POOL_THREADS + 1);
        for _ in 0..POOL_THREADS {
            let (shared, pending) = (shared.clone(), pending.clone());
            threads.push(spawn(
                "edge-depth-preview-client",
                Box::new(move || worker(&pending, &shared)),
            )?);
        }
        let acceptor_shared = shared.clone();
        threads.push(spawn(
            "edge-depth-preview",
            Box::new(move || accept_loop(listener, queue, acceptor_shared)),
        )?);
        Ok(PreviewServer { addr: local, shared, threads })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// Clients currently being served.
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
        // The acceptor ends first and drops the queue's sender, which ends the idle workers;
        // busy ones end at their next write or deadline.
        for t in self.threads.drain(..).rev() {
            let _ = t.join();
        }
    }
}

fn accept_loop(listener: TcpListener, queue: SyncSender<TcpStream>, shared: Arc<Shared>) {
    while !shared.stop.load(Ordering::Relaxed) {
        match listener.accept() {
            Ok((stream, _)) => match queue.try_send(stream) {
                Ok(()) => {}
                Err(TrySendError::Full(mut stream) | TrySendError::Disconnected(mut stream)) => {
                    // The answer fits in the socket's send buffer: never blocks the acceptor.
                    let _ = stream.set_nonblocking(true);
                    let _ = stream.write_all(&status_response(503, "Service Unavailable", ""));
                }
            },
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(25))
            }
            Err(_) => std::thread::sleep(Duration::from_millis(100)),
        }
    }
}

fn worker(pending: &Mutex<Receiver<TcpStream>>, shared: &Shared) {
    loop {
        // Holding the lock while waiting is the queue discipline: one idle worker waits, the
        // others wait for the lock. The timeout lets the pool see `stop`.
        let next = {
            let rx = pending.lock().unwrap_or_else(|p| p.into_inner());
            rx.recv_timeout(Duration::from_millis(200))
        };
        match next {
            Ok(stream) => {
                shared.clients.fetch_add(1, Ordering::Relaxed);
                let _ = serve_client(stream, shared);
                shared.clients.fetch_sub(1, Ordering::Relaxed);
            }
            Err(std::sync::mpsc::RecvTimeoutError::Timeout)
                if !shared.stop.load(Ordering::Relaxed) => {}
            Err(_) => return,
        }
    }
}

/// A request the server answers.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Request {
    /// HEAD: the same headers as GET, no body.
    pub head_only: bool,
    /// The path without its query string or fragment.
    pub path: String,
}

/// Why a request is refused, as an HTTP status.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    BadRequest,
    MethodNotAllowed,
    UriTooLong,
    HeadersTooLarge,
    VersionNotSupported,
    /// The client did not send the whole request within [`REQUEST_DEADLINE`].
    Timeout,
}

impl Refusal {
    fn status(self) -> (u16, &'static str) {
        match self {
            Refusal::BadRequest => (400, "Bad Request"),
            Refusal::MethodNotAllowed => (405, "Method Not Allowed"),
            Refusal::UriTooLong => (414, "URI Too Long"),
            Refusal::HeadersTooLarge => (431, "Request Header Fields Too Large"),
            Refusal::VersionNotSupported => (505, "HTTP Version Not Supported"),
            Refusal::Timeout => (408, "Request Timeout"),
        }
    }
}

/// Parses a request line (`GET /stream?x=1 HTTP/1.1`, with or without its line ending).
pub fn parse_request(line: &[u8]) -> std::result::Result<Request, Refusal> {
    if line.len() > MAX_REQUEST_LINE {
        return Err(Refusal::UriTooLong);
    }
    let line =
        std::str::from_utf8(line).map_err(|_| Refusal::BadRequest)?.trim_end_matches(['\r', '\n']);
    let mut parts = line.split(' ');
    let (Some(method), Some(target), Some(version), None) =
        (parts.next(), parts.next(), parts.next(), parts.next())
    else {
        return Err(Refusal::BadRequest);
    };
    if method.is_empty()
        || !method.bytes().all(|b| b.is_ascii_uppercase())
        || !target.starts_with('/')
    {
        return Err(Refusal::BadRequest);
    }
    let Some(minor) = version.strip_prefix("HTTP/1.") else {
        return Err(if version.starts_with("HTTP/") {
            Refusal::VersionNotSupported
        } else {
            Refusal::BadRequest
        });
    };
    if minor.len() != 1 || !minor.bytes().all(|b| b.is_ascii_digit()) {
        return Err(Refusal::BadRequest);
    }
    let head_only = match method {
        "GET" => false,
        "HEAD" => true,
        _ => return Err(Refusal::MethodNotAllowed),
    };
    let path = target.split(['?', '#']).next().unwrap_or("/").to_string();
    Ok(Request { head_only, path })
}

/// A reader that fails with `TimedOut` once `deadline` passes, however the bytes trickle in.
struct DeadlineReader<'a> {
    stream: &'a TcpStream,
    deadline: Instant,
}

impl Read for DeadlineReader<'_> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let left = self.deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Err(std::io::ErrorKind::TimedOut.into());
        }
        self.stream.set_read_timeout(Some(left))?;
        self.stream.read(buf)
    }
}

/// Reads a request line and the header block with their byte caps, within `deadline`.
/// Headers are read only to be skipped: nothing in them changes the answer.
pub fn read_request(reader: &mut impl BufRead) -> std::result::Result<Request, Refusal> {
    let io_refusal = |e: std::io::Error| match e.kind() {
        std::io::ErrorKind::TimedOut | std::io::ErrorKind::WouldBlock => Refusal::Timeout,
        _ => Refusal::BadRequest,
    };
    let mut line = Vec::new();
    let n = reader
        .take(MAX_REQUEST_LINE as u64 + 1)
        .read_until(b'\n', &mut line)
        .map_err(io_refusal)?;
    if !line.ends_with(b"\n") {
        return Err(if n > MAX_REQUEST_LINE { Refusal::UriTooLong } else { Refusal::BadRequest });
    }
    let request = parse_request(&line);
    let mut header_bytes = 0usize;
    loop {
        line.clear();
        let room = MAX_HEADER_BYTES.saturating_sub(header_bytes) as u64;
        let n = reader.take(room + 1).read_until(b'\n', &mut line).map_err(io_refusal)?;
        header_bytes += n;
        if header_bytes > MAX_HEADER_BYTES {
            return Err(Refusal::HeadersTooLarge);
        }
        if !line.ends_with(b"\n") {
            // The connection closed inside the headers.
            return Err(Refusal::BadRequest);
        }
        if line == b"\r\n" || line == b"\n" {
            break;
        }
    }
    request
}

fn status_response(code: u16, reason: &str, extra_headers: &str) -> Vec<u8> {
    format!(
        "HTTP/1.1 {code} {reason}\r\n{extra_headers}Connection: close\r\nContent-Length: 0\r\n\r\n"
    )
    .into_bytes()
}

/// Writes all of `bytes` before `deadline`, or fails with `TimedOut`; gives up early when the
/// server stops, so dropping it never waits for a stalled client's deadline.
fn write_before(
    out: &mut TcpStream,
    bytes: &[u8],
    deadline: Instant,
    stop: &AtomicBool,
) -> std::io::Result<()> {
    let mut rest = bytes;
    while !rest.is_empty() {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() || stop.load(Ordering::Relaxed) {
            return Err(std::io::ErrorKind::TimedOut.into());
        }
        out.set_write_timeout(Some(left.min(Duration::from_millis(250))))?;
        match out.write(rest) {
            Ok(0) => return Err(std::io::ErrorKind::WriteZero.into()),
            Ok(n) => rest = &rest[n..],
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::Interrupted
                        | std::io::ErrorKind::WouldBlock
                        | std::io::ErrorKind::TimedOut
                ) => {}
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

const PAGE: &str = "<!doctype html><title>edge-depth</title><body style=\"margin:0;background:#111\"><img src=\"/stream\" style=\"width:100%\"></body>";

/// Counts a stream while it runs.
struct StreamGuard<'a>(&'a Shared);

impl Drop for StreamGuard<'_> {
    fn drop(&mut self) {
        self.0.streams.fetch_sub(1, Ordering::Relaxed);
    }
}

fn serve_client(mut stream: TcpStream, shared: &Shared) -> std::io::Result<()> {
    stream.set_nonblocking(false)?;
    let request = {
        let deadline = Instant::now() + REQUEST_DEADLINE;
        let mut reader =
            BufReader::with_capacity(1024, DeadlineReader { stream: &stream, deadline });
        read_request(&mut reader)
    };
    let reply_deadline = || Instant::now() + FRAME_WRITE_DEADLINE;
    let request = match request {
        Ok(r) => r,
        Err(refusal) => {
            let (code, reason) = refusal.status();
            let allow =
                if refusal == Refusal::MethodNotAllowed { "Allow: GET, HEAD\r\n" } else { "" };
            return write_before(
                &mut stream,
                &status_response(code, reason, allow),
                reply_deadline(),
                &shared.stop,
            );
        }
    };
    let head_only = request.head_only;
    fn body(head_only: bool, bytes: &[u8]) -> &[u8] {
        if head_only {
            &[]
        } else {
            bytes
        }
    }
    match request.path.as_str() {
        "/" | "/index.html" => {
            let head = format!("HTTP/1.1 200 OK\r\nContent-Type: text/html\r\nContent-Length: {}\r\nConnection: close\r\n\r\n", PAGE.len());
            write_before(
                &mut stream,
                &[head.as_bytes(), body(head_only, PAGE.as_bytes())].concat(),
                reply_deadline(),
                &shared.stop,
            )
        }
        "/frame.jpg" => {
            let jpeg = if request.head_only {
                shared.current()
            } else {
                shared.wait_newer(0, Some(Instant::now() + FIRST_FRAME_WAIT)).map(|(_, j)| j)
            };
            let Some(jpeg) = jpeg else {
                return write_before(
                    &mut stream,
                    &status_response(503, "Service Unavailable", "Retry-After: 1\r\n"),
                    reply_deadline(),
                    &shared.stop,
                );
            };
            let head = format!("HTTP/1.1 200 OK\r\nContent-Type: image/jpeg\r\nContent-Length: {}\r\nConnection: close\r\n\r\n", jpeg.len());
            write_before(
                &mut stream,
                &[head.as_bytes(), body(head_only, &jpeg)].concat(),
                reply_deadline(),
                &shared.stop,
            )
        }
        "/stream" => {
            if shared.streams.fetch_add(1, Ordering::Relaxed) >= MAX_STREAMS {
                shared.streams.fetch_sub(1, Ordering::Relaxed);
                return write_before(
                    &mut stream,
                    &status_response(503, "Service Unavailable", "Retry-After: 5\r\n"),
                    reply_deadline(),
                    &shared.stop,
                );
            }
            let _guard = StreamGuard(shared);
            let head = format!(
                "HTTP/1.1 200 OK\r\nContent-Type: multipart/x-mixed-replace; boundary={BOUNDARY}\r\nCache-Control: no-cache\r\nConnection: close\r\n\r\n"
            );
            write_before(&mut stream, head.as_bytes(), reply_deadline(), &shared.stop)?;
            if request.head_only {
                return Ok(());
            }
            let mut seen = 0;
            while let Some((seq, jpeg)) = shared.wait_newer(seen, None) {
                seen = seq;
                let part = format!(
                    "--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {}\r\n\r\n",
                    jpeg.len()
                );
                write_before(
                    &mut stream,
                    &[part.as_bytes(), &jpeg, b"\r\n"].concat(),
                    reply_deadline(),
                    &shared.stop,
                )?;
            }
            Ok(())
        }
        _ => write_before(
            &mut stream,
            &status_response(404, "Not Found", ""),
            reply_deadline(),
            &shared.stop,
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn request_lines_parse_and_refuse() {
        assert_eq!(
            parse_request(b"GET /stream?x=1 HTTP/1.1\r\n"),
            Ok(Request { head_only: false, path: "/stream".into() })
        );
        assert_eq!(
            parse_request(b"HEAD /frame.jpg#top HTTP/1.0\n"),
            Ok(Request { head_only: true, path: "/frame.jpg".into() })
        );
        for method in ["POST", "PUT", "DELETE", "TRACE", "OPTIONS"] {
            assert_eq!(
                parse_request(format!("{method} / HTTP/1.1").as_bytes()),
                Err(Refusal::MethodNotAllowed),
                "{method}"
            );
        }
        assert_eq!(parse_request(b"GET / HTTP/2.0"), Err(Refusal::VersionNotSupported));
        for bad in [
            &b""[..],
            b"GET",
            b"GET /",
            b"GET  / HTTP/1.1",
            b"get / HTTP/1.1",
            b"GET x HTTP/1.1",
            b"GET / HTTP/1.1 extra",
            b"GET / FTP/1.1",
            b"\xff / HTTP/1.1",
        ] {
            assert_eq!(
                parse_request(bad),
                Err(Refusal::BadRequest),
                "{:?}",
                String::from_utf8_lossy(bad)
            );
        }
        let long = format!("GET /{} HTTP/1.1", "a".repeat(MAX_REQUEST_LINE));
        assert_eq!(parse_request(long.as_bytes()), Err(Refusal::UriTooLong));
    }

    #[test]
    fn row_02_request_reading_is_bounded() {
        use std::io::Cursor;
        // A header line with no newline: refused at the cap, not buffered on.
        let mut endless = Cursor::new(
            [b"GET / HTTP/1.1\r\nX: ".to_vec(), vec![b'a'; 10 * MAX_HEADER_BYTES]].concat(),
        );
        assert_eq!(read_request(&mut endless), Err(Refusal::HeadersTooLarge));
        assert!(
            endless.position() as usize <= 16 + 2 * MAX_HEADER_BYTES,
            "read {} bytes",
            endless.position()
        );
        let mut long_line = Cursor::new(vec![b'G'; 10 * MAX_REQUEST_LINE]);
        assert_eq!(read_request(&mut long_line), Err(Refusal::UriTooLong));
        assert!(long_line.position() as usize <= MAX_REQUEST_LINE + 1);
        let mut ok =
            Cursor::new(b"GET /frame.jpg HTTP/1.1\r\nHost: x\r\nAccept: */*\r\n\r\n".to_vec());
        assert_eq!(
            read_request(&mut ok),
            Ok(Request { head_only: false, path: "/frame.jpg".into() })
        );
        let mut cut = Cursor::new(b"GET / HTTP/1.1\r\nHost: x".to_vec());
        assert_eq!(read_request(&mut cut), Err(Refusal::BadRequest));
    }
}
