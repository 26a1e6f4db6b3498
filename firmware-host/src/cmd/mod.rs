//! One module per subcommand: its arguments and the call into the library crates.

pub mod bench;
pub mod build;
pub mod calibrate;
pub mod camera;
pub mod compare;
pub mod cpu;
pub mod eval;
pub mod info;
pub mod live;
pub mod render;
pub mod run;
pub mod shift;
pub mod signals;

/// How a session runs quantized layers and the fusable float subgraphs (run, bench, info).
#[derive(clap::Args, Clone, Copy, Debug)]
pub struct KernelArgs {
    /// Quantized layers: auto (integer kernels where the CPU has VNNI or dotprod), int8, or float (tract's QDQ path).
    #[arg(long, default_value = "auto")]
    pub int8: edge_depth_runtime::quantized::Int8Path,
    /// Run attention and resize on tract's own ops instead of the fused ones.
    #[arg(long)]
    pub no_fuse: bool,
    /// fp16 files: auto (f16 compute on aarch64 cores with FEAT_FP16, else f32), f16, or f32.
    #[arg(long, default_value = "auto")]
    pub fp16: edge_depth_runtime::half::F16Path,
    /// Fused attention arithmetic: auto (int8 plans: bf16 products on AMX-BF16; other int8 plans and f16-compute plans: one-dimensional keys in 256 bins, at most 256 exponentials per query; f32 plans: f32), f32 (every key, exact), binned, or bf16.
    #[arg(long, default_value = "auto")]
    pub attention: edge_depth_runtime::fused::AttentionPath,
}

impl KernelArgs {
    pub fn session_options(
        &self,
        threads: usize,
        size: Option<(usize, usize)>,
    ) -> edge_depth_runtime::session::SessionOptions {
        edge_depth_runtime::session::SessionOptions {
            threads,
            size,
            int8: self.int8,
            fuse: !self.no_fuse,
            f16: self.fp16,
            attention: self.attention,
            kernels: None,
            write_graph: None,
        }
    }
}
