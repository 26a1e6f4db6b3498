//! `edge-depth eval`: accuracy against ground truth and drift against the fp32 reference.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Result};
use clap::Args;

use edge_depth_eval::dataset::{DatasetSpec, GtSource};
use edge_depth_eval::evaluate::{evaluate, parse_shifts, EvalConfig};
use edge_depth_eval::shift::style::StyleChoice;

use crate::{parse_size, progress_bar};

#[derive(Args)]
pub struct EvalArgs {
    /// The model to evaluate (e.g. the int8 QDQ model).
    #[arg(long)]
    pub model: PathBuf,
    /// The fp32 model drift is measured against.
    #[arg(long)]
    pub reference: Option<PathBuf>,
    /// kitti, folder or middlebury.
    #[arg(long)]
    pub dataset: String,
    #[arg(long)]
    pub data_root: PathBuf,
    /// KITTI split file (Monodepth2's `splits/eigen/test_files.txt`).
    #[arg(long)]
    pub split: Option<PathBuf>,
    /// KITTI ground truth: velodyne, npz:FILE or benchmark.
    #[arg(long, default_value = "velodyne")]
    pub gt: String,
    /// Comma-separated: none, watercolor, pencil, style.
    #[arg(long, default_value = "none")]
    pub shift: String,
    /// With --gt benchmark (no crop): score only ground truth below 80 m, as the training
    /// script's held-out figures do (Monodepth2's uncropped splits keep every depth > 0).
    #[arg(long)]
    pub gt_below_max: bool,
    /// Style transfer: `cycle` or a style index 0..25.
    #[arg(long, default_value = "cycle")]
    pub style: String,
    #[arg(long)]
    pub style_model: Option<PathBuf>,
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    #[arg(long, value_parser = parse_size)]
    pub size: Option<(usize, usize)>,
    /// Evaluate only the first N frames.
    #[arg(long)]
    pub frames: Option<usize>,
    /// Output folder for report.json and report.md.
    #[arg(long)]
    pub report: PathBuf,
    #[arg(long)]
    pub quiet: bool,
    /// The model's fused attention arithmetic: auto (int8 plans: bf16 on AMX, binned one-dimensional keys elsewhere and in f16-compute plans), f32 (exact), binned or bf16.
    #[arg(long, default_value = "auto")]
    pub attention: edge_depth_runtime::fused::AttentionPath,
    /// With --reference: write drift pictures (input | reference depth | model depth |
    /// difference, 10% of the depth range at full scale) of the first N frames of each shift to
    /// REPORT/pictures/<shift>/.
    #[arg(long, default_value_t = 0)]
    pub pictures: usize,
}

pub fn eval(a: EvalArgs) -> Result<ExitCode> {
    let dataset = match a.dataset.as_str() {
        "kitti" => {
            let Some(split) = a.split.clone() else {
                bail!("--dataset kitti needs --split FILE (e.g. splits/eigen/test_files.txt)")
            };
            DatasetSpec::Kitti { root: a.data_root.clone(), split, gt: GtSource::parse(&a.gt)? }
        }
        "folder" => DatasetSpec::Folder { root: a.data_root.clone() },
        "middlebury" => DatasetSpec::Middlebury { root: a.data_root.clone() },
        other => bail!("--dataset {other:?}: expected kitti, folder or middlebury"),
    };
    let cfg = EvalConfig {
        gt_below_max: a.gt_below_max,
        model: a.model.clone(),
        reference: a.reference.clone(),
        dataset,
        shifts: parse_shifts(&a.shift)?,
        threads: a.threads,
        size: a.size,
        style_model: a.style_model.clone(),
        style: StyleChoice::parse(&a.style)?,
        max_frames: a.frames,
        attention: a.attention,
        pictures: (a.pictures > 0).then(|| (a.report.join("pictures"), a.pictures)),
    };
    let pb = progress_bar(Some(0), a.quiet);
    let result = evaluate(&cfg, &mut |done, total| {
        pb.set_length(total as u64);
        pb.set_position(done as u64);
    });
    pb.finish_and_clear();
    let report = result?;
    report.write(&a.report)?;
    for s in &report.skipped_frames {
        eprintln!("edge-depth: warning: skipped {}: {}", s.name, s.reason);
    }
    if !a.quiet {
        crate::write_stdout(&report.markdown());
    }
    eprintln!(
        "wrote {} and {}",
        a.report.join("report.json").display(),
        a.report.join("report.md").display()
    );
    // As `run`: skipped frames are reported and make the exit code 1.
    Ok(if report.skipped_frames.is_empty() { ExitCode::SUCCESS } else { ExitCode::from(1) })
}
