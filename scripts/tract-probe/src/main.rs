//! Prints the instruction set tract detects and the matmul kernel its dispatch picks for a few
//! shapes of the tiny model (scripts/cross-check runs it under each emulated CPU).

use tract_data::prelude::DatumType;
use tract_linalg::MmmDispatch;

struct StderrLog;
impl log::Log for StderrLog {
    fn enabled(&self, _: &log::Metadata) -> bool {
        true
    }
    fn log(&self, r: &log::Record) {
        eprintln!("  [tract {}] {}", r.level(), r.args());
    }
    fn flush(&self) {}
}
static LOGGER: StderrLog = StderrLog;

fn main() {
    let _ = log::set_logger(&LOGGER);
    log::set_max_level(if std::env::var_os("PROBE_DEBUG").is_some() {
        log::LevelFilter::Debug
    } else {
        log::LevelFilter::Info
    });
    let isa = tract_linalg::isa::native();
    println!("isa: {isa:?}");
    println!("has_fp16: {}", tract_linalg::has_fp16());
    let dispatch = MmmDispatch::native();
    let tiers: Vec<&str> = dispatch.tiers().iter().map(|t| t.name).collect();
    println!("tiers: {}", tiers.join(" > "));
    // (m, k, n): a 3x3 conv over a 32x16 map, a ViT projection over 32 tokens, a GEMV.
    let shapes = [(64, 576, 512), (192, 64, 32), (64, 64, 1)];
    for (dt, label) in
        [(DatumType::F32, "f32"), (DatumType::F16, "f16"), (DatumType::I32, "i8->i32")]
    {
        for (m, k, n) in shapes {
            let name = dispatch
                .preferred_kernel(dt, Some(m), Some(k), Some(n))
                .map(|k| k.name().to_string())
                .unwrap_or_else(|| "(no tier: generic fallback)".into());
            println!("{label:8} m={m:<3} k={k:<3} n={n:<3} -> {name}");
        }
    }
}
