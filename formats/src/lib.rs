//! edge-depth-formats: the files edge-depth reads and writes that need no model, so that the
//! scene renderer and the evaluation share them without depending on tract.
//!
//! - [`atomic`]: output files written through a temporary and a rename, never over an input.
//! - [`kitti`]: KITTI raw's layout (split files, calibration, velodyne scans, depth PNGs) for
//!   reading the Eigen split and for writing datasets in it.
//! - [`npy`]: numpy `.npy` arrays and `.npz` archives (Monodepth2's `gt_depths.npz`), with
//!   [`pickle`] for the object arrays inside them.
//!
//! Every reader bounds what it allocates by what the file can hold and names the file and the
//! fault in its error.

pub mod atomic;
pub mod depth;
pub mod error;
#[doc(hidden)]
pub mod fuzzing;
pub mod kitti;
pub mod npy;
pub mod pickle;

pub use depth::GtMap;
pub use error::{Error, Result};
