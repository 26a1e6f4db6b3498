//! MJPEG streams: JPEG images concatenated back to back, as cheap USB/IP cameras and
//! `ffmpeg -f mjpeg` produce them.
//!
//! Frames are split by walking the JPEG marker structure, not by searching for the FF D9
//! end-of-image bytes: an EXIF (APP1) segment routinely carries a whole thumbnail JPEG, SOI to
//! EOI, and a byte search would cut the image there. Marker segments are skipped by their length
//! field; after SOS the entropy-coded data is scanned, where `FF 00` (a stuffed FF) and the RST
//! markers are data, until the next real marker. The stream is read through a buffered reader,
//! one frame at a time.

use std::io::BufRead;

use super::images::decode_bytes;
use super::FrameSource;
use crate::{Error, Frame, Result};

/// A frame bigger than this without an EOI is treated as corrupt rather than buffered on: it
/// bounds memory when a stream is garbage. Far above any real JPEG frame.
const MAX_FRAME_BYTES: usize = 64 << 20;

/// Markers that stand alone, without a length field: TEM and RST0..RST7.
fn is_standalone(marker: u8) -> bool {
    marker == 0x01 || (0xD0..=0xD7).contains(&marker)
}

/// Why a frame could not be cut out of the stream.
#[derive(Debug)]
pub enum SplitError {
    /// The stream ended inside the frame.
    Truncated { bytes: usize },
    /// The marker structure is broken; the splitter resynchronises on the next SOI.
    Corrupt { at: usize, reason: String },
    /// Reading failed; the stream cannot go on.
    Io(std::io::Error),
}

impl std::fmt::Display for SplitError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SplitError::Truncated { bytes } => {
                write!(f, "truncated: the stream ends {bytes} bytes into the image, before its end-of-image marker")
            }
            SplitError::Corrupt { at, reason } => {
                write!(f, "corrupt JPEG at byte {at} of the image: {reason}")
            }
            SplitError::Io(e) => write!(f, "read error: {e}"),
        }
    }
}

/// Cuts a byte stream into whole JPEG images, SOI to EOI. Bytes are passed on unchanged except
/// for optional FF fill bytes before markers, which carry no data.
pub struct JpegSplitter<R> {
    reader: R,
    /// The SOI of the next image was already consumed while parsing a broken one.
    pending_soi: bool,
}

impl<R: BufRead> JpegSplitter<R> {
    pub fn new(reader: R) -> Self {
        JpegSplitter { reader, pending_soi: false }
    }

    /// The next image's bytes; `None` when no further SOI exists. After `Err`, the next call
    /// continues with the following SOI (or ends, after `Truncated` / `Io`).
    pub fn next_jpeg(&mut self) -> Option<std::result::Result<Vec<u8>, SplitError>> {
        if !std::mem::take(&mut self.pending_soi) {
            match self.find_soi(usize::MAX) {
                Ok(Some(_)) => {}
                Ok(None) => return None,
                Err(e) => return Some(Err(SplitError::Io(e))),
            }
        }
        let mut out = vec![0xFF, 0xD8];
        Some(self.read_image(&mut out).map(|()| out))
    }

    /// Skips to just after the next `FF D8`, looking at most `limit` bytes ahead. Returns how
    /// many bytes were skipped before it, or `None` at the end of the stream (or the limit).
    fn find_soi(&mut self, limit: usize) -> std::io::Result<Option<usize>> {
        let mut skipped = 0usize;
        let mut after_ff = false;
        loop {
            let Some(b) = self.byte()? else { return Ok(None) };
            if after_ff && b == 0xD8 {
                return Ok(Some(skipped - 1));
            }
            after_ff = b == 0xFF;
            skipped += 1;
            if skipped > limit.saturating_add(1) {
                return Ok(None);
            }
        }
    }

    fn byte(&mut self) -> std::io::Result<Option<u8>> {
        let buf = self.reader.fill_buf()?;
        let Some(&b) = buf.first() else { return Ok(None) };
        self.reader.consume(1);
        Ok(Some(b))
    }

    /// A byte that must exist: the end of the stream here means the image is truncated.
    fn need(&mut self, out: &[u8]) -> std::result::Result<u8, SplitError> {
        self.byte().map_err(SplitError::Io)?.ok_or(SplitError::Truncated { bytes: out.len() })
    }

    /// Appends exactly `n` bytes to `out`.
    fn copy(&mut self, n: usize, out: &mut Vec<u8>) -> std::result::Result<(), SplitError> {
        let mut left = n;
        while left > 0 {
            let buf = self.reader.fill_buf().map_err(SplitError::Io)?;
            if buf.is_empty() {
                return Err(SplitError::Truncated { bytes: out.len() });
            }
            let take = left.min(buf.len());
            out.extend_from_slice(&buf[..take]);
            self.reader.consume(take);
            left -= take;
        }
        Ok(())
    }

    /// Walks the marker segments after SOI up to and including EOI.
    fn read_image(&mut self, out: &mut Vec<u8>) -> std::result::Result<(), SplitError> {
        // Set when the entropy-coded data of a scan ended on a marker, which is then handled
        // like any other marker.
        let mut next_marker: Option<u8> = None;
        loop {
            if out.len() > MAX_FRAME_BYTES {
                return Err(SplitError::Corrupt {
                    at: out.len(),
                    reason: format!("no end-of-image marker within {} MiB", MAX_FRAME_BYTES >> 20),
                });
            }
            let marker = match next_marker.take() {
                Some(m) => m,
                None => {
                    let at = out.len();
                    let b = self.need(out)?;
                    if b != 0xFF {
                        return Err(SplitError::Corrupt {
                            at,
                            reason: format!("expected a marker (FF xx), found byte {b:02X}"),
                        });
                    }
                    // Any number of FF fill bytes may precede a marker code.
                    let mut m = self.need(out)?;
                    while m == 0xFF {
                        m = self.need(out)?;
                    }
                    m
                }
            };
            match marker {
                0xD8 => {
                    self.pending_soi = true;
                    return Err(SplitError::Corrupt {
                        at: out.len(),
                        reason: "a new image starts (SOI) before this one ended (EOI)".into(),
                    });
                }
                0xD9 => {
                    out.extend_from_slice(&[0xFF, 0xD9]);
                    return Ok(());
                }
                0x00 => {
                    return Err(SplitError::Corrupt {
                        at: out.len(),
                        reason: "stuffed byte FF 00 outside entropy-coded data".into(),
                    })
                }
                m if is_standalone(m) => out.extend_from_slice(&[0xFF, m]),
                m => {
                    let at = out.len();
                    out.extend_from_slice(&[0xFF, m]);
                    let hi = self.need(out)?;
                    let lo = self.need(out)?;
                    out.extend_from_slice(&[hi, lo]);
                    let len = u16::from_be_bytes([hi, lo]) as usize;
                    if len < 2 {
                        return Err(SplitError::Corrupt {
                            at,
                            reason: format!("segment FF {m:02X} has an invalid length {len}"),
                        });
                    }
                    // The payload (an EXIF thumbnail, tables, the scan header) is skipped whole.
                    self.copy(len - 2, out)?;
                    if m == 0xDA {
                        next_marker = Some(self.scan(out)?);
                    }
                }
            }
        }
    }

    /// Copies entropy-coded data after a scan header and returns the marker code that ends it.
    fn scan(&mut self, out: &mut Vec<u8>) -> std::result::Result<u8, SplitError> {
        loop {
            if out.len() > MAX_FRAME_BYTES {
                return Err(SplitError::Corrupt {
                    at: out.len(),
                    reason: format!("no end-of-image marker within {} MiB", MAX_FRAME_BYTES >> 20),
                });
            }
            // Bulk-copy up to the next FF: almost all of a JPEG is entropy-coded data.
            let buf = self.reader.fill_buf().map_err(SplitError::Io)?;
            if buf.is_empty() {
                return Err(SplitError::Truncated { bytes: out.len() });
            }
            match buf.iter().position(|&b| b == 0xFF) {
                None => {
                    let n = buf.len();
                    out.extend_from_slice(buf);
                    self.reader.consume(n);
                }
                Some(p) => {
                    out.extend_from_slice(&buf[..p]);
                    self.reader.consume(p + 1);
                    let mut m = self.need(out)?;
                    while m == 0xFF {
                        m = self.need(out)?;
                    }
                    if m == 0x00 || (0xD0..=0xD7).contains(&m) {
                        out.extend_from_slice(&[0xFF, m]);
                    } else {
                        return Ok(m);
                    }
                }
            }
        }
    }
}

/// True when the stream's first JPEG is directly followed by another one: that is what tells an
/// MJPEG file without a telling extension from a still photo. Only a few padding bytes may sit
/// between the two, so data appended to a photo (maker trailers, motion-photo videos) that
/// happens to contain FF D8 does not turn the photo into a stream.
pub(crate) fn holds_several_jpegs(reader: impl BufRead) -> bool {
    const MAX_GAP: usize = 16;
    let mut splitter = JpegSplitter::new(reader);
    match splitter.next_jpeg() {
        Some(Ok(_)) => matches!(splitter.find_soi(MAX_GAP), Ok(Some(gap)) if gap <= MAX_GAP),
        _ => false,
    }
}

/// Decodes an MJPEG stream frame by frame. Frames are named `frame_000000`, ...; a frame that is
/// broken or does not decode still uses up its number, so names match positions in the stream.
pub struct MjpegSource<R> {
    splitter: JpegSplitter<R>,
    name: String,
    next_index: usize,
    done: bool,
}

impl<R: BufRead> MjpegSource<R> {
    /// `name` (file path or `<stdin>`) is used in every error.
    pub fn new(reader: R, name: impl Into<String>) -> Self {
        MjpegSource {
            splitter: JpegSplitter::new(reader),
            name: name.into(),
            next_index: 0,
            done: false,
        }
    }
}

impl<R: BufRead> FrameSource for MjpegSource<R> {
    fn next_frame(&mut self) -> Option<Result<Frame>> {
        if self.done {
            return None;
        }
        let index = self.next_index;
        let bad = |reason: String| {
            Error::bad_frame(&self.name, format!("frame {index} (frame_{index:06}): {reason}"))
        };
        let Some(split) = self.splitter.next_jpeg() else {
            self.done = true;
            if index == 0 {
                // Say so once rather than end silently: a stream with no image is a wrong input.
                return Some(Err(Error::bad_frame(
                    &self.name,
                    "no JPEG image (FF D8 start marker) in the stream",
                )));
            }
            return None;
        };
        self.next_index += 1;
        Some(match split {
            Ok(bytes) => decode_bytes(&bytes)
                .map(|rgb| Frame { index, name: format!("frame_{index:06}"), rgb })
                .map_err(bad),
            Err(e) => {
                if matches!(e, SplitError::Io(_)) {
                    self.done = true;
                }
                Err(bad(e.to_string()))
            }
        })
    }

    fn describe(&self) -> String {
        format!("MJPEG {}", self.name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::source::test_util::{jpeg, jpeg_with_thumbnail, pattern};
    use std::io::{BufReader, Cursor};

    fn collect(mut src: impl FrameSource) -> Vec<Result<Frame>> {
        std::iter::from_fn(|| src.next_frame()).take(100).collect()
    }

    fn dims(f: &Result<Frame>) -> (u32, u32) {
        f.as_ref().unwrap().rgb.dimensions()
    }

    #[test]
    fn source_mjpeg_splits_on_structure_not_ffd9() {
        let a = jpeg(&pattern(32, 16, 1));
        let b = jpeg_with_thumbnail(&pattern(48, 24, 2));
        let c = jpeg(&pattern(16, 16, 3));
        // The thumbnail really is a nested JPEG: a naive FF D9 search would stop inside it.
        let first_ffd9 = b.windows(2).position(|w| w == [0xFF, 0xD9]).unwrap();
        assert!(first_ffd9 < b.len() - 2);

        let stream = [a.clone(), b.clone(), c.clone()].concat();
        let mut splitter =
            JpegSplitter::new(BufReader::with_capacity(7, Cursor::new(stream.clone())));
        assert_eq!(splitter.next_jpeg().unwrap().unwrap(), a);
        assert_eq!(splitter.next_jpeg().unwrap().unwrap(), b);
        assert_eq!(splitter.next_jpeg().unwrap().unwrap(), c);
        assert!(splitter.next_jpeg().is_none());

        let frames = collect(MjpegSource::new(BufReader::new(Cursor::new(stream)), "cam.mjpeg"));
        assert_eq!(frames.iter().map(dims).collect::<Vec<_>>(), [(32, 16), (48, 24), (16, 16)]);
        assert_eq!(frames[2].as_ref().unwrap().name, "frame_000002");
    }

    #[test]
    fn source_mjpeg_truncated_final_frame() {
        let a = jpeg(&pattern(32, 16, 1));
        let b = jpeg_with_thumbnail(&pattern(24, 24, 2));
        let c = jpeg(&pattern(40, 40, 3));
        let cut = &c[..c.len() / 2];
        let stream = [a, b, c.clone(), c[..].to_vec(), cut.to_vec()].concat();
        let frames = collect(MjpegSource::new(BufReader::new(Cursor::new(stream)), "cam.mjpeg"));
        assert_eq!(frames.len(), 5);
        assert!(frames[..4].iter().all(|f| f.is_ok()));
        let err = frames[4].as_ref().unwrap_err();
        assert!(matches!(err, Error::BadFrame { .. }));
        let msg = err.to_string();
        assert!(
            msg.contains("cam.mjpeg") && msg.contains("frame 4") && msg.contains("truncated"),
            "{msg}"
        );
    }

    #[test]
    fn source_mjpeg_corrupt_frames_are_skipped() {
        let good = jpeg(&pattern(20, 10, 4));
        // Broken structure right after SOI, then a good frame.
        let broken = vec![0xFF, 0xD8, 0x12, 0x34, 0x56];
        // A frame cut off in its entropy-coded data and directly followed by the next image.
        let cut_mid = good[..good.len() - 40].to_vec();
        // Structurally whole (SOI, APP0, EOI) but not decodable: no frame header, no scan.
        let empty = vec![0xFF, 0xD8, 0xFF, 0xE0, 0x00, 0x04, 0x00, 0x00, 0xFF, 0xD9];
        let stream = [
            good.clone(),
            broken,
            good.clone(),
            cut_mid,
            good.clone(),
            empty,
            b"junk".to_vec(),
            good,
        ]
        .concat();
        let frames = collect(MjpegSource::new(BufReader::new(Cursor::new(stream)), "s.mjpg"));
        let ok: Vec<bool> = frames.iter().map(|f| f.is_ok()).collect();
        assert_eq!(ok, [true, false, true, false, true, false, true]);
        let msgs: Vec<String> =
            frames.iter().filter_map(|f| f.as_ref().err()).map(|e| e.to_string()).collect();
        assert!(msgs[0].contains("frame 1") && msgs[0].contains("corrupt"), "{}", msgs[0]);
        assert!(
            msgs[1].contains("frame 3") && msgs[1].contains("before this one ended"),
            "{}",
            msgs[1]
        );
        assert!(msgs[2].contains("frame 5") && msgs[2].contains("cannot decode"), "{}", msgs[2]);
        assert!(msgs.iter().all(|m| m.starts_with("s.mjpg: ")), "{msgs:?}");
        // Bad frames keep their numbers.
        assert_eq!(frames[6].as_ref().unwrap().name, "frame_000006");
    }

    #[test]
    fn source_mjpeg_stuffing_restart_markers_and_fill_bytes() {
        // Hand-made marker structure: the splitter must keep FF 00 and RST inside the scan,
        // skip FF fill bytes and stop at EOI only.
        let mut img = vec![0xFF, 0xD8];
        img.extend([0xFF, 0xE1, 0x00, 0x08, 0xFF, 0xD8, 0xFF, 0xD9, 0x00, 0x00]); // APP1 hiding SOI/EOI
        img.extend([0xFF, 0xDA, 0x00, 0x03, 0x01]); // SOS, 1-byte header body
        img.extend([0x11, 0xFF, 0x00, 0x22, 0xFF, 0xD3, 0x33]); // data, stuffed FF, RST3
        img.extend([0xFF, 0xFF, 0xD9]); // fill byte then EOI
        let stream = [img.clone(), img.clone()].concat();
        let mut s = JpegSplitter::new(Cursor::new(stream));
        let mut expect = img.clone();
        expect.remove(expect.len() - 3); // the fill byte is not kept
        assert_eq!(s.next_jpeg().unwrap().unwrap(), expect);
        assert_eq!(s.next_jpeg().unwrap().unwrap(), expect);
        assert!(s.next_jpeg().is_none());
    }

    #[test]
    fn source_mjpeg_without_any_image_reports_once() {
        let frames = collect(MjpegSource::new(Cursor::new(b"hello".to_vec()), "empty.mjpeg"));
        assert_eq!(frames.len(), 1);
        let msg = frames[0].as_ref().unwrap_err().to_string();
        assert!(msg.contains("empty.mjpeg") && msg.contains("no JPEG image"), "{msg}");
    }

    #[test]
    fn source_mjpeg_detection() {
        let a = jpeg(&pattern(8, 8, 1));
        assert!(holds_several_jpegs(Cursor::new([a.clone(), a.clone()].concat())));
        assert!(!holds_several_jpegs(Cursor::new(a.clone())));
        assert!(!holds_several_jpegs(Cursor::new(jpeg_with_thumbnail(&pattern(8, 8, 1)))));
        // A trailer far behind the image that happens to contain FF D8 is not a second frame.
        let mut trailer = a.clone();
        trailer.extend([0u8; 100]);
        trailer.extend(&a);
        assert!(!holds_several_jpegs(Cursor::new(trailer)));
    }
}
