//! `edge-depth cpu`: the CPU model and the kernel families edge-depth can run on it, the one a
//! session picks first. Benchmark scripts and CI print it beside every figure.

use std::process::ExitCode;

use anyhow::Result;
use clap::Args;
use edge_depth_kernels::isa::{cpu_model, KERNELS_VAR};
use edge_depth_kernels::Isa;

#[derive(Args)]
pub struct CpuArgs {
    /// Only the family names this CPU runs, one per line, fastest first (for scripts).
    #[arg(long, conflicts_with = "json")]
    pub families: bool,
    /// One JSON object.
    #[arg(long)]
    pub json: bool,
}

pub fn cpu(a: CpuArgs) -> Result<ExitCode> {
    let families: Vec<&str> = Isa::supported().iter().map(|i| i.name()).collect();
    // The family a session would take now: an unknown or unsupported EDGE_DEPTH_KERNELS is the
    // same error here as in every other command.
    let selected = Isa::select()?;
    if a.families {
        for f in &families {
            out!("{f}");
        }
    } else if a.json {
        let v = serde_json::json!({ "cpu": cpu_model(), "arch": std::env::consts::ARCH, "families": families, "selected": selected.name() });
        out!("{v}");
    } else {
        out!("CPU: {} ({})", cpu_model(), std::env::consts::ARCH);
        out!("kernel families: {} (fastest first)", families.join(", "));
        out!("selected: {} ({KERNELS_VAR}=<family> picks another)", selected.name());
    }
    Ok(ExitCode::SUCCESS)
}
