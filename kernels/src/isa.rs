//! Which kernel family runs, chosen once per session and passed down to every kernel, the
//! float ones included: `EDGE_DEPTH_KERNELS=<family>` then governs all of them, so each family
//! can be tested and timed on any CPU that can run it (the AVX2 path on an AVX-512 machine, the
//! scalar reference anywhere).

use crate::{err, Result};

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
    /// aarch64 NEON without FEAT_DotProd (Cortex-A53/A72/A73: Raspberry Pi 3 and 4): the dotprod
    /// family's layouts with each `sdot` done exactly by widening multiplies (`smull`/`smlal`,
    /// `sadalp`), 32 multiply-adds per 6 instructions.
    Neon,
    /// Scalar Rust: exact, slow; the reference and the fallback on other CPUs.
    Portable,
}

/// The vector width the float kernels of a family use. The int8 families differ in their dot
/// step; the float kernels only in their width (the same arithmetic at each, so results differ
/// only by summation order).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Width {
    #[cfg(target_arch = "x86_64")]
    Avx512,
    #[cfg(target_arch = "x86_64")]
    Avx2,
    /// Plain Rust for the target's baseline (SSE2 on x86_64, NEON on aarch64).
    Baseline,
}

/// What a family's matrix-product epilogue applies itself (bias and dequantization always);
/// what it does not is a pass over the output after the kernel. Each family states its own
/// (`MATMUL_EPILOGUE` in its folder). Every convolution epilogue applies bias and Relu.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Epilogue {
    /// The exact GELU after the bias.
    pub gelu: bool,
    /// A residual input added last.
    pub residual: bool,
}

/// The variable that picks a family other than the best one.
pub const KERNELS_VAR: &str = "EDGE_DEPTH_KERNELS";

impl Isa {
    /// Every family, fastest first.
    pub const ALL: [Isa; 7] = [
        Isa::Amx,
        Isa::Avx512Vnni,
        Isa::Avx2Vnni,
        Isa::Avx2,
        Isa::NeonDotprod,
        Isa::Neon,
        Isa::Portable,
    ];

    /// The best family this CPU supports, whatever the environment says.
    pub fn best() -> Isa {
        Isa::ALL.into_iter().find(|i| i.is_supported()).unwrap_or(Isa::Portable)
    }

    /// The family a session runs: `EDGE_DEPTH_KERNELS=<name>` when set, else [`Isa::best`]. A
    /// name that is not a family, or a family this CPU cannot run, is an error naming the ones
    /// it can: a run asked to time or test one family must not quietly time another.
    pub fn select() -> Result<Isa> {
        match std::env::var(KERNELS_VAR) {
            Ok(wanted) if !wanted.is_empty() => Isa::by_name(&wanted),
            _ => Ok(Isa::best()),
        }
    }

    /// The family called `name`, if this CPU runs it.
    pub fn by_name(name: &str) -> Result<Isa> {
        let runnable = || Isa::supported().iter().map(|i| i.name()).collect::<Vec<_>>().join(", ");
        match Isa::ALL.into_iter().find(|i| i.name() == name) {
            Some(isa) if isa.is_supported() => Ok(isa),
            Some(isa) => err(format!(
                "{KERNELS_VAR}={name}: this CPU cannot run the {} kernels; it runs {}",
                isa.name(),
                runnable()
            )),
            None => err(format!(
                "{KERNELS_VAR}={name:?} is not a kernel family; this CPU runs {}",
                runnable()
            )),
        }
    }

    /// Every family this CPU runs, fastest first (`portable` last, always there).
    pub fn supported() -> Vec<Isa> {
        Isa::ALL.into_iter().filter(|i| i.is_supported()).collect()
    }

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
                    && Isa::Avx2.is_supported()
            }
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2Vnni => Isa::Avx2.is_supported() && std::is_x86_feature_detected!("avxvnni"),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => {
                std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "aarch64")]
            Isa::NeonDotprod => std::arch::is_aarch64_feature_detected!("dotprod"),
            // Baseline on aarch64.
            #[cfg(target_arch = "aarch64")]
            Isa::Neon => true,
            #[allow(unreachable_patterns)]
            _ => false,
        }
    }

    /// True when the integer path is faster than running the QDQ graph in float.
    pub fn is_fast(self) -> bool {
        self != Isa::Portable
    }

    /// One of the two aarch64 NEON families: the same layouts (signed codes, 4-lane vectors),
    /// different products.
    pub(crate) fn is_neon(self) -> bool {
        matches!(self, Isa::NeonDotprod | Isa::Neon)
    }

    /// The float kernels' vector width in this family.
    pub(crate) fn width(self) -> Width {
        match self {
            #[cfg(target_arch = "x86_64")]
            Isa::Amx | Isa::Avx512Vnni => Width::Avx512,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2Vnni | Isa::Avx2 => Width::Avx2,
            _ => Width::Baseline,
        }
    }

    /// What this family's matrix-product epilogue fuses.
    pub fn matmul_epilogue(self) -> Epilogue {
        match self {
            #[cfg(target_arch = "x86_64")]
            Isa::Amx => crate::amx::MATMUL_EPILOGUE,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512Vnni => crate::avx512::MATMUL_EPILOGUE,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2Vnni | Isa::Avx2 => crate::avx2::MATMUL_EPILOGUE,
            #[cfg(target_arch = "aarch64")]
            Isa::NeonDotprod | Isa::Neon => crate::neon::MATMUL_EPILOGUE,
            _ => crate::portable::MATMUL_EPILOGUE,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Isa::Amx => "amx-int8",
            Isa::Avx512Vnni => "avx512vnni",
            Isa::Avx2Vnni => "avx2-vnni",
            Isa::Avx2 => "avx2",
            Isa::NeonDotprod => "neon-dotprod",
            Isa::Neon => "neon",
            Isa::Portable => "portable",
        }
    }

    /// An error when this CPU cannot run the family: what every kernel constructor checks.
    pub(crate) fn check(self) -> Result<()> {
        if self.is_supported() {
            Ok(())
        } else {
            err(format!("the {} kernels do not run on this CPU", self.name()))
        }
    }
}

impl std::fmt::Display for Isa {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The CPU's model name as the OS reports it (for benchmark reports and CI logs).
pub fn cpu_model() -> String {
    #[cfg(target_os = "linux")]
    if let Ok(info) = std::fs::read_to_string("/proc/cpuinfo") {
        // x86: "model name"; aarch64 kernels print no model name, only the part number.
        for key in ["model name", "Model", "CPU part"] {
            if let Some(v) = info.lines().find_map(|l| {
                l.split_once(':')
                    .filter(|(k, _)| k.trim() == key)
                    .map(|(_, v)| v.trim().to_string())
            }) {
                return v;
            }
        }
    }
    std::env::consts::ARCH.to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_bad_names_are_errors() {
        for isa in Isa::supported() {
            assert_eq!(Isa::by_name(isa.name()), Ok(isa));
        }
        let e = Isa::by_name("avx3").unwrap_err().0;
        assert!(e.contains("not a kernel family") && e.contains("portable"), "{e}");
        for isa in Isa::ALL.into_iter().filter(|i| !i.is_supported()) {
            let e = Isa::by_name(isa.name()).unwrap_err().0;
            assert!(e.contains("cannot run"), "{e}");
        }
        assert_eq!(Isa::supported().last(), Some(&Isa::Portable));
        assert_eq!(Isa::best(), Isa::supported()[0]);
    }
}
