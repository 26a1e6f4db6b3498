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
pub struct SharedMut<T = f32>(pub *mut T);
impl<T> Clone for SharedMut<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for SharedMut<T> {}
unsafe impl<T> Send for SharedMut<T> {}
unsafe impl<T> Sync for SharedMut<T> {}

impl<T> SharedMut<T> {
    /// The pointer (a method, so closures capture the whole Send + Sync wrapper).
    pub fn ptr(&self) -> *mut T {
        self.0
    }
}

/// A raw input pointer that tasks may share (read only); null for "no such input". (Only the
/// x86 epilogues read one: NEON adds the residual in a pass.)
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
pub struct Shared<T = f32>(pub *const T);
impl<T> Clone for Shared<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for Shared<T> {}
unsafe impl<T> Send for Shared<T> {}
unsafe impl<T> Sync for Shared<T> {}

#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
impl<T> Shared<T> {
    pub fn of(input: Option<&[T]>) -> Self {
        Shared(input.map_or(std::ptr::null(), |s| s.as_ptr()))
    }

    pub fn ptr(&self) -> *const T {
        self.0
    }
}
