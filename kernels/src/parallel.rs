//! Splitting a kernel over the threads of the rayon pool the caller runs in.

use rayon::prelude::*;

/// Calls `f(i)` for every i in 0..n, spread over the current rayon pool when `threads > 1`.
pub fn for_each(n: usize, threads: usize, f: impl Fn(usize) + Sync + Send) {
    if threads <= 1 || n <= 1 {
        (0..n).for_each(f);
    } else {
        (0..n).into_par_iter().for_each(f);
    }
}

/// A raw output pointer that tasks writing disjoint regions may share.
#[derive(Clone, Copy)]
pub struct SharedMut(pub *mut f32);
unsafe impl Send for SharedMut {}
unsafe impl Sync for SharedMut {}

impl SharedMut {
    /// The pointer (a method, so closures capture the whole Send + Sync wrapper).
    pub fn ptr(&self) -> *mut f32 {
        self.0
    }
}
