//! One libFuzzer binary for every target; `EDGE_DEPTH_FUZZ_TARGET` picks which (scripts/fuzz).
#![no_main]

use std::sync::OnceLock;

fn chosen() -> fn(&[u8]) {
    static TARGET: OnceLock<fn(&[u8])> = OnceLock::new();
    *TARGET.get_or_init(|| {
        let name = std::env::var("EDGE_DEPTH_FUZZ_TARGET").unwrap_or_default();
        edge_depth_fuzz::target(&name).unwrap_or_else(|| {
            let names: Vec<&str> = edge_depth_fuzz::TARGETS.iter().map(|(n, _)| *n).collect();
            eprintln!("EDGE_DEPTH_FUZZ_TARGET={name:?}: not a target ({})", names.join(", "));
            std::process::exit(2)
        })
    })
}

libfuzzer_sys::fuzz_target!(|data: &[u8]| chosen()(data));
