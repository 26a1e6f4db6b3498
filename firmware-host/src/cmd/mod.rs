//! One module per subcommand: its arguments and the call into the library crates.

pub mod bench;
pub mod build;
pub mod calibrate;
pub mod eval;
pub mod info;
pub mod run;
pub mod camera;
pub mod live;
pub mod shift;
