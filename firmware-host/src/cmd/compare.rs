//! `edge-depth compare`: two runs of one model on one frame, within tolerances (the `run --json`
//! statistics and the 16-bit depth PNG). Exit 0 within, 1 outside.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use clap::Args;

#[derive(Args)]
pub struct CompareArgs {
    /// Run A's `run --json` output (one JSON line per frame).
    pub stats_a: PathBuf,
    /// Run A's depth PNG of the frame.
    pub depth_a: PathBuf,
    /// Run B's `run --json` output.
    pub stats_b: PathBuf,
    /// Run B's depth PNG of the frame.
    pub depth_b: PathBuf,
    /// Largest relative difference of a statistic.
    #[arg(long, default_value_t = 1e-4)]
    pub rel_tol: f64,
    /// Largest difference of a valid depth pixel, in 1/256 m.
    #[arg(long, default_value_t = 1)]
    pub px_tol: u16,
}

pub fn compare(a: CompareArgs) -> Result<ExitCode> {
    let c = edge_depth_eval::compare::compare(
        &a.stats_a, &a.depth_a, &a.stats_b, &a.depth_b, a.rel_tol, a.px_tol,
    )?;
    for line in &c.lines {
        out!("  {line}");
    }
    Ok(if c.within { ExitCode::SUCCESS } else { ExitCode::from(1) })
}
