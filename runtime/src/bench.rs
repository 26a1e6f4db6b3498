//! `edge-depth bench`: repeated inference on one fixed input, with latency percentiles and the
//! process's peak resident memory. Reported, never asserted: timings belong in benchmarks.

use std::time::Instant;

use crate::session::Session;
use crate::stats::{LatencyStats, LatencySummary};
use crate::Result;

#[derive(Debug, Clone, serde::Serialize)]
pub struct BenchReport {
    pub model: String,
    pub precision: String,
    /// The CPU the figures come from, and the kernel family every op of ours ran on.
    pub cpu: String,
    pub kernels: String,
    pub threads: usize,
    pub width: usize,
    pub height: usize,
    pub iters: usize,
    pub warmup: usize,
    pub median_ms: f64,
    pub p95_ms: f64,
    pub p99_ms: f64,
    pub mean_ms: f64,
    pub load_ms: f64,
    pub peak_rss_mb: f64,
    pub latency: LatencySummary,
}

/// Peak resident set size of this process in MiB (Linux `VmHWM`; 0 where unavailable).
pub fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1).and_then(|kb| kb.parse::<f64>().ok()))
        })
        .map(|kb| kb / 1024.0)
        .unwrap_or(0.0)
}

/// Time per op type over `runs` profiled runs, largest first.
#[derive(Debug, Clone, serde::Serialize)]
pub struct OpProfile {
    pub op: String,
    /// Distinct kernels the op's nodes ran on (empty when the op does not say).
    pub kernels: Vec<String>,
    pub nodes: usize,
    pub ms_per_run: f64,
    pub share: f64,
}

pub fn profile_by_op(session: &Session, runs: usize) -> Result<Vec<OpProfile>> {
    let input = bench_input(session.width, session.height);
    type Entry = (std::collections::BTreeSet<String>, std::collections::BTreeSet<String>, f64);
    let mut by_op: std::collections::BTreeMap<String, Entry> = Default::default();
    let runs = runs.max(1);
    for _ in 0..runs {
        for t in session.profile(input.clone())? {
            let e = by_op.entry(t.op).or_default();
            e.0.insert(t.node);
            e.1.extend(t.kernel);
            e.2 += t.time.as_secs_f64() * 1e3;
        }
    }
    let total: f64 = by_op.values().map(|(_, _, ms)| ms).sum();
    let mut out: Vec<OpProfile> = by_op
        .into_iter()
        .map(|(op, (nodes, kernels, ms))| OpProfile {
            op,
            kernels: kernels.into_iter().collect(),
            nodes: nodes.len(),
            ms_per_run: ms / runs as f64,
            share: if total > 0.0 { ms / total } else { 0.0 },
        })
        .collect();
    out.sort_by(|a, b| b.ms_per_run.total_cmp(&a.ms_per_run));
    Ok(out)
}

/// The slowest nodes of one profiled run: (node, op, kernel, ms), slowest first.
#[derive(Debug, Clone, serde::Serialize)]
pub struct NodeProfile {
    pub node: String,
    pub op: String,
    pub kernel: Option<String>,
    pub ms: f64,
}

pub fn slowest_nodes(session: &Session, count: usize) -> Result<Vec<NodeProfile>> {
    let input = bench_input(session.width, session.height);
    let mut nodes: Vec<NodeProfile> = session
        .profile(input)?
        .into_iter()
        .map(|t| NodeProfile {
            node: t.node,
            op: t.op,
            kernel: t.kernel,
            ms: t.time.as_secs_f64() * 1e3,
        })
        .collect();
    nodes.sort_by(|a, b| b.ms.total_cmp(&a.ms));
    nodes.truncate(count);
    Ok(nodes)
}

/// A deterministic input: a smooth colour ramp, so every run sees the same values.
fn bench_input(w: usize, h: usize) -> Vec<f32> {
    let mut v = Vec::with_capacity(3 * w * h);
    for c in 0..3 {
        for y in 0..h {
            for x in 0..w {
                v.push(((x + 2 * y + 37 * c) % 256) as f32 / 255.0);
            }
        }
    }
    v
}

pub fn bench(
    session: &Session,
    precision: &str,
    iters: usize,
    warmup: usize,
    mut progress: impl FnMut(usize),
) -> Result<BenchReport> {
    let input = bench_input(session.width, session.height);
    for _ in 0..warmup {
        session.run_nchw(input.clone())?;
    }
    let mut stats = LatencyStats::new();
    for i in 0..iters.max(1) {
        let x = input.clone();
        let t = Instant::now();
        session.run_nchw(x)?;
        stats.record(t.elapsed());
        progress(i + 1);
    }
    let s = stats.summary();
    Ok(BenchReport {
        model: session.model_name.clone(),
        precision: precision.into(),
        cpu: edge_depth_kernels::isa::cpu_model(),
        kernels: session.isa.name().into(),
        threads: session.threads,
        width: session.width,
        height: session.height,
        iters: iters.max(1),
        warmup,
        median_ms: s.p50_ms,
        p95_ms: s.p95_ms,
        p99_ms: s.p99_ms,
        mean_ms: s.mean_ms,
        load_ms: session.load_time.as_secs_f64() * 1e3,
        peak_rss_mb: peak_rss_mb(),
        latency: s,
    })
}
