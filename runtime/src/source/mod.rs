//! Frame sources: everything the pipeline can read frames from, behind one pull-model trait.
//!
//! A source is an iterator that can fail per frame. A bad frame (`Some(Err(..))`) is not the end
//! of the run: the caller counts it, skips it and pulls again, so one corrupt JPEG in a folder
//! of ten thousand does not throw the other results away. A stream that cannot go on after an
//! error (lost sync in Y4M, read error) returns that error once and then `None`.
//!
//! [`open_source`] turns a command-line spec into a source: an image file, a folder, a glob
//! pattern, a Y4M file or `-` (Y4M, or MJPEG, on stdin), or an MJPEG file. Streams are read
//! incrementally so endless inputs (a camera piped into stdin) run in constant memory.

pub mod camera;
pub(crate) mod colour;
mod images;
mod mjpeg;
mod y4m;

use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

pub use images::ImageListSource;
pub use mjpeg::{JpegSplitter, MjpegSource, SplitError};
pub use y4m::{Y4mChroma, Y4mHeader, Y4mSource};

use crate::{Error, Frame, Result};

/// A pull-model stream of frames.
///
/// `None` ends the stream; `Some(Err(..))` is one bad frame that the caller may skip.
pub trait FrameSource {
    /// The next frame, a bad frame, or `None` at the end.
    fn next_frame(&mut self) -> Option<Result<Frame>>;

    /// How many frames are left to pull, when the source knows (for progress bars). A hint only:
    /// it may be wrong for streams.
    fn len_hint(&self) -> Option<usize> {
        None
    }

    /// One line for logs: what kind of source and which file/stream.
    fn describe(&self) -> String;

    /// The image files a listing source reads, in order (empty for streams): what outputs must
    /// not replace, and whose names must not collide.
    fn files(&self) -> &[PathBuf] {
        &[]
    }

    /// After [`Error::DeviceLost`]: try to open the device again. Files cannot come back.
    fn reconnect(&mut self) -> Result<()> {
        Err(Error::bad_source(self.describe(), "cannot be reopened"))
    }
}

impl<S: FrameSource + ?Sized> FrameSource for Box<S> {
    fn next_frame(&mut self) -> Option<Result<Frame>> {
        (**self).next_frame()
    }
    fn len_hint(&self) -> Option<usize> {
        (**self).len_hint()
    }
    fn describe(&self) -> String {
        (**self).describe()
    }
    fn files(&self) -> &[PathBuf] {
        (**self).files()
    }
    fn reconnect(&mut self) -> Result<()> {
        (**self).reconnect()
    }
}

impl<S: FrameSource + ?Sized> FrameSource for &mut S {
    fn next_frame(&mut self) -> Option<Result<Frame>> {
        (**self).next_frame()
    }
    fn len_hint(&self) -> Option<usize> {
        (**self).len_hint()
    }
    fn describe(&self) -> String {
        (**self).describe()
    }
    fn files(&self) -> &[PathBuf] {
        (**self).files()
    }
    fn reconnect(&mut self) -> Result<()> {
        (**self).reconnect()
    }
}

/// Extensions a folder listing keeps. Folders often hold calibration files, ground truth or
/// notes next to the images; everything else is ignored there.
const IMAGE_EXTENSIONS: [&str; 3] = ["png", "jpg", "jpeg"];

/// Opens the frame source described by `spec`.
///
/// - `-`: a Y4M stream on stdin (an MJPEG stream is recognised too, by its first bytes; see
///   [`open_stream`]);
/// - an existing folder: its `png`/`jpg`/`jpeg` files (any case), sorted by file name;
/// - a pattern with `*`, `?` or `[` that is not itself an existing path: the matching files,
///   sorted;
/// - a file: Y4M if it ends in `.y4m` or starts with `YUV4MPEG2`, MJPEG if it ends in
///   `.mjpeg`/`.mjpg` or holds more than one concatenated JPEG, otherwise one still image (PNG or
///   JPEG, recognised by content, not by extension).
///
/// Errors name `spec`: a missing path, an unreadable or image-less folder, a glob matching
/// nothing, a bad Y4M header. Problems with single images surface per frame instead, so that a
/// folder run can skip them.
pub fn open_source(spec: &str) -> Result<Box<dyn FrameSource + Send>> {
    if spec == "-" {
        return open_stdin();
    }
    let path = Path::new(spec);
    // An existing path wins over glob syntax: `shots[1].png` may be a real file name.
    let meta = match std::fs::metadata(path) {
        Ok(meta) => meta,
        Err(_) if is_glob(spec) => return open_glob(spec),
        Err(e) => {
            return Err(Error::bad_source(spec, format!("cannot open: {e}")));
        }
    };
    if meta.is_dir() {
        return open_folder(path);
    }
    if is_fifo(&meta) {
        // A named pipe is a stream like stdin (ffmpeg writing into a mkfifo).
        let file =
            File::open(path).map_err(|e| Error::bad_source(spec, format!("cannot open: {e}")))?;
        return open_stream(file, spec);
    }
    if !meta.is_file() {
        // /dev/zero would be read as one endless "image".
        return Err(Error::bad_source(
            spec,
            format!("is {}, not an image, video file or folder (cameras are --camera DEV; pipes are `-` or a FIFO)", crate::atomic::file_kind(&meta)),
        ));
    }
    open_file(path, meta.len())
}

#[cfg(unix)]
fn is_fifo(meta: &std::fs::Metadata) -> bool {
    std::os::unix::fs::FileTypeExt::is_fifo(&meta.file_type())
}

#[cfg(not(unix))]
fn is_fifo(_: &std::fs::Metadata) -> bool {
    false
}

fn is_glob(spec: &str) -> bool {
    spec.contains(['*', '?', '['])
}

fn open_stdin() -> Result<Box<dyn FrameSource + Send>> {
    open_stream(std::io::stdin(), "<stdin>")
}

/// A stream source for a reader that cannot be reopened or sought (stdin, a pipe): Y4M, or
/// MJPEG when the stream starts with a JPEG start marker.
pub fn open_stream(
    mut reader: impl Read + Send + 'static,
    name: &str,
) -> Result<Box<dyn FrameSource + Send>> {
    // Read the first bytes to tell Y4M from MJPEG, then put them back in front of the stream.
    let mut prefix = Vec::with_capacity(16);
    (&mut reader)
        .take(9)
        .read_to_end(&mut prefix)
        .map_err(|e| Error::bad_source(name, format!("cannot read: {e}")))?;
    let is_jpeg = prefix.starts_with(&[0xFF, 0xD8]);
    let reader = BufReader::new(std::io::Cursor::new(prefix).chain(reader));
    if is_jpeg {
        return Ok(Box::new(MjpegSource::new(reader, name)));
    }
    Ok(Box::new(Y4mSource::new(reader, name)?))
}

fn open_folder(dir: &Path) -> Result<Box<dyn FrameSource + Send>> {
    let name = dir.display().to_string();
    let entries = std::fs::read_dir(dir)
        .map_err(|e| Error::bad_source(&name, format!("cannot read folder: {e}")))?;
    let mut paths = Vec::new();
    for entry in entries {
        let entry =
            entry.map_err(|e| Error::bad_source(&name, format!("cannot read folder: {e}")))?;
        let path = entry.path();
        if has_image_extension(&path) && path.is_file() {
            paths.push(path);
        }
    }
    if paths.is_empty() {
        return Err(Error::bad_source(
            name,
            "folder has no PNG or JPEG images (.png, .jpg, .jpeg)",
        ));
    }
    paths.sort();
    Ok(Box::new(ImageListSource::new(paths, format!("folder {name}"))))
}

fn has_image_extension(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| IMAGE_EXTENSIONS.iter().any(|known| e.eq_ignore_ascii_case(known)))
}

fn open_glob(pattern: &str) -> Result<Box<dyn FrameSource + Send>> {
    let matches = glob::glob(pattern)
        .map_err(|e| Error::bad_source(pattern, format!("invalid glob pattern: {e}")))?;
    // Entries glob cannot read (permission denied on a sub-folder) are not images we could use
    // anyway; an empty result below still reports the pattern.
    let mut paths: Vec<PathBuf> = matches.filter_map(|m| m.ok()).filter(|p| p.is_file()).collect();
    if paths.is_empty() {
        return Err(Error::bad_source(pattern, "glob pattern matches no files"));
    }
    paths.sort();
    Ok(Box::new(ImageListSource::new(paths, format!("glob {pattern}"))))
}

/// What the first bytes of a file say it is.
#[derive(Debug, PartialEq, Eq)]
enum Sniffed {
    Y4m,
    Jpeg,
    Other,
}

fn sniff(path: &Path) -> Result<Sniffed> {
    let name = path.display().to_string();
    let mut head = Vec::with_capacity(9);
    File::open(path)
        .and_then(|f| f.take(9).read_to_end(&mut head))
        .map_err(|e| Error::bad_source(&name, format!("cannot read: {e}")))?;
    Ok(if head.starts_with(b"YUV4MPEG2") {
        Sniffed::Y4m
    } else if head.starts_with(&[0xFF, 0xD8]) {
        Sniffed::Jpeg
    } else {
        Sniffed::Other
    })
}

fn open_file(path: &Path, size: u64) -> Result<Box<dyn FrameSource + Send>> {
    let name = path.display().to_string();
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    let open =
        |p: &Path| File::open(p).map_err(|e| Error::bad_source(&name, format!("cannot open: {e}")));

    if ext == "y4m" {
        return Ok(Box::new(
            Y4mSource::new(BufReader::new(open(path)?), &name)?.with_stream_size(size),
        ));
    }
    if ext == "mjpeg" || ext == "mjpg" {
        return Ok(Box::new(MjpegSource::new(BufReader::new(open(path)?), &name)));
    }
    match sniff(path)? {
        Sniffed::Y4m => {
            Ok(Box::new(Y4mSource::new(BufReader::new(open(path)?), &name)?.with_stream_size(size)))
        }
        // A JPEG file is an MJPEG stream when a second image follows the first one's EOI. The
        // marker walk skips embedded EXIF thumbnails, so a photo with a thumbnail stays a photo.
        Sniffed::Jpeg if mjpeg::holds_several_jpegs(BufReader::new(open(path)?)) => {
            Ok(Box::new(MjpegSource::new(BufReader::new(open(path)?), &name)))
        }
        // Everything else is one still image; whether it decodes is the frame's problem, so an
        // empty or corrupt file is a counted bad frame like it would be inside a folder.
        _ => Ok(Box::new(ImageListSource::new(vec![path.to_path_buf()], format!("image {name}")))),
    }
}

#[cfg(test)]
pub(crate) mod test_util {
    //! Real encoded test images shared by the source tests.

    use image::{ImageFormat, Rgb, RgbImage};

    /// A deterministic colourful image, so decoded frames can be told apart.
    pub fn pattern(w: u32, h: u32, seed: u8) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| {
            Rgb([
                (x * 255 / w.max(1)) as u8 ^ seed,
                (y * 255 / h.max(1)) as u8,
                seed.wrapping_mul(37).wrapping_add((x + y) as u8),
            ])
        })
    }

    pub fn encode(img: &RgbImage, format: ImageFormat) -> Vec<u8> {
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, format).unwrap();
        out.into_inner()
    }

    pub fn jpeg(img: &RgbImage) -> Vec<u8> {
        let mut out = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 95).encode_image(img).unwrap();
        out
    }

    /// A JPEG whose APP1 (EXIF) segment carries a whole JPEG thumbnail, SOI to EOI, like cameras
    /// write. A splitter that searches for FF D9 cuts this image in the middle.
    pub fn jpeg_with_thumbnail(img: &RgbImage) -> Vec<u8> {
        let main = jpeg(img);
        let thumb = jpeg(&pattern(16, 12, 200));
        let mut payload = b"Exif\0\0MM\0\x2a\0\0\0\x08".to_vec();
        payload.extend_from_slice(&thumb);
        let len = u16::try_from(payload.len() + 2).unwrap();
        let mut out = vec![0xFF, 0xD8, 0xFF, 0xE1];
        out.extend_from_slice(&len.to_be_bytes());
        out.extend_from_slice(&payload);
        out.extend_from_slice(&main[2..]);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::test_util::*;
    use super::*;
    use image::ImageFormat;

    fn collect(mut src: impl FrameSource) -> Vec<Result<Frame>> {
        let mut out = Vec::new();
        while let Some(f) = src.next_frame() {
            out.push(f);
            assert!(out.len() < 1000, "source does not end");
        }
        out
    }

    fn names(frames: &[Result<Frame>]) -> Vec<String> {
        frames
            .iter()
            .map(|f| f.as_ref().map(|f| f.name.clone()).unwrap_or_else(|e| format!("ERR {e}")))
            .collect()
    }

    #[test]
    fn source_single_png_and_jpeg_by_content() {
        let dir = tempfile::tempdir().unwrap();
        let img = pattern(20, 10, 1);
        // A PNG with a .jpg name: content decides, not the extension.
        let p = dir.path().join("mislabelled.jpg");
        std::fs::write(&p, encode(&img, ImageFormat::Png)).unwrap();
        let src = open_source(p.to_str().unwrap()).unwrap();
        assert_eq!(src.len_hint(), Some(1));
        assert!(src.describe().contains("mislabelled.jpg"));
        let frames = collect(src);
        assert_eq!(frames.len(), 1);
        let f = frames[0].as_ref().unwrap();
        assert_eq!((f.index, f.name.as_str()), (0, "mislabelled"));
        assert_eq!(f.rgb, img, "PNG is lossless");

        let p = dir.path().join("photo.jpeg");
        std::fs::write(&p, jpeg(&img)).unwrap();
        let frames = collect(open_source(p.to_str().unwrap()).unwrap());
        assert_eq!(names(&frames), ["photo"]);
        assert_eq!(frames[0].as_ref().unwrap().rgb.dimensions(), (20, 10));
    }

    #[test]
    fn source_jpeg_with_exif_thumbnail_is_one_image() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("camera.jpg");
        std::fs::write(&p, jpeg_with_thumbnail(&pattern(40, 30, 3))).unwrap();
        let frames = collect(open_source(p.to_str().unwrap()).unwrap());
        assert_eq!(names(&frames), ["camera"]);
        assert_eq!(frames[0].as_ref().unwrap().rgb.dimensions(), (40, 30));
    }

    #[test]
    fn source_zero_size_and_garbage_files_are_bad_frames() {
        let dir = tempfile::tempdir().unwrap();
        for (file, bytes, what) in [
            ("empty.png", Vec::new(), "empty"),
            ("notes.png", b"definitely not an image".to_vec(), "not a PNG or JPEG"),
            (
                "cut.png",
                encode(&pattern(30, 30, 5), ImageFormat::Png)[..60].to_vec(),
                "cannot decode",
            ),
        ] {
            let p = dir.path().join(file);
            std::fs::write(&p, bytes).unwrap();
            let frames = collect(open_source(p.to_str().unwrap()).unwrap());
            assert_eq!(frames.len(), 1, "{file}");
            let err = frames[0].as_ref().unwrap_err();
            assert!(matches!(err, Error::BadFrame { .. }), "{file}: {err:?}");
            let msg = err.to_string();
            assert!(msg.contains(file) && msg.contains(what), "{file}: {msg}");
        }
    }

    #[test]
    fn source_folder_sorted_images_only() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        std::fs::write(d.join("b.png"), encode(&pattern(8, 8, 1), ImageFormat::Png)).unwrap();
        std::fs::write(d.join("a.JPG"), jpeg(&pattern(8, 8, 2))).unwrap();
        std::fs::write(d.join("c.jpeg"), jpeg(&pattern(8, 8, 3))).unwrap();
        std::fs::write(d.join("calib.txt"), "fx fy cx cy").unwrap();
        std::fs::write(d.join("noext"), "x").unwrap();
        std::fs::create_dir(d.join("d.png")).unwrap(); // a folder with an image name is skipped
        let src = open_source(d.to_str().unwrap()).unwrap();
        assert_eq!(src.len_hint(), Some(3));
        let frames = collect(src);
        assert_eq!(names(&frames), ["a", "b", "c"]);
        let idx: Vec<usize> = frames.iter().map(|f| f.as_ref().unwrap().index).collect();
        assert_eq!(idx, [0, 1, 2]);
    }

    #[test]
    fn source_folder_keeps_going_after_bad_image() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        std::fs::write(d.join("1.png"), encode(&pattern(8, 8, 1), ImageFormat::Png)).unwrap();
        std::fs::write(d.join("2.png"), b"").unwrap();
        std::fs::write(d.join("3.png"), encode(&pattern(8, 8, 3), ImageFormat::Png)).unwrap();
        let frames = collect(open_source(d.to_str().unwrap()).unwrap());
        assert_eq!(frames.len(), 3);
        assert!(frames[0].is_ok() && frames[2].is_ok());
        assert!(frames[1].as_ref().unwrap_err().to_string().contains("2.png"));
    }

    #[test]
    fn source_empty_folder_and_folder_without_images_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let empty = dir.path().join("empty");
        std::fs::create_dir(&empty).unwrap();
        let err = open_source(empty.to_str().unwrap()).err().unwrap();
        assert!(matches!(err, Error::BadSource { .. }));
        assert!(err.to_string().contains(empty.to_str().unwrap()), "{err}");
        assert!(err.to_string().contains("no PNG or JPEG"), "{err}");

        let texts = dir.path().join("texts");
        std::fs::create_dir(&texts).unwrap();
        std::fs::write(texts.join("readme.md"), "hi").unwrap();
        let err = open_source(texts.to_str().unwrap()).err().unwrap();
        assert!(err.to_string().contains("texts"), "{err}");
    }

    #[test]
    fn source_unreadable_path_is_error_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("nope").join("frames");
        let err = open_source(missing.to_str().unwrap()).err().unwrap();
        assert!(matches!(err, Error::BadSource { .. }));
        assert!(err.to_string().contains(missing.to_str().unwrap()), "{err}");
    }

    #[test]
    fn source_glob_sorted_and_no_match_error() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        for (i, n) in ["z.png", "m.png", "a.png"].iter().enumerate() {
            std::fs::write(d.join(n), encode(&pattern(4, 4, i as u8), ImageFormat::Png)).unwrap();
        }
        std::fs::write(d.join("x.jpg"), jpeg(&pattern(4, 4, 9))).unwrap();
        let pattern_spec = format!("{}/*.png", d.display());
        let src = open_source(&pattern_spec).unwrap();
        assert_eq!(src.len_hint(), Some(3));
        assert_eq!(names(&collect(src)), ["a", "m", "z"]);

        let spec = format!("{}/[am].png", d.display());
        assert_eq!(names(&collect(open_source(&spec).unwrap())), ["a", "m"]);

        let none = format!("{}/*.webp", d.display());
        let err = open_source(&none).err().unwrap();
        assert!(err.to_string().contains(&none) && err.to_string().contains("no files"), "{err}");
    }

    #[test]
    fn source_existing_path_with_glob_characters_is_a_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("shot[1].png");
        std::fs::write(&p, encode(&pattern(4, 4, 1), ImageFormat::Png)).unwrap();
        assert_eq!(names(&collect(open_source(p.to_str().unwrap()).unwrap())), ["shot[1]"]);
    }

    #[test]
    fn source_mjpeg_recognised_by_content_and_extension() {
        let dir = tempfile::tempdir().unwrap();
        let mut bytes = jpeg(&pattern(16, 8, 1));
        bytes.extend(jpeg_with_thumbnail(&pattern(24, 8, 2)));
        let p = dir.path().join("capture.bin");
        std::fs::write(&p, &bytes).unwrap();
        let src = open_source(p.to_str().unwrap()).unwrap();
        assert!(src.describe().contains("MJPEG"), "{}", src.describe());
        let frames = collect(src);
        assert_eq!(names(&frames), ["frame_000000", "frame_000001"]);
        assert_eq!(frames[1].as_ref().unwrap().rgb.dimensions(), (24, 8));

        // With the extension even a one-image file is a stream.
        let p = dir.path().join("one.mjpeg");
        std::fs::write(&p, jpeg(&pattern(16, 8, 1))).unwrap();
        assert_eq!(names(&collect(open_source(p.to_str().unwrap()).unwrap())), ["frame_000000"]);
    }

    #[test]
    fn source_y4m_by_extension_and_content() {
        let dir = tempfile::tempdir().unwrap();
        let mut bytes = b"YUV4MPEG2 W4 H2 F25:1 Ip A1:1 C444\n".to_vec();
        for v in [16u8, 235] {
            bytes.extend_from_slice(b"FRAME\n");
            bytes.extend(std::iter::repeat_n(v, 8));
            bytes.extend(std::iter::repeat_n(128u8, 16));
        }
        for file in ["clip.y4m", "clip.raw"] {
            let p = dir.path().join(file);
            std::fs::write(&p, &bytes).unwrap();
            let src = open_source(p.to_str().unwrap()).unwrap();
            assert_eq!(src.len_hint(), Some(2), "{file}");
            let frames = collect(src);
            assert_eq!(names(&frames), ["frame_000000", "frame_000001"], "{file}");
            assert_eq!(frames[1].as_ref().unwrap().rgb.get_pixel(0, 0).0, [255, 255, 255]);
        }
        let p = dir.path().join("bad.y4m");
        std::fs::write(&p, b"YUV4MPEG2 W4 C444\nFRAME\n").unwrap();
        let err = open_source(p.to_str().unwrap()).err().unwrap();
        assert!(err.to_string().contains("bad.y4m") && err.to_string().contains('H'), "{err}");
    }

    #[test]
    fn source_stream_sniffs_y4m_and_mjpeg() {
        use std::io::Cursor;
        let mut y4m = b"YUV4MPEG2 W2 H2 C444\nFRAME\n".to_vec();
        y4m.extend([128u8; 12]);
        let src = open_stream(Cursor::new(y4m), "<stdin>").unwrap();
        assert!(src.describe().starts_with("Y4M <stdin>"), "{}", src.describe());
        assert_eq!(names(&collect(src)), ["frame_000000"]);

        let mjpeg = [jpeg(&pattern(8, 8, 1)), jpeg(&pattern(8, 8, 2))].concat();
        let src = open_stream(Cursor::new(mjpeg), "<stdin>").unwrap();
        assert!(src.describe().starts_with("MJPEG"), "{}", src.describe());
        assert_eq!(collect(src).len(), 2);

        // Short input: fewer bytes than the sniffing prefix.
        let err = open_stream(Cursor::new(b"YUV".to_vec()), "<stdin>").err().unwrap();
        assert!(err.to_string().starts_with("<stdin>: "), "{err}");
    }

    /// Row 4: `/dev/zero` was decoded as one endless image (2 GB in 2 s).
    #[cfg(unix)]
    #[test]
    fn row_04_device_nodes_are_refused_fifos_are_streams() {
        let err = open_source("/dev/zero").err().unwrap().to_string();
        assert!(err.contains("/dev/zero") && err.contains("character device"), "{err}");
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("pipe");
        assert!(std::process::Command::new("mkfifo").arg(&fifo).status().unwrap().success());
        let writer = {
            let fifo = fifo.clone();
            std::thread::spawn(move || {
                let mut y4m = b"YUV4MPEG2 W2 H2 C444\nFRAME\n".to_vec();
                y4m.extend([128u8; 12]);
                std::fs::write(fifo, y4m).unwrap();
            })
        };
        let src = open_source(fifo.to_str().unwrap()).unwrap();
        assert_eq!(names(&collect(src)), ["frame_000000"]);
        writer.join().unwrap();
    }

    /// Row 18: a JPEG cut in half decoded "fine", its lower half grey.
    #[test]
    fn row_18_truncated_jpeg_is_a_bad_frame() {
        let dir = tempfile::tempdir().unwrap();
        let whole = jpeg(&pattern(64, 48, 4));
        let p = dir.path().join("half.jpg");
        std::fs::write(&p, &whole[..whole.len() / 2]).unwrap();
        let frames = collect(open_source(p.to_str().unwrap()).unwrap());
        let err = frames[0].as_ref().unwrap_err().to_string();
        assert!(err.contains("half.jpg") && err.contains("truncated"), "{err}");
        // Bytes after the end-of-image marker (camera trailers) do not count as truncation.
        let mut padded = whole.clone();
        padded.extend_from_slice(b"trailer");
        std::fs::write(&p, &padded).unwrap();
        assert!(collect(open_source(p.to_str().unwrap()).unwrap())[0].is_ok());
    }

    #[test]
    fn source_blanket_impls_forward() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.png");
        std::fs::write(&p, encode(&pattern(4, 4, 1), ImageFormat::Png)).unwrap();
        // Generic consumers must accept both `&mut S` and `Box<dyn FrameSource + Send>`.
        fn pull(mut src: impl FrameSource) -> (Option<usize>, Option<Result<Frame>>) {
            (src.len_hint(), src.next_frame())
        }
        let mut boxed: Box<dyn FrameSource + Send> = open_source(p.to_str().unwrap()).unwrap();
        let (hint, frame) = pull(&mut boxed);
        assert_eq!(hint, Some(1));
        assert!(frame.unwrap().is_ok());
        let (hint, frame) = pull(boxed);
        assert_eq!(hint, Some(0));
        assert!(frame.is_none());
    }
}
