//! `edge-depth shift`: writes a texture-shifted copy of an image or folder.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use clap::Args;

use edge_depth_eval::shift::set::{shift_set, Shifter};
use edge_depth_eval::shift::style::StyleChoice;

use crate::progress_bar;

#[derive(Args)]
pub struct ShiftArgs {
    /// watercolor, pencil or style.
    #[arg(long)]
    pub kind: String,
    /// An image file or a folder of PNG/JPEG images.
    #[arg(long)]
    pub input: PathBuf,
    /// Output folder: `<stem>.png` per input and `shift-manifest.json`.
    #[arg(long)]
    pub output: PathBuf,
    /// Style transfer: `cycle` (image i gets style i mod 26) or a style index 0..25.
    #[arg(long, default_value = "cycle")]
    pub style: String,
    /// Style transfer network (default: where scripts/fetch-style-model puts it).
    #[arg(long)]
    pub style_model: Option<PathBuf>,
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    #[arg(long)]
    pub quiet: bool,
}

pub fn shift(a: ShiftArgs) -> Result<ExitCode> {
    let kind = a.kind.parse()?;
    let shifter =
        Shifter::new(kind, a.style_model.as_deref(), StyleChoice::parse(&a.style)?, a.threads)?;
    let pb = progress_bar(Some(0), a.quiet);
    let result = shift_set(&shifter, &a.input, &a.output, &mut |done, total| {
        pb.set_length(total as u64);
        pb.set_position(done as u64);
    });
    pb.finish_and_clear();
    let outcome = result?;
    for (file, reason) in &outcome.skipped {
        eprintln!("edge-depth: warning: skipped {file}: {reason}");
    }
    eprintln!(
        "{kind}: wrote {} image(s), reused {} cached, skipped {} into {}",
        outcome.written.len(),
        outcome.reused.len(),
        outcome.skipped.len(),
        a.output.display()
    );
    // As `run`: unreadable inputs are skipped, reported and make the exit code 1.
    Ok(if outcome.skipped.is_empty() { ExitCode::SUCCESS } else { ExitCode::from(1) })
}
