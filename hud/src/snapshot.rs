//! `--snapshot-every N`: every N-th HUD image as `DIR/hud_%06d.png` (the frame count), written
//! atomically so a viewer polling the folder never opens half a file.

use std::path::{Path, PathBuf};

use edge_depth_runtime::live::FrameStatus;
use edge_depth_runtime::postprocess::save_rgb_png;
use edge_depth_runtime::{Error, Result};
use image::RgbImage;

use crate::HudOutput;

pub struct SnapshotOutput {
    dir: PathBuf,
    every: u64,
    written: usize,
}

impl SnapshotOutput {
    pub fn new(dir: impl AsRef<Path>, every: u64) -> Result<Self> {
        let dir = dir.as_ref();
        if every == 0 {
            return Err(Error::bad_source(
                dir.display().to_string(),
                "--snapshot-every must be at least 1",
            ));
        }
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        Ok(SnapshotOutput { dir: dir.to_path_buf(), every, written: 0 })
    }

    pub fn written(&self) -> usize {
        self.written
    }
}

impl HudOutput for SnapshotOutput {
    fn show(&mut self, hud: &RgbImage, status: &FrameStatus) -> Result<()> {
        if !status.frames.is_multiple_of(self.every) {
            return Ok(());
        }
        save_rgb_png(self.dir.join(format!("hud_{:06}.png", status.frames)), hud)?;
        self.written += 1;
        Ok(())
    }
}
