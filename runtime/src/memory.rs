//! Where loading stands in memory: loading a model holds several large copies of its weights
//! for a moment (the file's bytes, the decoded graph, the tensors preparation makes, tract's
//! own), each dropped as soon as the next exists. This says, for whoever tunes that, what the
//! process holds at each step.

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
