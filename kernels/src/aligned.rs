//! Byte buffers that start on a cache line.
//!
//! Large `Vec`s come from `mmap` with a 16-byte allocator header, so every 64-byte row of a
//! tile or a packed panel would straddle two cache lines: twice the loads for AMX `tileloadd`
//! and for AVX-512. These buffers over-allocate by 63 bytes and start at the first boundary.

/// A 64-byte aligned `[u8]`.
#[derive(Debug, Default)]
pub struct Aligned64 {
    storage: Vec<u8>,
    start: usize,
    len: usize,
}

impl Aligned64 {
    pub fn filled(len: usize, value: u8) -> Self {
        let storage = vec![value; len + 63];
        let start = storage.as_ptr().align_offset(64);
        Aligned64 { storage, start, len }
    }
}

impl From<&[u8]> for Aligned64 {
    fn from(bytes: &[u8]) -> Self {
        let mut out = Aligned64::filled(bytes.len(), 0);
        out.copy_from_slice(bytes);
        out
    }
}

impl Clone for Aligned64 {
    /// A clone is a new allocation with its own alignment offset.
    fn clone(&self) -> Self {
        Aligned64::from(&self[..])
    }
}

impl std::ops::Deref for Aligned64 {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        &self.storage[self.start..self.start + self.len]
    }
}

impl std::ops::DerefMut for Aligned64 {
    fn deref_mut(&mut self) -> &mut [u8] {
        &mut self.storage[self.start..self.start + self.len]
    }
}

impl Aligned64 {
    /// Makes this `len` bytes cut into `patterns.len()` equal parts, part i the 4-byte
    /// `patterns[i]` repeated (one part, or the two byte planes of a 16-bit input on NEON), in
    /// the allocation it has when that is large enough (a shared scratch grows to its largest
    /// user and stays there).
    pub fn refill(&mut self, len: usize, patterns: &[[u8; 4]]) {
        if self.storage.len() < len + 63 {
            *self = Aligned64::filled(len, 0);
        }
        self.len = len;
        let part = len / patterns.len().max(1);
        for (i, pattern) in patterns.iter().enumerate() {
            let end = if i + 1 == patterns.len() { len } else { (i + 1) * part };
            let region = &mut self[i * part..end];
            // A memset where the 4 bytes are one, else a word fill (both vectorise; 4-byte
            // slices copied one by one did not, and every op sharing the scratch refills it).
            if pattern.iter().all(|&b| b == pattern[0]) {
                region.fill(pattern[0]);
                continue;
            }
            // SAFETY: any bytes are a valid u32.
            let (head, words, _) = unsafe { region.align_to_mut::<u32>() };
            let whole = if head.is_empty() {
                words.fill(u32::from_ne_bytes(*pattern));
                4 * words.len()
            } else {
                0
            };
            for (j, b) in region[whole..].iter_mut().enumerate() {
                *b = pattern[(whole + j) % 4];
            }
        }
    }
}

thread_local! {
    /// The scratch every [`SharedScratch`] on this thread uses, and which of them filled it last.
    static SCRATCH: std::cell::RefCell<(u64, Aligned64)> = std::cell::RefCell::new((0, Aligned64::default()));
}

/// An op's claim on its thread's one scratch buffer (the blocked input of a convolution, the
/// quantized rows of a matrix product). Ops run one after another, so one buffer per thread,
/// as large as the largest op's, replaces one per op (~300 MB over a hybrid's layers). What an
/// op wrote stays for its next call unless another op used the buffer in between; then it is
/// filled with the op's pattern again (a memset: ~1 ms for the largest layer). Clones are new
/// claims.
#[derive(Debug)]
pub struct SharedScratch(u64);

impl Default for SharedScratch {
    fn default() -> Self {
        static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);
        SharedScratch(NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed))
    }
}

impl Clone for SharedScratch {
    fn clone(&self) -> Self {
        SharedScratch::default()
    }
}

impl SharedScratch {
    /// Calls `f` with `len` bytes that are `patterns` repeated (one per equal part) wherever this op has not written
    /// since it last filled them. Re-entered on one thread, the inner call gets a fresh buffer.
    pub fn with<R>(
        &self,
        len: usize,
        patterns: &[[u8; 4]],
        f: impl FnOnce(&mut Aligned64) -> R,
    ) -> R {
        SCRATCH.with(|cell| match cell.try_borrow_mut() {
            Ok(mut held) => {
                let (owner, buf) = &mut *held;
                if *owner != self.0 || buf.len() != len {
                    buf.refill(len, patterns);
                    *owner = self.0;
                }
                f(buf)
            }
            Err(_) => {
                let mut fresh = Aligned64::default();
                fresh.refill(len, patterns);
                f(&mut fresh)
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn starts_on_a_cache_line_and_clones_keep_it() {
        for len in [0, 1, 100, 300_000] {
            let a = Aligned64::filled(len, 7);
            assert_eq!(a.as_ptr() as usize % 64, 0);
            assert_eq!(a.len(), len);
            assert!(a.iter().all(|&b| b == 7));
            let b = a.clone();
            assert_eq!(b.as_ptr() as usize % 64, 0);
            assert_eq!(&b[..], &a[..]);
        }
    }

    #[test]
    fn a_shared_scratch_keeps_its_writes_until_another_op_fills_it() {
        let (a, b) = (SharedScratch::default(), SharedScratch::default());
        let first = a.with(10, &[[1, 2, 3, 4]], |buf| {
            assert_eq!(&buf[..], &[1, 2, 3, 4, 1, 2, 3, 4, 1, 2]);
            assert_eq!(buf.as_ptr() as usize % 64, 0);
            buf[0] = 9;
            buf.as_ptr()
        });
        a.with(10, &[[1, 2, 3, 4]], |buf| assert_eq!(buf[0], 9, "the op's own write stays"));
        b.with(6, &[[0; 4]], |buf| {
            assert_eq!(&buf[..], &[0; 6]);
            assert_eq!(buf.as_ptr(), first, "a smaller user reuses the allocation");
        });
        a.with(10, &[[1, 2, 3, 4]], |buf| assert_eq!(buf[0], 1, "refilled after another op"));
        a.with(3, &[[1, 2, 3, 4]], |outer| {
            b.with(4, &[[5; 4]], |inner| assert_eq!(&inner[..], &[5; 4]));
            assert_eq!(&outer[..], &[1, 2, 3]);
        });
        // Two planes, each its own pattern (the last part takes the remainder).
        b.with(10, &[[1; 4], [2, 3, 2, 3]], |buf| {
            assert_eq!(&buf[..], &[1, 1, 1, 1, 1, 2, 3, 2, 3, 2]);
        });
    }
}
