//! YUV4MPEG2 (`.y4m`) streams: the raw-video format `ffmpeg -f yuv4mpegpipe` and most camera
//! tools can pipe, so a live camera can feed the pipeline through stdin without a video decoder.
//!
//! The stream is one ASCII header line (`YUV4MPEG2 W.. H.. F.. I.. A.. C.. X..`) then, per
//! frame, a `FRAME[ params]` line and the planar Y, Cb, Cr data. Frames are read one at a time
//! into a reused buffer: stdin may never end, so nothing ever reads "the whole stream".

use std::io::{BufRead, Read};

use image::RgbImage;

use super::colour::{Bt601, Range};
use super::FrameSource;
use crate::{Error, Frame, Result};

/// Longest header line accepted. Real headers are well under 100 bytes; the limit only stops a
/// non-Y4M stream without newlines from being buffered forever.
const HEADER_LINE_MAX: u64 = 64 * 1024;
/// Longest `FRAME ...` line accepted, for the same reason.
const FRAME_LINE_MAX: u64 = 4 * 1024;
/// Largest width or height accepted; guards the frame-size arithmetic against absurd headers.
const MAX_DIMENSION: usize = 1 << 15;
/// Length of the shortest frame header, `FRAME\n`.
const FRAME_TAG_LEN: usize = 6;

/// Chroma subsampling of a Y4M stream. Only 8-bit samples are supported.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Y4mChroma {
    /// 4:2:0 (`C420jpeg`, `C420paldv`, `C420mpeg2`, `C420`; the default when `C` is absent).
    C420,
    /// 4:2:2 (`C422`): half-width chroma planes.
    C422,
    /// 4:4:4 (`C444`): full-size chroma planes.
    C444,
    /// Luma only (`Cmono`): rendered as grey.
    Mono,
}

impl Y4mChroma {
    /// (horizontal, vertical) chroma subsampling shifts.
    fn shifts(self) -> (u32, u32) {
        match self {
            Y4mChroma::C420 => (1, 1),
            Y4mChroma::C422 => (1, 0),
            Y4mChroma::C444 | Y4mChroma::Mono => (0, 0),
        }
    }
}

/// The parsed stream header.
#[derive(Debug, Clone, PartialEq)]
pub struct Y4mHeader {
    pub width: usize,
    pub height: usize,
    pub chroma: Y4mChroma,
    /// `XCOLORRANGE=FULL`: samples use 0..=255 instead of the default studio range 16..=235.
    pub full_range: bool,
    /// `F` as (numerator, denominator), when given.
    pub frame_rate: Option<(u32, u32)>,
}

impl Y4mHeader {
    /// Parses the header line (without its newline). The error is the reason, without a name.
    pub fn parse(line: &[u8]) -> std::result::Result<Self, String> {
        let text = std::str::from_utf8(line)
            .ok()
            .filter(|t| t.is_ascii())
            .ok_or_else(|| "header is not ASCII text".to_string())?;
        let mut tokens = text.split(' ').filter(|t| !t.is_empty());
        if tokens.next() != Some("YUV4MPEG2") {
            return Err("not a Y4M stream: header does not start with 'YUV4MPEG2'".into());
        }
        let (mut width, mut height, mut chroma, mut full_range, mut frame_rate) =
            (None, None, None, false, None);
        for token in tokens {
            let (tag, value) = token.split_at(1);
            match tag {
                "W" => width = Some(parse_dimension("W (width)", value)?),
                "H" => height = Some(parse_dimension("H (height)", value)?),
                "C" => chroma = Some(parse_chroma(value)?),
                "F" => frame_rate = parse_ratio(value),
                "X" => match value {
                    "COLORRANGE=FULL" => full_range = true,
                    "COLORRANGE=LIMITED" => full_range = false,
                    // Other X parameters are application extensions; the spec says to ignore them.
                    _ => {}
                },
                // Interlacing (I) and pixel aspect (A) do not change how samples are laid out;
                // unknown tags are ignored for forward compatibility, as the format intends.
                _ => {}
            }
        }
        let width = width.ok_or("header has no W (width) parameter")?;
        let height = height.ok_or("header has no H (height) parameter")?;
        Ok(Y4mHeader {
            width,
            height,
            chroma: chroma.unwrap_or(Y4mChroma::C420),
            full_range,
            frame_rate,
        })
    }

    /// Chroma plane size (width, height); (0, 0) for mono.
    pub fn chroma_size(&self) -> (usize, usize) {
        match self.chroma {
            Y4mChroma::Mono => (0, 0),
            c => {
                let (sx, sy) = c.shifts();
                (self.width.div_ceil(1 << sx), self.height.div_ceil(1 << sy))
            }
        }
    }

    /// Bytes of planar data per frame (after the `FRAME` line).
    pub fn frame_bytes(&self) -> usize {
        let (cw, ch) = self.chroma_size();
        // With dimensions capped at 2^15 this only overflows a 32-bit usize; a saturated size
        // then fails as a truncated frame instead of wrapping around.
        (self.width * self.height).saturating_add((cw * ch).saturating_mul(2))
    }
}

fn parse_dimension(what: &str, value: &str) -> std::result::Result<usize, String> {
    match value.parse::<usize>() {
        Ok(v) if (1..=MAX_DIMENSION).contains(&v) => Ok(v),
        Ok(v) => Err(format!("{what} = {v} is out of range 1..={MAX_DIMENSION}")),
        Err(_) => Err(format!("{what} = '{value}' is not a number")),
    }
}

fn parse_ratio(value: &str) -> Option<(u32, u32)> {
    let (n, d) = value.split_once(':')?;
    Some((n.parse().ok()?, d.parse().ok()?))
}

fn parse_chroma(value: &str) -> std::result::Result<Y4mChroma, String> {
    match value {
        "420jpeg" | "420paldv" | "420mpeg2" | "420" => return Ok(Y4mChroma::C420),
        "422" => return Ok(Y4mChroma::C422),
        "444" => return Ok(Y4mChroma::C444),
        "mono" => return Ok(Y4mChroma::Mono),
        _ => {}
    }
    // High bit depth variants are spelt C420p10, C444p12, Cmono16, ...
    let deep = value.split_once('p').is_some_and(|(_, bits)| bits.parse::<u32>().is_ok())
        || value.strip_prefix("mono").is_some_and(|bits| bits.parse::<u32>().is_ok());
    if deep {
        return Err(format!(
            "colour space C{value} has more than 8 bits per sample; only 8-bit Y4M is supported"
        ));
    }
    Err(format!(
        "unsupported colour space C{value} (supported: C420jpeg, C420paldv, C420mpeg2, C420, C422, C444, Cmono)"
    ))
}

/// Reads a Y4M stream frame by frame. Frames are named `frame_000000`, `frame_000001`, ...
pub struct Y4mSource<R> {
    reader: R,
    name: String,
    header: Y4mHeader,
    next_index: usize,
    /// Set after the end or an unrecoverable error: every later call returns `None`.
    done: bool,
    buf: Vec<u8>,
    /// Total stream length when it is a file, for [`FrameSource::len_hint`].
    stream_size: Option<u64>,
    consumed: u64,
    /// Resynchronising after garbage consumed the next frame's `FRAME` line already.
    frame_line_read: bool,
    /// Bytes of garbage skipped between frames, over the whole stream.
    pub skipped_bytes: u64,
}

impl<R: BufRead> Y4mSource<R> {
    /// Reads and checks the header. `name` (file path or `<stdin>`) is used in every error.
    pub fn new(mut reader: R, name: impl Into<String>) -> Result<Self> {
        let name = name.into();
        let mut line = Vec::new();
        (&mut reader)
            .take(HEADER_LINE_MAX)
            .read_until(b'\n', &mut line)
            .map_err(|e| Error::bad_source(&name, format!("cannot read Y4M header: {e}")))?;
        let consumed = line.len() as u64;
        if line.last() != Some(&b'\n') {
            let reason = if line.is_empty() {
                "empty stream, expected a Y4M header".to_string()
            } else if line.len() as u64 >= HEADER_LINE_MAX {
                format!("Y4M header line longer than {HEADER_LINE_MAX} bytes")
            } else if !line.starts_with(b"YUV4MPEG2") {
                "not a Y4M stream: header does not start with 'YUV4MPEG2'".to_string()
            } else {
                format!("stream ends inside the Y4M header (after {} bytes)", line.len())
            };
            return Err(Error::bad_source(name, reason));
        }
        line.pop();
        let header = Y4mHeader::parse(&line).map_err(|reason| Error::bad_source(&name, reason))?;
        Ok(Y4mSource {
            reader,
            name,
            header,
            next_index: 0,
            done: false,
            buf: Vec::new(),
            stream_size: None,
            consumed,
            frame_line_read: false,
            skipped_bytes: 0,
        })
    }

    /// Tells the source the stream's total length (a file's size) so it can estimate how many
    /// frames remain.
    pub fn with_stream_size(mut self, bytes: u64) -> Self {
        self.stream_size = Some(bytes);
        self
    }

    pub fn header(&self) -> &Y4mHeader {
        &self.header
    }

    fn fail(&mut self, index: usize, reason: String) -> Option<Result<Frame>> {
        self.done = true;
        Some(Err(Error::bad_frame(
            &self.name,
            format!("frame {index} (frame_{index:06}): {reason}"),
        )))
    }

    /// After bytes that are not a `FRAME` line: skips to just past the next `FRAME` marker's
    /// line, looking first in `line` (the bytes already read) and then in the stream. Returns the
    /// bytes skipped, or `None` when the stream ends first. Constant memory, however long the
    /// garbage: the MJPEG reader resynchronises on SOI the same way.
    fn resync(&mut self, line: &[u8]) -> std::io::Result<Option<u64>> {
        const MARKER: &[u8] = b"FRAME";
        // `matched` bytes of MARKER seen; then the byte after it must be ' ' or '\n'.
        let mut matched = 0usize;
        let mut examined = 0u64;
        let mut step = |b: u8| -> bool {
            examined += 1;
            if matched == MARKER.len() {
                if b == b' ' || b == b'\n' {
                    return true;
                }
                matched = 0;
            }
            if b == MARKER[matched] {
                matched += 1;
            } else {
                matched = usize::from(b == MARKER[0]);
            }
            false
        };
        // Bytes before the marker: all examined but the marker and the byte after it.
        let before_marker = |examined: u64| examined - MARKER.len() as u64 - 1;
        for &b in line {
            if step(b) {
                // The rest of `line` is this FRAME line's parameters, up to its end; a line cut at
                // FRAME_LINE_MAX continues in the stream.
                if b == b' ' && line.last() != Some(&b'\n') {
                    let mut rest = Vec::new();
                    let n = (&mut self.reader).take(FRAME_LINE_MAX).read_until(b'\n', &mut rest)?;
                    self.consumed += n as u64;
                }
                return Ok(Some(before_marker(examined)));
            }
        }
        loop {
            let buf = self.reader.fill_buf()?;
            if buf.is_empty() {
                return Ok(None);
            }
            let n = buf.len();
            let found = buf.iter().position(|&b| step(b));
            let Some(i) = found else {
                self.reader.consume(n);
                self.consumed += n as u64;
                continue;
            };
            let after = buf[i];
            self.reader.consume(i + 1);
            self.consumed += i as u64 + 1;
            if after == b' ' {
                // Frame parameters up to the line's end.
                let mut rest = Vec::new();
                let n = (&mut self.reader).take(FRAME_LINE_MAX).read_until(b'\n', &mut rest)?;
                self.consumed += n as u64;
            }
            return Ok(Some(before_marker(examined)));
        }
    }

    fn read_frame(&mut self) -> Option<Result<Frame>> {
        let index = self.next_index;
        let need = self.header.frame_bytes();
        if std::mem::take(&mut self.frame_line_read) {
            return self.read_frame_data(index, need);
        }

        let mut line = Vec::new();
        match (&mut self.reader).take(FRAME_LINE_MAX).read_until(b'\n', &mut line) {
            Ok(0) => {
                // A clean end: the previous frame was the last one.
                self.done = true;
                return None;
            }
            Ok(n) => self.consumed += n as u64,
            Err(e) => return self.fail(index, format!("read error: {e}")),
        }
        let is_frame_line = line.starts_with(b"FRAME") && matches!(line.get(5), Some(b' ' | b'\n'));
        // A long run of garbage is cut at FRAME_LINE_MAX: resynchronised on below, not fatal.
        if line.last() != Some(&b'\n') && (is_frame_line || (line.len() as u64) < FRAME_LINE_MAX) {
            if line.len() as u64 >= FRAME_LINE_MAX {
                return self.fail(index, format!("FRAME line longer than {FRAME_LINE_MAX} bytes"));
            }
            let missing = (FRAME_TAG_LEN + need).saturating_sub(line.len());
            return self.fail(
                index,
                format!("truncated: stream ends inside the FRAME header, at least {missing} bytes missing"),
            );
        }
        if !is_frame_line {
            let shown: String =
                String::from_utf8_lossy(&line[..line.len().min(16)]).escape_debug().collect();
            return match self.resync(&line) {
                Ok(Some(skipped)) => {
                    // Garbage between frames (a glitching pipe): one bad frame, then the next
                    // FRAME marker's frame as usual.
                    self.skipped_bytes += skipped;
                    self.frame_line_read = true;
                    Some(Err(Error::bad_frame(
                        &self.name,
                        format!("before frame {index} (frame_{index:06}): expected a 'FRAME' header, found \"{shown}\"; skipped {skipped} bytes to the next FRAME marker"),
                    )))
                }
                Ok(None) => self.fail(
                    index,
                    format!(
                        "expected a 'FRAME' header, found \"{shown}\", and no FRAME marker follows"
                    ),
                ),
                Err(e) => self.fail(index, format!("read error: {e}")),
            };
        }
        self.read_frame_data(index, need)
    }

    fn read_frame_data(&mut self, index: usize, need: usize) -> Option<Result<Frame>> {
        // Read through `take` rather than into a pre-sized buffer: the buffer then only grows as
        // data arrives, so an absurd header on a short stream cannot allocate gigabytes.
        self.buf.clear();
        let got = match (&mut self.reader).take(need as u64).read_to_end(&mut self.buf) {
            Ok(got) => got,
            Err(e) => return self.fail(index, format!("read error: {e}")),
        };
        self.consumed += got as u64;
        if got < need {
            return self.fail(
                index,
                format!(
                    "truncated: got {got} of {need} bytes of frame data, {} bytes missing",
                    need - got
                ),
            );
        }
        self.next_index += 1;
        let rgb = yuv_to_rgb(&self.header, &self.buf);
        Some(Ok(Frame { index, name: format!("frame_{index:06}"), rgb }))
    }
}

impl<R: BufRead> FrameSource for Y4mSource<R> {
    fn next_frame(&mut self) -> Option<Result<Frame>> {
        if self.done {
            return None;
        }
        self.read_frame()
    }

    fn len_hint(&self) -> Option<usize> {
        if self.done {
            return Some(0);
        }
        let left = self.stream_size?.saturating_sub(self.consumed);
        // Assumes parameter-less `FRAME\n` lines, which is what every common writer emits.
        let per_frame = (FRAME_TAG_LEN + self.header.frame_bytes()) as u64;
        usize::try_from(left / per_frame).ok()
    }

    fn describe(&self) -> String {
        let h = &self.header;
        format!(
            "Y4M {} ({}x{}, {:?}, {} range)",
            self.name,
            h.width,
            h.height,
            h.chroma,
            if h.full_range { "full" } else { "limited" }
        )
    }
}

/// BT.601 luma weights. MonoFormer's training data (KITTI etc.) is sRGB from SD-era pipelines;
/// Y4M writers such as ffmpeg default to BT.601 for untagged streams, so that is the matrix.
/// Converts one frame of planar data (length checked by the caller) to RGB.
///
/// Chroma is upsampled by replication (nearest sample). The 4:2:0 variants differ only in
/// chroma siting, a quarter-pixel shift of colour that does not matter for depth estimation.
fn yuv_to_rgb(h: &Y4mHeader, data: &[u8]) -> RgbImage {
    let (w, ht) = (h.width, h.height);
    let (cw, ch) = h.chroma_size();
    let (sx, sy) = h.chroma.shifts();
    let luma = &data[..w * ht];
    let (cb, cr) = data[w * ht..].split_at(cw * ch);
    let m = Bt601::new(if h.full_range { Range::Full } else { Range::Limited });
    let mut out = Vec::with_capacity(w * ht * 3);
    for y in 0..ht {
        let crow = (y >> sy) * cw;
        for x in 0..w {
            let (u, v) = if h.chroma == Y4mChroma::Mono {
                (128, 128)
            } else {
                let i = crow + (x >> sx);
                (cb[i], cr[i])
            };
            out.extend_from_slice(&m.rgb(luma[y * w + x], u, v));
        }
    }
    // The buffer has exactly w*h*3 bytes, so from_raw cannot fail; fall back to black anyway.
    RgbImage::from_raw(w as u32, ht as u32, out)
        .unwrap_or_else(|| RgbImage::new(w as u32, ht as u32))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::source::test_util::pattern;
    use image::Rgb;
    use std::io::Cursor;

    /// The forward BT.601 transform, written independently of the decoder's matrix.
    fn rgb_to_yuv(p: Rgb<u8>, full: bool) -> [f32; 3] {
        let [r, g, b] = p.0.map(|c| c as f32 / 255.0);
        let y = 0.299 * r + 0.587 * g + 0.114 * b;
        let pb = (b - y) / 1.772; // in -0.5..0.5
        let pr = (r - y) / 1.402;
        if full {
            [255.0 * y, 128.0 + 255.0 * pb, 128.0 + 255.0 * pr]
        } else {
            [16.0 + 219.0 * y, 128.0 + 224.0 * pb, 128.0 + 224.0 * pr]
        }
    }

    fn q(v: f32) -> u8 {
        v.round().clamp(0.0, 255.0) as u8
    }

    /// Encodes `img` as planar Y4M data; chroma is the average of each subsampled block.
    fn encode_frame(img: &RgbImage, chroma: Y4mChroma, full: bool) -> Vec<u8> {
        let (w, h) = (img.width() as usize, img.height() as usize);
        let hdr = Y4mHeader { width: w, height: h, chroma, full_range: full, frame_rate: None };
        let (cw, ch) = hdr.chroma_size();
        let (sx, sy) = chroma.shifts();
        let mut y_plane = Vec::new();
        for y in 0..h {
            for x in 0..w {
                y_plane.push(q(rgb_to_yuv(*img.get_pixel(x as u32, y as u32), full)[0]));
            }
        }
        let (mut u_plane, mut v_plane) = (Vec::new(), Vec::new());
        for cy in 0..ch {
            for cx in 0..cw {
                let (mut su, mut sv, mut n) = (0.0, 0.0, 0.0);
                for y in (cy << sy)..((cy + 1) << sy).min(h) {
                    for x in (cx << sx)..((cx + 1) << sx).min(w) {
                        let yuv = rgb_to_yuv(*img.get_pixel(x as u32, y as u32), full);
                        su += yuv[1];
                        sv += yuv[2];
                        n += 1.0;
                    }
                }
                u_plane.push(q(su / n));
                v_plane.push(q(sv / n));
            }
        }
        [y_plane, u_plane, v_plane].concat()
    }

    fn stream(header: &str, frames: &[Vec<u8>]) -> Vec<u8> {
        let mut out = format!("{header}\n").into_bytes();
        for f in frames {
            out.extend_from_slice(b"FRAME\n");
            out.extend_from_slice(f);
        }
        out
    }

    /// An image whose colour is constant over 2x2 blocks, so 4:2:0 loses nothing.
    fn blocky(w: u32, h: u32) -> RgbImage {
        let base = pattern(w, h, 7);
        RgbImage::from_fn(w, h, |x, y| *base.get_pixel(x & !1, y & !1))
    }

    fn assert_close(a: &RgbImage, b: &RgbImage, tol: i32) {
        assert_eq!(a.dimensions(), b.dimensions());
        for (x, y, p) in a.enumerate_pixels() {
            let o = b.get_pixel(x, y);
            for c in 0..3 {
                let d = (p[c] as i32 - o[c] as i32).abs();
                assert!(d <= tol, "pixel ({x},{y}) channel {c}: {:?} vs {:?}", p.0, o.0);
            }
        }
    }

    fn collect(mut src: impl FrameSource) -> Vec<Result<Frame>> {
        std::iter::from_fn(|| src.next_frame()).take(100).collect()
    }

    #[test]
    fn source_y4m_round_trip_all_chroma_formats() {
        let img = blocky(10, 6);
        for (tag, chroma) in [
            ("C444", Y4mChroma::C444),
            ("C422", Y4mChroma::C422),
            ("C420jpeg", Y4mChroma::C420),
            ("C420mpeg2", Y4mChroma::C420),
            ("C420paldv", Y4mChroma::C420),
            ("C420", Y4mChroma::C420),
            ("", Y4mChroma::C420),
        ] {
            for full in [false, true] {
                let header = format!(
                    "YUV4MPEG2 W10 H6 F30000:1001 It A1:1 {tag} XYSCSS=420JPEG{}",
                    if full { " XCOLORRANGE=FULL" } else { "" }
                );
                let frame = encode_frame(&img, chroma, full);
                let bytes = stream(&header, &[frame.clone(), frame]);
                let src = Y4mSource::new(Cursor::new(bytes), "cam.y4m").unwrap();
                assert_eq!(src.header().chroma, chroma);
                assert_eq!(src.header().full_range, full);
                assert_eq!(src.header().frame_rate, Some((30000, 1001)));
                let frames = collect(src);
                assert_eq!(frames.len(), 2, "{header}");
                for (i, f) in frames.iter().enumerate() {
                    let f = f.as_ref().unwrap();
                    assert_eq!(f.index, i);
                    assert_eq!(f.name, format!("frame_{i:06}"));
                    // Limited range quantises more coarsely (219 levels), hence a little slack.
                    assert_close(&f.rgb, &img, 3);
                }
            }
        }
    }

    #[test]
    fn source_y4m_odd_size_420_and_mono() {
        // Odd sizes round the chroma planes up.
        let img = blocky(7, 5);
        let hdr = Y4mHeader {
            width: 7,
            height: 5,
            chroma: Y4mChroma::C420,
            full_range: false,
            frame_rate: None,
        };
        assert_eq!(hdr.chroma_size(), (4, 3));
        assert_eq!(hdr.frame_bytes(), 35 + 2 * 12);
        let bytes =
            stream("YUV4MPEG2 W7 H5 C420jpeg", &[encode_frame(&img, Y4mChroma::C420, false)]);
        let frames = collect(Y4mSource::new(Cursor::new(bytes), "odd").unwrap());
        assert_close(&frames[0].as_ref().unwrap().rgb, &img, 3);

        let grey = RgbImage::from_fn(6, 4, |x, y| {
            let v = (x * 40 + y * 5) as u8;
            Rgb([v, v, v])
        });
        let luma: Vec<u8> = grey.pixels().map(|p| q(rgb_to_yuv(*p, false)[0])).collect();
        let bytes = stream("YUV4MPEG2 W6 H4 Cmono", &[luma]);
        let frames = collect(Y4mSource::new(Cursor::new(bytes), "mono").unwrap());
        assert_close(&frames[0].as_ref().unwrap().rgb, &grey, 1);
    }

    #[test]
    fn source_y4m_limited_range_endpoints() {
        // Studio black/white (16/235) map to 0/255; values beyond are clipped, not wrapped.
        let bytes = stream(
            "YUV4MPEG2 W4 H1 C444",
            &[vec![16, 235, 0, 255, 128, 128, 128, 128, 128, 128, 128, 128]],
        );
        let frames = collect(Y4mSource::new(Cursor::new(bytes), "s").unwrap());
        let rgb = &frames[0].as_ref().unwrap().rgb;
        let px: Vec<[u8; 3]> = rgb.pixels().map(|p| p.0).collect();
        assert_eq!(px, [[0, 0, 0], [255, 255, 255], [0, 0, 0], [255, 255, 255]]);
    }

    #[test]
    fn source_y4m_frame_params_are_accepted() {
        let mut bytes = b"YUV4MPEG2 W2 H2 C444\nFRAME Ixyz XFOO=1\n".to_vec();
        bytes.extend([100u8; 12]);
        let frames = collect(Y4mSource::new(Cursor::new(bytes), "s").unwrap());
        assert_eq!(frames.len(), 1);
        assert!(frames[0].is_ok());
    }

    #[test]
    fn source_y4m_truncated_last_frame() {
        let img = blocky(8, 4);
        let frame = encode_frame(&img, Y4mChroma::C420, false); // 32 + 2*8 = 48 bytes
        let mut bytes = stream("YUV4MPEG2 W8 H4 C420jpeg", &[frame.clone(), frame]);
        bytes.truncate(bytes.len() - 20);
        let frames = collect(Y4mSource::new(Cursor::new(bytes), "cam.y4m").unwrap());
        assert_eq!(frames.len(), 2, "error once, then None");
        assert!(frames[0].is_ok());
        let err = frames[1].as_ref().unwrap_err();
        assert!(matches!(err, Error::BadFrame { .. }));
        let msg = err.to_string();
        assert!(msg.contains("cam.y4m"), "{msg}");
        assert!(msg.contains("frame 1") && msg.contains("frame_000001"), "{msg}");
        assert!(msg.contains("got 28 of 48") && msg.contains("20 bytes missing"), "{msg}");
    }

    #[test]
    fn source_y4m_truncated_inside_frame_header_and_lost_sync() {
        let mut bytes = stream("YUV4MPEG2 W2 H2 C444", &[vec![0; 12]]);
        bytes.extend_from_slice(b"FRA");
        let frames = collect(Y4mSource::new(Cursor::new(bytes), "pipe").unwrap());
        assert_eq!(frames.len(), 2);
        let msg = frames[1].as_ref().unwrap_err().to_string();
        assert!(
            msg.contains("pipe") && msg.contains("frame 1") && msg.contains("15 bytes missing"),
            "{msg}"
        );

        let mut bytes = stream("YUV4MPEG2 W2 H2 C444", &[vec![0; 12]]);
        bytes.extend_from_slice(b"GARBAGE\n");
        bytes.extend_from_slice(&[0; 12]);
        let frames = collect(Y4mSource::new(Cursor::new(bytes), "pipe").unwrap());
        assert_eq!(frames.len(), 2, "lost sync: error once then None");
        let msg = frames[1].as_ref().unwrap_err().to_string();
        assert!(msg.contains("pipe") && msg.contains("expected a 'FRAME' header"), "{msg}");
    }

    /// Row 19: garbage between frames ended the stream; later good frames were lost.
    #[test]
    fn row_19_garbage_between_frames_is_skipped_and_counted() {
        let frame = |v: u8| [b"FRAME\n".to_vec(), vec![v; 12]].concat();
        let mut bytes = b"YUV4MPEG2 W2 H2 C444\n".to_vec();
        bytes.extend(frame(10));
        bytes.extend(b"noise without a newline, then FRA FRAMEX ");
        bytes.extend(frame(20));
        bytes.extend(vec![0xAB; 100_000]);
        bytes.extend(b"FRAME Ixyz\n");
        bytes.extend([30u8; 12]);
        bytes.extend(frame(40));
        // A tiny buffer, so markers straddle reads.
        let mut src =
            Y4mSource::new(std::io::BufReader::with_capacity(7, Cursor::new(bytes)), "pipe")
                .unwrap();
        let mut got = Vec::new();
        while let Some(f) = src.next_frame() {
            got.push(f.map(|f| (f.name, f.rgb.get_pixel(0, 0).0[0])).map_err(|e| e.to_string()));
        }
        assert_eq!(got.len(), 6, "{got:?}");
        let ok: Vec<&str> =
            got.iter().filter_map(|f| f.as_ref().ok()).map(|(n, _)| n.as_str()).collect();
        assert_eq!(ok, ["frame_000000", "frame_000001", "frame_000002", "frame_000003"]);
        let errs: Vec<&String> = got.iter().filter_map(|f| f.as_ref().err()).collect();
        assert_eq!(errs.len(), 2);
        assert!(
            errs[0].contains("pipe")
                && errs[0].contains("before frame 1")
                && errs[0].contains("skipped 41 bytes"),
            "{}",
            errs[0]
        );
        assert!(errs[1].contains("skipped 100000 bytes"), "{}", errs[1]);
        assert_eq!(src.skipped_bytes, 100_041);
    }

    #[test]
    fn source_y4m_bad_headers_name_the_stream() {
        for (bytes, what) in [
            (&b""[..], "empty stream"),
            (b"RIFF1234\n", "not a Y4M stream"),
            (b"YUV4MPEG2 W4 H4", "ends inside the Y4M header"),
            (b"YUV4MPEG2 H4 C420\n", "no W"),
            (b"YUV4MPEG2 W4 H0\n", "out of range"),
            (b"YUV4MPEG2 W4x H4\n", "not a number"),
            (b"YUV4MPEG2 W4 H4 C420p10\n", "only 8-bit"),
            (b"YUV4MPEG2 W4 H4 Cmono16\n", "only 8-bit"),
            (b"YUV4MPEG2 W4 H4 C411\n", "unsupported colour space C411"),
        ] {
            let err = Y4mSource::new(Cursor::new(bytes.to_vec()), "clip.y4m").err().unwrap();
            assert!(matches!(err, Error::BadSource { .. }));
            let msg = err.to_string();
            assert!(msg.contains("clip.y4m") && msg.contains(what), "{msg}");
        }
    }

    #[test]
    fn source_y4m_reads_incrementally() {
        // A reader that fails once it is asked for more than the first frame: if the source
        // read ahead (or tried to slurp the stream) this would error.
        struct Limited {
            data: Cursor<Vec<u8>>,
            limit: u64,
        }
        impl Read for Limited {
            fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
                if self.data.position() >= self.limit {
                    return Err(std::io::Error::other("read past the first frame"));
                }
                let room = (self.limit - self.data.position()) as usize;
                let n = buf.len().min(room);
                self.data.read(&mut buf[..n])
            }
        }
        let header = "YUV4MPEG2 W4 H4 C444";
        let bytes = stream(header, &[vec![50; 48], vec![60; 48]]);
        let limit = (header.len() + 1 + 6 + 48) as u64;
        let reader =
            std::io::BufReader::with_capacity(8, Limited { data: Cursor::new(bytes), limit });
        let mut src = Y4mSource::new(reader, "<stdin>").unwrap();
        assert!(src.next_frame().unwrap().is_ok());
        let err = src.next_frame().unwrap().unwrap_err().to_string();
        assert!(err.contains("read error") && err.contains("<stdin>"), "{err}");
        assert!(src.next_frame().is_none());
    }
}
