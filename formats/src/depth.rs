//! Ground-truth depth maps, as every dataset reader returns them.

use crate::{Error, Result};

/// A ground-truth depth map: metres, row-major `height x width`, 0 = no measurement.
#[derive(Debug, Clone, PartialEq)]
pub struct GtMap {
    pub width: usize,
    pub height: usize,
    pub depth: Vec<f32>,
    /// Where the map came from (a file, `gt_depths.npz[12]`, ...), for error messages.
    pub name: String,
}

impl GtMap {
    /// Checks that `depth` holds `width * height` values.
    pub fn new(
        name: impl Into<String>,
        width: usize,
        height: usize,
        depth: Vec<f32>,
    ) -> Result<GtMap> {
        let map = GtMap { width, height, depth, name: name.into() };
        map.check()?;
        Ok(map)
    }

    /// Fails when the buffer length does not match the dimensions.
    pub fn check(&self) -> Result<()> {
        if self.depth.len() != self.width * self.height {
            return Err(Error::Invalid(format!(
                "ground truth {}: {} values for {}x{}",
                self.name,
                self.depth.len(),
                self.width,
                self.height
            )));
        }
        Ok(())
    }

    /// Number of pixels with a measurement (`> 0`).
    pub fn measured(&self) -> usize {
        self.depth.iter().filter(|&&d| d > 0.0).count()
    }
}
