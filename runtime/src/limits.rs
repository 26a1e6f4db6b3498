//! Resource limits: the largest things edge-depth accepts, each with its reason, so that no input
//! (a hostile model, a stream of garbage, an endless device) can take the device's memory or
//! flood its logs. Checked before any allocation, with overflow-checked arithmetic.

/// The most elements one image tensor (the model input, a resized frame, a depth map) may have:
/// 3 x 8192 x 8192 = 201 M f32 values, 805 MB. The largest camera sensors (50 MP) fit once
/// resized for a network; anything bigger is a corrupt or hostile model or `--size`.
pub const MAX_TENSOR_ELEMENTS: usize = 3 * 8192 * 8192;

/// The largest image file (PNG, JPEG) read into memory for decoding: far above any real photo
/// (a 100 MP JPEG is ~50 MB), far below the RAM of a board.
pub const MAX_IMAGE_FILE_BYTES: u64 = 256 << 20;

/// Skipped-frame reasons kept in summary.json and printed on stderr; the rest are counted only.
/// A stream of garbage (10,000 JPEG markers) must not turn into 10,000 log lines.
pub const MAX_SKIPPED_REASONS: usize = 100;

/// The longest error or warning line printed (bytes): a model with a million input dimensions
/// must not print megabytes. Longer lines are cut with an ellipsis and their length.
pub const MAX_ERROR_LINE: usize = 2048;

/// Elements of an `n`-dimensional shape, `None` on overflow or above [`MAX_TENSOR_ELEMENTS`].
pub fn tensor_elements(dims: &[usize]) -> Option<usize> {
    dims.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d)).filter(|&n| n <= MAX_TENSOR_ELEMENTS)
}

/// Cuts `line` to [`MAX_ERROR_LINE`] bytes (on a character boundary), saying how long it was.
pub fn clip_line(line: &str) -> std::borrow::Cow<'_, str> {
    if line.len() <= MAX_ERROR_LINE {
        return line.into();
    }
    let mut end = MAX_ERROR_LINE;
    while !line.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}... ({} bytes in all)", &line[..end], line.len()).into()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn row_03_tensor_sizes_overflow_and_cap() {
        assert_eq!(tensor_elements(&[1, 3, 64, 32]), Some(6144));
        assert_eq!(tensor_elements(&[1, 3, 100_000, 100_000]), None);
        // 3 * 2^40 * 2^40 wraps a u64 (2^24 per side on 32-bit targets wraps their usize):
        // must be caught, not wrapped into a small number.
        let huge = 1usize << (usize::BITS / 2 + 8);
        assert_eq!(tensor_elements(&[1, 3, huge, huge]), None);
        assert_eq!(tensor_elements(&[3, 8192, 8192]), Some(MAX_TENSOR_ELEMENTS));
    }

    #[test]
    fn row_17_long_lines_are_clipped_on_a_char_boundary() {
        let long = "é".repeat(MAX_ERROR_LINE);
        let clipped = clip_line(&long);
        assert!(clipped.len() < MAX_ERROR_LINE + 40, "{}", clipped.len());
        assert!(clipped.ends_with(&format!("... ({} bytes in all)", long.len())), "{clipped}");
        assert_eq!(clip_line("short"), "short");
    }
}
