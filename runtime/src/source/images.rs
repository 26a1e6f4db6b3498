//! Still images from a list of files (one file, a folder listing, a glob's matches).
//!
//! Files are decoded lazily, one per `next_frame`, so a folder of thousands of images costs one
//! image of memory and a corrupt file costs one bad frame, not the run.

use std::path::{Path, PathBuf};

use image::{ImageFormat, RgbImage};

use super::mjpeg::{JpegSplitter, SplitError};
use super::FrameSource;
use crate::atomic::file_kind;
use crate::limits::MAX_IMAGE_FILE_BYTES;
use crate::{Error, Frame, Result};
use std::io::Read;

/// Decodes the listed files in order; each frame is named after its file's stem.
#[derive(Debug)]
pub struct ImageListSource {
    paths: Vec<PathBuf>,
    next: usize,
    description: String,
}

impl ImageListSource {
    /// `description` is what [`FrameSource::describe`] returns (e.g. `folder data/kitti`).
    pub fn new(paths: Vec<PathBuf>, description: impl Into<String>) -> Self {
        ImageListSource { paths, next: 0, description: description.into() }
    }
}

impl FrameSource for ImageListSource {
    fn next_frame(&mut self) -> Option<Result<Frame>> {
        let index = self.next;
        let path = self.paths.get(index)?;
        self.next += 1;
        Some(decode_file(path).map(|rgb| Frame { index, name: file_stem(path), rgb }))
    }

    fn len_hint(&self) -> Option<usize> {
        Some(self.paths.len() - self.next)
    }

    fn describe(&self) -> String {
        format!("{} ({} images)", self.description, self.paths.len())
    }

    fn files(&self) -> &[PathBuf] {
        &self.paths
    }
}

fn file_stem(path: &Path) -> String {
    path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default()
}

/// Reads and decodes one PNG or JPEG file, recognised by its content. Files above
/// [`MAX_IMAGE_FILE_BYTES`] and anything that is not a regular file (`/dev/zero`) are refused
/// before they are read; a JPEG that ends before its end-of-image marker is a bad frame, not a
/// half-grey picture.
pub(crate) fn decode_file(path: &Path) -> Result<RgbImage> {
    let name = path.display().to_string();
    let meta = std::fs::metadata(path)
        .map_err(|e| Error::bad_frame(&name, format!("cannot read: {e}")))?;
    if !meta.is_file() {
        return Err(Error::bad_frame(name, format!("is {}, not an image file", file_kind(&meta))));
    }
    if meta.len() > MAX_IMAGE_FILE_BYTES {
        return Err(Error::bad_frame(
            name,
            format!(
                "{} bytes, larger than the {} MiB accepted for one image",
                meta.len(),
                MAX_IMAGE_FILE_BYTES >> 20
            ),
        ));
    }
    let mut bytes = Vec::new();
    // take(): the file may grow between the size check and the read.
    std::fs::File::open(path)
        .and_then(|f| f.take(MAX_IMAGE_FILE_BYTES + 1).read_to_end(&mut bytes))
        .map_err(|e| Error::bad_frame(&name, format!("cannot read: {e}")))?;
    if bytes.len() as u64 > MAX_IMAGE_FILE_BYTES {
        return Err(Error::bad_frame(
            name,
            format!("larger than the {} MiB accepted for one image", MAX_IMAGE_FILE_BYTES >> 20),
        ));
    }
    if bytes.is_empty() {
        return Err(Error::bad_frame(name, "empty file (0 bytes), not an image"));
    }
    if bytes.starts_with(&[0xFF, 0xD8]) {
        if let Some(Err(e @ SplitError::Truncated { .. })) =
            JpegSplitter::new(std::io::Cursor::new(&bytes)).next_jpeg()
        {
            return Err(Error::bad_frame(name, format!("JPEG {e}")));
        }
    }
    decode_bytes(&bytes).map_err(|reason| Error::bad_frame(name, reason))
}

/// Decodes PNG or JPEG bytes. The error is the reason only; the caller adds the file or stream.
pub(crate) fn decode_bytes(bytes: &[u8]) -> std::result::Result<RgbImage, String> {
    let format = match image::guess_format(bytes) {
        Ok(f @ (ImageFormat::Png | ImageFormat::Jpeg)) => f,
        Ok(other) => {
            return Err(format!("not a PNG or JPEG image ({other:?} files are not supported)"))
        }
        Err(_) => {
            let head: Vec<String> = bytes.iter().take(4).map(|b| format!("{b:02X}")).collect();
            return Err(format!("not a PNG or JPEG image (starts with {})", head.join(" ")));
        }
    };
    let img = image::load_from_memory_with_format(bytes, format)
        .map_err(|e| format!("cannot decode {format:?} image: {e}"))?;
    if img.width() == 0 || img.height() == 0 {
        return Err(format!("zero-size image ({}x{})", img.width(), img.height()));
    }
    Ok(img.into_rgb8())
}
