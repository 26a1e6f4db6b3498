//! Which instruction set the kernels run on, decided once per process.

/// The kernel family in use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Isa {
    /// AVX-512 F/BW with VNNI: `vpdpbusd` on 512-bit registers.
    Avx512Vnni,
    /// Scalar Rust: exact, slow; the reference and the fallback on other CPUs.
    Portable,
}

impl Isa {
    /// The best family this CPU supports. `EDGE_DEPTH_KERNELS=portable` forces the reference.
    pub fn detect() -> Isa {
        if std::env::var("EDGE_DEPTH_KERNELS").map(|v| v == "portable").unwrap_or(false) {
            return Isa::Portable;
        }
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx512f")
                && std::is_x86_feature_detected!("avx512bw")
                && std::is_x86_feature_detected!("avx512vnni")
            {
                return Isa::Avx512Vnni;
            }
        }
        Isa::Portable
    }

    /// True when the integer path is faster than running the QDQ graph in float.
    pub fn is_fast(self) -> bool {
        self != Isa::Portable
    }

    pub fn name(self) -> &'static str {
        match self {
            Isa::Avx512Vnni => "avx512vnni",
            Isa::Portable => "portable",
        }
    }
}
