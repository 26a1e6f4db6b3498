//! `edge-depth render`: a synthetic street-scene dataset in KITTI raw layout.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::Args;

use edge_depth_scenes::dataset::{self as scenes, DatasetConfig};
use edge_depth_scenes::render::RenderOptions;

use crate::{parse_size, progress_bar};

#[derive(Args)]
pub struct RenderArgs {
    /// Output folder: KITTI raw layout, train_files.txt, test_files.txt and scenes.json.
    #[arg(long)]
    pub out: PathBuf,
    /// Training sequences (drives 0001, 0002, ...).
    #[arg(long, default_value_t = scenes::DEFAULT_TRAIN_SEQUENCES)]
    pub sequences: u32,
    #[arg(long, default_value_t = scenes::DEFAULT_FRAMES_PER_SEQUENCE)]
    pub frames_per_sequence: u32,
    /// Held-out test sequences (drives 9001, ...): scenes of their own, the same for any --sequences.
    #[arg(long, default_value_t = scenes::DEFAULT_TEST_SEQUENCES)]
    pub test_sequences: u32,
    #[arg(long, default_value_t = scenes::DEFAULT_TEST_FRAMES_PER_SEQUENCE)]
    pub test_frames_per_sequence: u32,
    #[arg(long, default_value_t = scenes::DEFAULT_SEED)]
    pub seed: u64,
    /// Image size WxH; the KITTI camera is scaled to it.
    #[arg(long, default_value = "640x192", value_parser = parse_size)]
    pub size: (usize, usize),
    /// Colour samples per pixel side (2 = 2x2 anti-aliasing; depth always comes from the pixel centre).
    #[arg(long, default_value_t = RenderOptions::default().supersample)]
    pub supersample: u32,
    /// Worker threads (default: one per core).
    #[arg(long)]
    pub threads: Option<usize>,
    #[arg(long)]
    pub quiet: bool,
}

pub fn render(a: RenderArgs) -> Result<ExitCode> {
    let cfg = DatasetConfig {
        train_sequences: a.sequences,
        frames_per_sequence: a.frames_per_sequence,
        test_sequences: a.test_sequences,
        test_frames_per_sequence: a.test_frames_per_sequence,
        seed: a.seed,
        width: a.size.0,
        height: a.size.1,
        render: RenderOptions { supersample: a.supersample, ..RenderOptions::default() },
        ..DatasetConfig::default()
    };
    cfg.validate()?;
    let mut pool = rayon::ThreadPoolBuilder::new();
    if let Some(n) = a.threads {
        anyhow::ensure!(n > 0, "--threads 0: need at least one thread");
        pool = pool.num_threads(n);
    }
    let pool = pool.build().context("starting the render threads")?;
    let pb = progress_bar(Some(0), a.quiet);
    let result = pool.install(|| {
        scenes::write_dataset(&cfg, &a.out, &|done, total| {
            pb.set_length(total as u64);
            pb.set_position(done as u64);
        })
    });
    pb.finish_and_clear();
    let s = result?;
    eprintln!(
        "wrote {} frames ({} train sequences x {}, {} test x {}) into {} in {:.1} s ({:.2} frames/s); splits {} and {}, manifest {}",
        s.frames,
        cfg.train_sequences,
        cfg.frames_per_sequence,
        cfg.test_sequences,
        cfg.test_frames_per_sequence,
        a.out.display(),
        s.seconds,
        s.frames as f64 / s.seconds.max(1e-9),
        s.train_split.display(),
        s.test_split.display(),
        s.manifest.display()
    );
    Ok(ExitCode::SUCCESS)
}
