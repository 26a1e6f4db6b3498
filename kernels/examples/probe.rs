//! Development aid: times one kernel at MonoFormer shapes, on the family EDGE_DEPTH_KERNELS
//! names (or the best this CPU runs).
use edge_depth_kernels::attention::{Attention, AttentionPrecision, AttentionShape};
use edge_depth_kernels::resize::{Bilinear, CoordinateMode};
use edge_depth_kernels::Isa;
fn main() -> Result<(), Box<dyn std::error::Error>> {
    let isa = Isa::select()?;
    eprintln!("CPU: {}; kernel family: {isa}", edge_depth_kernels::isa::cpu_model());
    #[cfg(target_arch = "x86_64")]
    if std::env::args().nth(1).as_deref() == Some("peak") {
        if !Isa::Avx2.is_supported() {
            return Err("probe peak needs AVX2 + FMA".into());
        }
        peak_report();
        return Ok(());
    }
    if std::env::args().nth(1).as_deref() == Some("matmul") {
        // `probe matmul M K N`: one quantized matrix product, best of 20 (PROBE_THREADS, default 1).
        let threads = probe_threads();
        use edge_depth_kernels::{ActivationQuant, QLinear};
        let a = numbers()?;
        let [m, k, n] = a[..] else { return Err("probe matmul M K N: three numbers".into()) };
        // PROBE_WEIGHT_BITS=6: weight codes within +-32 (the AVX2 byte-pair step).
        let levels: i64 =
            if std::env::var("PROBE_WEIGHT_BITS").as_deref() == Ok("6") { 65 } else { 255 };
        let w: Vec<i8> =
            (0..k * n).map(|i| ((i as i64 * 31) % levels - levels / 2) as i8).collect();
        let lin = QLinear::new(k, n, ActivationQuant::int8(0.05, 0), w, &[0.01], None, isa)?;
        // PROBE_LN=1: a layer norm of the rows inside the product's quantization.
        let lin = if std::env::var_os("PROBE_LN").is_some() {
            lin.with_input_layer_norm(edge_depth_kernels::norm::LayerNorm::new(
                k,
                1e-6,
                vec![1.0; k],
                vec![0.0; k],
                isa,
            )?)?
        } else {
            lin
        };
        let x: Vec<f32> = (0..m * k).map(|i| ((i * 7919 % 255) as f32 - 127.0) * 0.05).collect();
        let mut y = vec![0f32; m * n];
        let best = best_ms(20, || lin.run(&x, m, &mut y, threads))?;
        println!(
            "matmul {}: min {best:.2} ms, {:.1} GMAC/s",
            lin.kernel_name(),
            (m * k * n) as f64 / best / 1e6
        );
        return Ok(());
    }
    if std::env::args().nth(1).as_deref() == Some("fconv") {
        // `probe fconv CI CO H W K`: one float "same" convolution (stride 1), best of 20.
        let threads = probe_threads();
        let a = numbers()?;
        let [ci, co, h, w, k] = a[..] else {
            return Err("probe fconv CI CO H W K: five numbers".into());
        };
        let geo = edge_depth_kernels::Conv2dGeometry {
            in_channels: ci,
            out_channels: co,
            height: h,
            width: w,
            kernel: [k, k],
            stride: [1, 1],
            dilation: [1, 1],
            pads: [k / 2; 4],
        };
        let wts: Vec<f32> =
            (0..co * ci * k * k).map(|i| ((i * 31) % 17) as f32 * 0.01 - 0.08).collect();
        let conv = edge_depth_kernels::FloatConv::new(geo.clone(), &wts, None, true, isa)?;
        let x: Vec<f32> = (0..ci * h * w).map(|i| ((i * 7919) % 255) as f32 * 0.01 - 1.0).collect();
        let mut y = vec![0f32; co * h * w];
        let best = best_ms(20, || conv.run(&x, 1, &mut y, threads))?;
        println!(
            "fconv {}: min {best:.2} ms, {:.1} GMAC/s",
            conv.kernel_name(),
            geo.macs() as f64 / best / 1e6
        );
        return Ok(());
    }
    if std::env::args().nth(1).as_deref() == Some("attention") {
        // `probe attention`: MonoFormer's attentions in f32 and in bf16, best of 10 (PROBE_THREADS).
        let threads = probe_threads();
        let kernels: Vec<Attention> = [AttentionPrecision::F32, AttentionPrecision::Bf16]
            .into_iter()
            .filter_map(|p| Attention::new(p, isa).ok())
            .collect();
        let shapes = [
            AttentionShape { batch: 1, n: 7680, dk: 8, m: 7680, dv: 64 },
            AttentionShape { batch: 12, n: 481, dk: 64, m: 481, dv: 64 },
            AttentionShape { batch: 1, n: 1920, dk: 16, m: 1920, dv: 128 },
            // The tiny model's level-1 position attention (V of 8 columns).
            AttentionShape { batch: 1, n: 1920, dk: 1, m: 1920, dv: 8 },
            // The tiny model's ViT heads and its level-2 position attention.
            AttentionShape { batch: 4, n: 121, dk: 32, m: 121, dv: 32 },
            AttentionShape { batch: 1, n: 480, dk: 2, m: 480, dv: 16 },
        ];
        // PROBE_DK=d: only the shapes with d key dimensions (and not the in-place heads).
        let only_dk = std::env::var("PROBE_DK").ok().and_then(|d| d.parse::<usize>().ok());
        for s in shapes.into_iter().filter(|s| only_dk.is_none_or(|d| s.dk == d)) {
            let a: Vec<f32> = (0..s.batch * s.n * s.dk)
                .map(|i| ((i * 7919 % 255) as f32 - 127.0) / 64.0)
                .collect();
            let b: Vec<f32> =
                (0..s.batch * s.dk * s.m).map(|i| ((i * 31 % 251) as f32 - 125.0) / 64.0).collect();
            let v: Vec<f32> =
                (0..s.batch * s.m * s.dv).map(|i| ((i * 13 % 253) as f32) / 253.0).collect();
            let mut o = vec![0f32; s.batch * s.n * s.dv];
            for k in &kernels {
                let best = best_ms(10, || k.run(s, 0.125, &a, &b, &v, &mut o, threads))?;
                println!(
                    "{}: min {best:.2} ms, {:.1} GMAC/s",
                    k.kernel_name(&s),
                    s.macs() as f64 / best / 1e6
                );
            }
        }
        if only_dk.is_some() {
            return Ok(());
        }
        // ViT heads read in place from one QKV buffer, against the dense layout above.
        use edge_depth_kernels::attention::AttentionLayout;
        let s = AttentionShape { batch: 12, n: 481, dk: 64, m: 481, dv: 64 };
        let qkv: Vec<f32> =
            (0..481 * 3 * 768).map(|i| ((i * 7919 % 255) as f32 - 127.0) / 64.0).collect();
        let layout =
            AttentionLayout::interleaved_heads(&s, 12, 481, 481, [3 * 768; 3], [0, 768, 1536]);
        let mut o = vec![0f32; 481 * 768];
        // The same values as dense copies.
        let (mut a, mut b, mut v) = (Vec::new(), vec![0f32; 12 * 64 * 481], Vec::new());
        for h in 0..12 {
            for t in 0..481 {
                for e in 0..64 {
                    a.push(qkv[t * 2304 + h * 64 + e]);
                    b[(h * 64 + e) * 481 + t] = qkv[t * 2304 + 768 + h * 64 + e];
                    v.push(qkv[t * 2304 + 1536 + h * 64 + e]);
                }
            }
        }
        for k in &kernels {
            let best = best_ms(10, || k.run(s, 0.125, &a, &b, &v, &mut o, threads))?;
            println!("{} same values, dense: min {best:.2} ms", k.kernel_name(&s));
            let best = best_ms(10, || {
                k.run_strided(s, &layout, 0.125, &qkv, &qkv, &qkv, &mut o, threads)
            })?;
            println!("{} heads in place: min {best:.2} ms", k.kernel_name(&s));
        }
        return Ok(());
    }
    use edge_depth_kernels::{ActivationQuant, Conv2dGeometry, QConv2d};
    // `probe conv [CI CO H W K STRIDE]` (default: the fusion decoder's 3x3 256 -> 256 at 1/4 scale).
    let a = numbers()?;
    let [ci, co, h, wd, kk, st] = match a[..] {
        [ci, co, h, w, k, s] => [ci, co, h, w, k, s],
        [] => [256, 256, 48, 160, 3, 1],
        _ => return Err("probe conv [CI CO H W K STRIDE]: six numbers or none".into()),
    };
    let geo = Conv2dGeometry {
        in_channels: ci,
        out_channels: co,
        height: h,
        width: wd,
        kernel: [kk, kk],
        stride: [st, st],
        dilation: [1, 1],
        pads: [kk / 2; 4],
    };
    // PROBE_WEIGHT_BITS=6: weight codes within +-32 (the AVX2 byte-pair step).
    let levels: i64 =
        if std::env::var("PROBE_WEIGHT_BITS").as_deref() == Ok("6") { 65 } else { 255 };
    let w: Vec<i8> =
        (0..co * ci * kk * kk).map(|i| ((i as i64 * 31) % levels - levels / 2) as i8).collect();
    let k = QConv2d::new(geo.clone(), ActivationQuant::int8(0.05, 0), w, &[0.01], None, isa)?;
    // PROBE_RESIZE=1: the input is a 2x bilinear up-sample (align corners) made inside the conv.
    let k = if std::env::var_os("PROBE_RESIZE").is_some() {
        k.with_input_resize(Bilinear::new(
            ci,
            (h / 2, wd / 2),
            (h, wd),
            CoordinateMode::AlignCorners,
            isa,
        )?)?
    } else {
        k
    };
    let (ih, iw) = k.input_hw();
    let x: Vec<f32> = (0..ci * ih * iw).map(|i| ((i * 7919 % 255) as f32 - 127.0) * 0.05).collect();
    let (ho, wo) = k.output_hw();
    let mut y = vec![0f32; co * ho * wo];
    // The minimum of many runs: robust to the other processes on this shared machine.
    // PROBE_THREADS=2: the global rayon pool (two threads on this machine).
    let threads = probe_threads();
    // PROBE_COLD=1: evict the caches before each run, as the layers before it do in a model.
    let cold = std::env::var_os("PROBE_COLD").is_some();
    let mut flush = vec![0u8; 64 << 20];
    let mut best = f64::MAX;
    for round in 0..20 {
        if cold {
            flush.iter_mut().for_each(|b| *b = b.wrapping_add(round as u8));
        }
        let t = std::time::Instant::now();
        k.run(&x, &mut y, threads)?;
        best = best.min(t.elapsed().as_secs_f64() * 1e3);
    }
    println!(
        "conv {}: min {best:.2} ms, {:.1} GMAC/s",
        k.kernel_name(),
        geo.macs() as f64 / best / 1e6
    );
    if std::env::args().any(|a| a == "conv") {
        return Ok(());
    }
    let r = Bilinear::new(64, (48, 160), (96, 320), CoordinateMode::AlignCorners, isa)?;
    let x = vec![0.5f32; 64 * 48 * 160];
    let mut y = vec![0f32; 64 * 96 * 320];
    for _ in 0..3 {
        let t = std::time::Instant::now();
        r.run(&x, &mut y, 1)?;
        println!("resize 64x48x160 -> 96x320: {:.2} ms", t.elapsed().as_secs_f64() * 1e3);
    }
    for s in [
        AttentionShape { batch: 1, n: 7680, dk: 8, m: 7680, dv: 64 },
        AttentionShape { batch: 12, n: 481, dk: 64, m: 481, dv: 64 },
        AttentionShape { batch: 12, n: 481, dk: 64, m: 481, dv: 0 },
        AttentionShape { batch: 12, n: 481, dk: 0, m: 481, dv: 64 },
    ] {
        let a = vec![0.01f32; s.batch * s.n * s.dk.max(s.dv)];
        let v = vec![0.5f32; s.batch * s.m * s.dv.max(s.dk)];
        let mut o = vec![0f32; s.batch * s.n * s.dv];
        for _ in 0..3 {
            let t = std::time::Instant::now();
            Attention::f32(isa)?.run(
                s,
                1.0,
                &a[..s.batch * s.n * s.dk],
                &a[..s.batch * s.dk * s.m],
                &v[..s.batch * s.m * s.dv],
                &mut o,
                1,
            )?;
            let ms = t.elapsed().as_secs_f64() * 1e3;
            println!("attention {s:?}: {ms:.2} ms, {:.1} GMAC/s", s.macs() as f64 / ms / 1e6);
        }
    }
    Ok(())
}

#[allow(dead_code)]
fn conv_probe() {}

/// The fastest of `runs` calls of `f`, in milliseconds (the minimum is robust to the other
/// processes on this shared machine).
fn best_ms(
    runs: usize,
    mut f: impl FnMut() -> edge_depth_kernels::Result<()>,
) -> edge_depth_kernels::Result<f64> {
    let mut best = f64::MAX;
    for _ in 0..runs {
        let t = std::time::Instant::now();
        f()?;
        best = best.min(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok(best)
}

/// The numbers after the mode on the command line.
fn numbers() -> Result<Vec<usize>, Box<dyn std::error::Error>> {
    std::env::args()
        .skip(2)
        .map(|v| v.parse::<usize>().map_err(|e| format!("{v:?}: {e}").into()))
        .collect()
}

/// PROBE_THREADS (default 1): above 1, the global rayon pool runs the kernel.
fn probe_threads() -> usize {
    std::env::var("PROBE_THREADS").ok().and_then(|v| v.parse().ok()).unwrap_or(1)
}

/// `probe peak`: this core's register-only ceilings, one thread: f32 FMA (8 lanes x 2 flops)
/// and the exact int8 dot step of the AVX2 family (`vpmaddwd` + `vpaddd`, 16 multiply-adds
/// per `vpmaddwd`), 12 independent chains each so that only throughput counts.
#[cfg(target_arch = "x86_64")]
mod peak {
    use std::arch::x86_64::*;

    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn fma(iters: usize) -> f32 {
        let mut acc = [_mm256_set1_ps(0.0); 12];
        let (a, b) = (_mm256_set1_ps(1.000_001), _mm256_set1_ps(1e-7));
        // The chains stay in registers for 100 steps; the compiler cannot fold them away since
        // the operands come through black_box.
        let (a, b) = (std::hint::black_box(a), std::hint::black_box(b));
        for _ in 0..iters / 100 {
            for _ in 0..100 {
                for x in acc.iter_mut() {
                    *x = _mm256_fmadd_ps(*x, a, b);
                }
            }
            acc = std::hint::black_box(acc);
        }
        let mut out = [0f32; 8];
        _mm256_storeu_ps(
            out.as_mut_ptr(),
            acc.iter().fold(_mm256_setzero_ps(), |s, &x| _mm256_add_ps(s, x)),
        );
        out[0]
    }

    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn madd(iters: usize) -> i32 {
        let mut acc: [__m256i; 12] = std::array::from_fn(|i| _mm256_set1_epi32(i as i32 + 1));
        let b = _mm256_set1_epi16(-2);
        let b = std::hint::black_box(b);
        for _ in 0..iters / 100 {
            for _ in 0..100 {
                for x in acc.iter_mut() {
                    *x = _mm256_add_epi32(*x, _mm256_madd_epi16(*x, b));
                }
            }
            acc = std::hint::black_box(acc);
        }
        _mm256_extract_epi32::<0>(
            acc.iter().fold(_mm256_setzero_si256(), |s, &x| _mm256_add_epi32(s, x)),
        )
    }

    /// The words step as the convolution runs it, from an L1-resident buffer: per step 3 panel
    /// vectors of 16-bit pairs, 4 broadcast words, 12 `vpmaddwd` + `vpaddd` (192 multiply-adds).
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn words_l1(steps: usize, buf: &[u8]) -> i32 {
        let mut acc = [[_mm256_setzero_si256(); 3]; 4];
        let (p, n) = (buf.as_ptr(), buf.len() - 128);
        let mut off = 0usize;
        for _ in 0..steps {
            let b: [__m256i; 3] =
                std::array::from_fn(|v| _mm256_loadu_si256(p.add(off + 32 * v) as *const _));
            for (m, row) in acc.iter_mut().enumerate() {
                let a =
                    _mm256_set1_epi32(std::ptr::read_unaligned(p.add(off + 4 * m) as *const i32));
                for v in 0..3 {
                    row[v] = _mm256_add_epi32(row[v], _mm256_madd_epi16(b[v], a));
                }
            }
            off = if off + 96 >= n { 0 } else { off + 96 };
        }
        let acc = std::hint::black_box(acc);
        _mm256_extract_epi32::<0>(
            acc.iter().flatten().fold(_mm256_setzero_si256(), |s, &x| _mm256_add_epi32(s, x)),
        )
    }

    /// The byte step for weights of at most 6 bits (|w| <= 32): two k-groups of u8 x s8 byte
    /// pairs by `vpmaddubsw` (each pair sum at most 2 x 255 x 32), added in 16 bits (at most
    /// 32640: no saturation), widened by one `vpmaddwd` with ones. Per step 2 x 2 panel vectors,
    /// 2 x 4 broadcasts, 8 x (2 `vpmaddubsw` + `vpaddw` + `vpmaddwd` + `vpaddd`): 512
    /// multiply-adds.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn maddubs_l1(steps: usize, buf: &[u8]) -> i32 {
        let mut acc = [[_mm256_setzero_si256(); 2]; 4];
        let ones = _mm256_set1_epi16(1);
        let (p, n) = (buf.as_ptr(), buf.len() - 160);
        let mut off = 0usize;
        for _ in 0..steps {
            let b0: [__m256i; 2] =
                std::array::from_fn(|v| _mm256_loadu_si256(p.add(off + 32 * v) as *const _));
            let b1: [__m256i; 2] =
                std::array::from_fn(|v| _mm256_loadu_si256(p.add(off + 64 + 32 * v) as *const _));
            for (m, row) in acc.iter_mut().enumerate() {
                let a0 =
                    _mm256_set1_epi32(std::ptr::read_unaligned(p.add(off + 4 * m) as *const i32));
                let a1 = _mm256_set1_epi32(std::ptr::read_unaligned(
                    p.add(off + 16 + 4 * m) as *const i32
                ));
                for v in 0..2 {
                    let s = _mm256_add_epi16(
                        _mm256_maddubs_epi16(a0, b0[v]),
                        _mm256_maddubs_epi16(a1, b1[v]),
                    );
                    row[v] = _mm256_add_epi32(row[v], _mm256_madd_epi16(s, ones));
                }
            }
            off = if off + 128 >= n { 0 } else { off + 128 };
        }
        let acc = std::hint::black_box(acc);
        _mm256_extract_epi32::<0>(
            acc.iter().flatten().fold(_mm256_setzero_si256(), |s, &x| _mm256_add_epi32(s, x)),
        )
    }
}

#[cfg(target_arch = "x86_64")]
pub fn peak_report() {
    let iters = 20_000_000;
    let time = |f: &dyn Fn()| {
        let mut best = f64::MAX;
        for _ in 0..5 {
            let t = std::time::Instant::now();
            f();
            best = best.min(t.elapsed().as_secs_f64());
        }
        best
    };
    // SAFETY: probe peak runs only where AVX2 + FMA exist (checked by the caller).
    let t = time(&|| {
        std::hint::black_box(unsafe { peak::fma(iters) });
    });
    println!("f32 FMA (ymm): {:.1} GMAC/s per core", (iters * 12 * 8) as f64 / t / 1e9);
    let t = time(&|| {
        std::hint::black_box(unsafe { peak::madd(iters) });
    });
    println!(
        "int8 exact dot step (vpmaddwd + vpaddd, ymm): {:.1} GMAC/s per core",
        (iters * 12 * 16) as f64 / t / 1e9
    );
    let buf: Vec<u8> = (0..8192u32).map(|i| (i * 37 % 61) as u8).collect();
    let steps = iters / 2;
    let t = time(&|| {
        std::hint::black_box(unsafe { peak::words_l1(steps, &buf) });
    });
    println!(
        "int8 words step with loads (4 x 3 tile, L1): {:.1} GMAC/s per core",
        (steps * 192) as f64 / t / 1e9
    );
    let t = time(&|| {
        std::hint::black_box(unsafe { peak::maddubs_l1(steps, &buf) });
    });
    println!(
        "6-bit weights byte step (2 vpmaddubsw + vpaddw + vpmaddwd, 4 x 2 tile, L1): {:.1} GMAC/s per core",
        (steps * 512) as f64 / t / 1e9
    );
}
