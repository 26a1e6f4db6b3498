//! edge-depth HUD: what a person watching the live loop sees, and where it is shown.
//!
//! [`Hud`] draws camera image, colour-mapped depth, rate, latency against the frame budget,
//! model and precision, and a depth scale bar onto any embedded-graphics
//! `DrawTarget<Color = Rgb888>` (a board's display driver, or [`RgbCanvas`] over an image).
//! [`HudSink`] renders it once per frame for a set of [`HudOutput`]s: the Linux framebuffer,
//! PNG snapshots and the MJPEG-over-HTTP preview.

mod canvas;
mod framebuffer;
mod hud;
pub mod preview;
mod snapshot;

pub use canvas::RgbCanvas;
pub use framebuffer::{FbGeometry, FramebufferOutput};
pub use hud::{Hud, HudInfo, Layout};
pub use preview::PreviewServer;
pub use snapshot::SnapshotOutput;

use edge_depth_runtime::live::{FrameStatus, LiveSink};
use edge_depth_runtime::postprocess::DepthMap;
use edge_depth_runtime::{Frame, Result};
use image::RgbImage;

/// Somewhere a rendered HUD image goes.
pub trait HudOutput {
    fn show(&mut self, hud: &RgbImage, status: &FrameStatus) -> Result<()>;
    fn finish(&mut self) -> Result<()> {
        Ok(())
    }
}

/// Renders the HUD once per frame and hands it to every output.
pub struct HudSink {
    hud: Hud,
    outputs: Vec<Box<dyn HudOutput>>,
}

impl HudSink {
    pub fn new(hud: Hud, outputs: Vec<Box<dyn HudOutput>>) -> Self {
        HudSink { hud, outputs }
    }
}

impl LiveSink for HudSink {
    fn show(&mut self, frame: &Frame, depth: &DepthMap, status: &FrameStatus) -> Result<()> {
        if self.outputs.is_empty() {
            return Ok(());
        }
        let image = self.hud.render(&frame.rgb, depth, status);
        for out in &mut self.outputs {
            out.show(&image, status)?;
        }
        Ok(())
    }

    fn finish(&mut self) -> Result<()> {
        for out in &mut self.outputs {
            out.finish()?;
        }
        Ok(())
    }
}
