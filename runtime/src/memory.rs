//! Loading a model holds several large copies of its weights for a moment (the file's bytes,
//! the decoded graph, the tensors preparation makes, tract's own). Each is dropped as soon as
//! the next exists; this hands the freed pages back and, for whoever tunes this, says where
//! the process stands.

/// Returns the free pages inside the allocator's heap to the system. glibc's `free` keeps them
/// (only the heap's top is ever trimmed), so the tensors preparation replaced, or the graph
/// tract has parsed, would otherwise stay in RSS until the process ends: 550-630 MB each on
/// the fp32 hybrid (BENCHMARKS.md).
pub fn release_freed() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only returns unused pages; it takes the allocator's own locks.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// With `EDGE_DEPTH_TRACE_MEMORY` set: the current and peak RSS at a step of loading, on stderr.
pub fn trace(step: &str) {
    if std::env::var_os("EDGE_DEPTH_TRACE_MEMORY").is_none() {
        return;
    }
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let field = |key: &str| {
        status.lines().find_map(|l| l.strip_prefix(key)).map(str::trim).unwrap_or("?").to_string()
    };
    eprintln!("memory: {step}: RSS {}, peak {}", field("VmRSS:"), field("VmHWM:"));
}
