//! A decoded frame as it travels from a source to the preprocessor.

use image::RgbImage;

/// One RGB frame and the name outputs are written under (file stem, or `frame_000042`).
#[derive(Debug, Clone)]
pub struct Frame {
    /// Position in the stream, from 0.
    pub index: usize,
    /// Output file stem: the input file's stem for images, `frame_%06d` for streams.
    pub name: String,
    pub rgb: RgbImage,
}
