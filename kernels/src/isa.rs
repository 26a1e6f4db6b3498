//! Which instruction set the kernels run on, decided once per process.

/// The kernel family in use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Isa {
    /// Intel AMX-INT8 tile products (`tdpbusd`, 16 x 16 x 64 per instruction), with
    /// AVX-512 for quantization and the epilogue (Sapphire Rapids and later).
    Amx,
    /// AVX-512 F/BW with VNNI: `vpdpbusd` on 512-bit registers.
    Avx512Vnni,
    /// AVX2 + FMA with AVX-VNNI: `vpdpbusd` (VEX) on 256-bit registers, for CPUs without
    /// AVX-512 (Alder Lake and later client cores, Gracemont/Sierra Forest E-cores).
    Avx2Vnni,
    /// AVX2 + FMA without VNNI (Haswell to Comet Lake, Zen 1-3): the same kernels with the dot
    /// step emulated exactly by `vpmaddwd` on zero/sign-extended halves.
    Avx2,
    /// aarch64 NEON with FEAT_DotProd: `sdot` on 128-bit registers (Cortex-A55/A75 and later).
    NeonDotprod,
    /// Scalar Rust: exact, slow; the reference and the fallback on other CPUs.
    Portable,
}

impl Isa {
    /// The best family this CPU supports. `EDGE_DEPTH_KERNELS=<name>` picks another one this
    /// CPU supports (`portable` forces the reference; `avx512vnni` compares with AMX; `avx2` forces
    /// the emulated dot step even on a CPU with AVX-VNNI).
    pub fn detect() -> Isa {
        if let Ok(wanted) = std::env::var("EDGE_DEPTH_KERNELS") {
            if let Some(isa) = Isa::ALL.into_iter().find(|i| i.name() == wanted && i.is_supported()) {
                return isa;
            }
        }
        #[cfg(target_arch = "x86_64")]
        {
            if Isa::Amx.is_supported() {
                return Isa::Amx;
            }
            if std::is_x86_feature_detected!("avx512f")
                && std::is_x86_feature_detected!("avx512bw")
                && std::is_x86_feature_detected!("avx512vnni")
            {
                return Isa::Avx512Vnni;
            }
            if Isa::Avx2Vnni.is_supported() {
                return Isa::Avx2Vnni;
            }
            if Isa::Avx2.is_supported() {
                return Isa::Avx2;
            }
        }
        #[cfg(target_arch = "aarch64")]
        {
            // NEON is baseline on aarch64; dotprod is optional before ARMv8.4 (no on Cortex-A53/A72).
            if std::arch::is_aarch64_feature_detected!("dotprod") {
                return Isa::NeonDotprod;
            }
        }
        Isa::Portable
    }

    /// Every family, fastest first.
    pub const ALL: [Isa; 6] = [Isa::Amx, Isa::Avx512Vnni, Isa::Avx2Vnni, Isa::Avx2, Isa::NeonDotprod, Isa::Portable];

    /// True when this CPU can run the family (building a kernel for another one is an error,
    /// not an illegal instruction later).
    pub fn is_supported(self) -> bool {
        match self {
            Isa::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Isa::Amx => Isa::Avx512Vnni.is_supported() && crate::amx::available(),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512Vnni => {
                std::is_x86_feature_detected!("avx512f")
                    && std::is_x86_feature_detected!("avx512bw")
                    && std::is_x86_feature_detected!("avx512vnni")
            }
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2Vnni => Isa::Avx2.is_supported() && std::is_x86_feature_detected!("avxvnni"),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma"),
            #[cfg(target_arch = "aarch64")]
            Isa::NeonDotprod => std::arch::is_aarch64_feature_detected!("dotprod"),
            #[allow(unreachable_patterns)]
            _ => false,
        }
    }

    /// True when the integer path is faster than running the QDQ graph in float.
    pub fn is_fast(self) -> bool {
        self != Isa::Portable
    }

    pub fn name(self) -> &'static str {
        match self {
            Isa::Amx => "amx-int8",
            Isa::Avx512Vnni => "avx512vnni",
            Isa::Avx2Vnni => "avx2-vnni",
            Isa::Avx2 => "avx2",
            Isa::NeonDotprod => "neon-dotprod",
            Isa::Portable => "portable",
        }
    }
}
