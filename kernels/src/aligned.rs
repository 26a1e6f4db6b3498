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

impl Aligned64 {
    /// `len` bytes of `pattern` repeated from the start (e.g. a 16-bit code, little-endian).
    pub fn filled_with(len: usize, pattern: &[u8]) -> Self {
        let mut out = Aligned64::filled(len, 0);
        for (b, &p) in out.iter_mut().zip(pattern.iter().cycle()) {
            *b = p;
        }
        out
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

/// A buffer an op keeps between calls (its padding stays filled, its pages stay mapped);
/// clones start empty.
#[derive(Debug, Default)]
pub struct ReusedBuffer(std::sync::Mutex<Aligned64>);

impl Clone for ReusedBuffer {
    fn clone(&self) -> Self {
        ReusedBuffer::default()
    }
}

impl ReusedBuffer {
    /// Calls `f` with the kept buffer, or with a fresh one while another call of the same op
    /// holds it.
    pub fn with<R>(&self, f: impl FnOnce(&mut Aligned64) -> R) -> R {
        match self.0.try_lock() {
            Ok(mut kept) => f(&mut kept),
            Err(_) => f(&mut Aligned64::default()),
        }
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
}
