//! The vector kernels against the scalar reference (bit-exact: both accumulate exactly in i32
//! and end in one fused multiply-add), and the reference against the float definition of QDQ.
//! Every vector family this CPU has is checked: AMX-INT8, AVX-512 VNNI, AVX2 with AVX-VNNI and
//! AVX2 with the emulated dot step (both run on a VNNI CPU) on x86_64, NEON with dotprod and
//! without it (widening multiplies; both run on a dotprod CPU) on aarch64 (scripts/cross-check
//! runs these tests under qemu with and without dotprod). Set `EDGE_DEPTH_EXPECT_ISA=<name>` to make a run fail when another kernel would be
//! the detected one.

use edge_depth_kernels::{ActivationQuant, Conv2dGeometry, Isa, QConv2d, QLinear};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn fast_isas() -> Vec<Isa> {
    let isas: Vec<Isa> = Isa::ALL.into_iter().filter(|i| i.is_fast() && i.is_supported()).collect();
    if isas.is_empty() {
        eprintln!("no vector int8 kernel on this CPU: only the reference is checked");
    }
    isas
}

/// Inputs that exercise saturation on both sides, exact rounding ties and zero.
fn activations(rng: &mut ChaCha8Rng, n: usize, q: &ActivationQuant) -> Vec<f32> {
    if q.is_wide() {
        let edge = (q.ceiling - q.zero_point + 40) as f32;
        return (0..n)
            .map(|i| match i % 11 {
                0 => 0.0,
                1 => edge * q.scale,
                2 => -edge * q.scale,
                3 => (rng.gen_range(-2000..2000) as f32 + 0.5) * q.scale,
                _ => rng.gen_range(-36000.0..36000.0) * q.scale,
            })
            .collect();
    }
    (0..n)
        .map(|i| match i % 11 {
            0 => 0.0,
            1 => 300.0 * q.scale,  // saturates high
            2 => -300.0 * q.scale, // saturates low
            3 => (rng.gen_range(-20..20) as f32 + 0.5) * q.scale, // a tie: rounds to even
            _ => rng.gen_range(-140.0..140.0) * q.scale,
        })
        .collect()
}

fn weights(rng: &mut ChaCha8Rng, n: usize) -> Vec<i8> {
    (0..n)
        .map(|i| {
            if i % 13 == 0 {
                -127
            } else if i % 17 == 0 {
                127
            } else {
                rng.gen_range(-127..=127)
            }
        })
        .collect()
}

fn pool(threads: usize) -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap()
}

/// The float definition: dequantize(quantize(x)) convolved with dequantized weights, in f64.
fn conv_qdq_f64(
    geo: &Conv2dGeometry,
    q: &ActivationQuant,
    x: &[f32],
    w: &[i8],
    ws: &[f32],
    b: &[f32],
) -> Vec<f64> {
    let w: Vec<i32> = w.iter().map(|&v| v as i32).collect();
    conv_codes_f64(geo, q, x, &w, ws, b)
}

/// As `conv_qdq_f64`, for weight codes of any width.
fn conv_codes_f64(
    geo: &Conv2dGeometry,
    q: &ActivationQuant,
    x: &[f32],
    w: &[i32],
    ws: &[f32],
    b: &[f32],
) -> Vec<f64> {
    let (ho, wo) = geo.output().unwrap();
    let [kh, kw] = geo.kernel;
    let mut out = vec![0f64; geo.out_channels * ho * wo];
    for o in 0..geo.out_channels {
        for y in 0..ho {
            for xx in 0..wo {
                let mut acc = b[o] as f64;
                for c in 0..geo.in_channels {
                    for ky in 0..kh {
                        for kx in 0..kw {
                            let iy = (y * geo.stride[0] + ky * geo.dilation[0]) as isize
                                - geo.pads[0] as isize;
                            let ix = (xx * geo.stride[1] + kx * geo.dilation[1]) as isize
                                - geo.pads[1] as isize;
                            if iy < 0
                                || ix < 0
                                || iy >= geo.height as isize
                                || ix >= geo.width as isize
                            {
                                continue;
                            }
                            let v = x[(c * geo.height + iy as usize) * geo.width + ix as usize];
                            let dq = (q.code(v) - q.zero_point) as f64 * q.scale as f64;
                            acc += dq
                                * w[((o * geo.in_channels + c) * kh + ky) * kw + kx] as f64
                                * ws[o] as f64;
                        }
                    }
                }
                out[(o * ho + y) * wo + xx] = acc;
            }
        }
    }
    out
}

fn conv_case(rng: &mut ChaCha8Rng, geo: Conv2dGeometry, q: ActivationQuant) {
    conv_case_weights(rng, geo, q, weights, &[]);
}

/// `conv_case` with the weights of `weights`; on each family of `names` the kernel's name must
/// contain its string (the path those weights take there).
fn conv_case_weights(
    rng: &mut ChaCha8Rng,
    geo: Conv2dGeometry,
    q: ActivationQuant,
    weights: fn(&mut ChaCha8Rng, usize) -> Vec<i8>,
    names: &[(Isa, &str)],
) {
    let (ho, wo) = geo.output().unwrap();
    let [kh, kw] = geo.kernel;
    let x = activations(rng, geo.in_channels * geo.height * geo.width, &q);
    let w = weights(rng, geo.out_channels * geo.in_channels * kh * kw);
    let ws: Vec<f32> = (0..geo.out_channels).map(|i| 0.001 * (1 + i % 5) as f32).collect();
    let b: Vec<f32> = (0..geo.out_channels).map(|i| i as f32 * 0.25 - 1.0).collect();
    let relu = geo.out_channels % 2 == 1;
    let reference = QConv2d::new(geo.clone(), q, w.clone(), &ws, Some(&b), Isa::Portable)
        .unwrap()
        .with_relu(relu);
    let mut expected = vec![0f32; geo.out_channels * ho * wo];
    reference.run(&x, &mut expected, 1).unwrap();
    let exact = conv_qdq_f64(&geo, &q, &x, &w, &ws, &b);
    for (i, (&e, &d)) in expected.iter().zip(&exact).enumerate() {
        let d = if relu { d.max(0.0) } else { d };
        assert!(
            (e as f64 - d).abs() <= 1e-4 * d.abs().max(1.0),
            "{geo:?} {q:?}: reference {e} vs definition {d} at {i}"
        );
    }
    // A Relu before the conv, folded into its quantization: the same as the conv of relu(x).
    let rectified: Vec<f32> = x.iter().map(|&v| v.max(0.0)).collect();
    let mut expected_after_relu = vec![0f32; expected.len()];
    reference.run(&rectified, &mut expected_after_relu, 1).unwrap();
    for isa in [Isa::Portable].into_iter().chain(fast_isas()) {
        let kernel =
            QConv2d::new(geo.clone(), q, w.clone(), &ws, Some(&b), isa).unwrap().with_relu(relu);
        for (family, name) in names.iter().filter(|(f, _)| *f == isa) {
            assert!(kernel.kernel_name().contains(name), "{family}: {}", kernel.kernel_name());
        }
        let after_relu = kernel.clone().with_input_relu(true);
        for threads in [1, 2] {
            for (k, expected) in [(&kernel, &expected), (&after_relu, &expected_after_relu)] {
                let mut got = vec![f32::NAN; expected.len()];
                pool(threads).install(|| k.run(&x, &mut got, threads)).unwrap();
                for (i, (&g, &e)) in got.iter().zip(expected).enumerate() {
                    assert!(
                        g.to_bits() == e.to_bits(),
                        "{} {geo:?} {q:?} threads {threads}: {g} != {e} at {i}",
                        k.kernel_name()
                    );
                }
            }
        }
    }
}

#[test]
fn the_detected_kernel_is_the_expected_one() {
    let isa = Isa::select().unwrap();
    assert!(isa.is_supported(), "{isa:?} detected but not supported");
    if let Ok(expected) = std::env::var("EDGE_DEPTH_EXPECT_ISA") {
        assert_eq!(isa.name(), expected, "EDGE_DEPTH_EXPECT_ISA");
    }
    #[cfg(target_arch = "aarch64")]
    if std::env::var_os("EDGE_DEPTH_KERNELS").is_none() {
        let dotprod = std::arch::is_aarch64_feature_detected!("dotprod");
        assert_eq!(isa, if dotprod { Isa::NeonDotprod } else { Isa::Neon });
    }
}

/// `EDGE_DEPTH_KERNELS=<name>` selects every supported family by its name: this test binary
/// runs the test above once per family with both variables set.
#[cfg(target_arch = "x86_64")]
#[test]
fn each_supported_kernel_is_selected_by_its_name() {
    let exe = std::env::current_exe().unwrap();
    for isa in Isa::ALL.into_iter().filter(|i| i.is_supported()) {
        let status = std::process::Command::new(&exe)
            .args(["--exact", "the_detected_kernel_is_the_expected_one", "--quiet"])
            .env("EDGE_DEPTH_KERNELS", isa.name())
            .env("EDGE_DEPTH_EXPECT_ISA", isa.name())
            .stdout(std::process::Stdio::null())
            .status()
            .unwrap();
        assert!(status.success(), "EDGE_DEPTH_KERNELS={} did not select {isa:?}", isa.name());
    }
    // Every x86_64 CPU with AVX2 + FMA has one of the AVX2 families, and AVX-VNNI implies both.
    if Isa::Avx2Vnni.is_supported() {
        assert!(Isa::Avx2.is_supported());
    }
}

#[test]
fn a_kernel_for_an_isa_this_cpu_lacks_is_an_error() {
    let q = ActivationQuant::int8(0.1, 0);
    let geo = Conv2dGeometry {
        in_channels: 4,
        out_channels: 2,
        height: 3,
        width: 3,
        kernel: [1, 1],
        stride: [1, 1],
        dilation: [1, 1],
        pads: [0; 4],
    };
    let missing: Vec<Isa> = Isa::ALL.into_iter().filter(|i| !i.is_supported()).collect();
    // x86_64 lacks the NEON family and aarch64 the AVX-512 one: something is always missing.
    assert!(!missing.is_empty());
    for isa in missing {
        let e = QConv2d::new(geo.clone(), q, vec![1; 8], &[1.0], None, isa).unwrap_err();
        assert!(e.0.contains("do not run on this CPU"), "{e}");
        let e = QLinear::new(4, 2, q, vec![1; 8], &[1.0], None, isa).unwrap_err();
        assert!(e.0.contains("do not run on this CPU"), "{e}");
    }
}

#[test]
fn vector_quantization_gives_the_codes_of_the_definition() {
    // The vector paths divide by a corrected product with the reciprocal; the reference
    // divides. Ties, both saturations, non-finite values and a spread of scales must agree.
    let mut rng = ChaCha8Rng::seed_from_u64(41);
    for isa in fast_isas() {
        for _ in 0..200 {
            let scale = f32::from_bits(rng.gen_range(0x3a00_0000u32..0x4100_0000));
            let q = if rng.gen_bool(0.25) {
                ActivationQuant::uint8(scale, rng.gen_range(0..=255))
            } else {
                ActivationQuant::int8(scale, rng.gen_range(-20..20))
            };
            let q = if rng.gen_bool(0.5) { q.after_relu() } else { q };
            let mut src: Vec<f32> = (0..1000)
                .map(|i| match i % 7 {
                    0 => (rng.gen_range(-300..300) as f32 + 0.5) * scale,
                    1 => f32::from_bits(rng.gen::<u32>()),
                    _ => rng.gen_range(-200.0..200.0) * scale,
                })
                .collect();
            src.extend([
                f32::NAN,
                f32::INFINITY,
                f32::NEG_INFINITY,
                f32::MAX,
                -f32::MAX,
                0.0,
                -0.0,
                1e-40,
            ]);
            let mut codes = vec![0u8; src.len()];
            edge_depth_kernels::quantize::quantize_slice(&q, &src, &mut codes, isa);
            let flip = if matches!(isa, Isa::NeonDotprod | Isa::Neon) { 0x80 } else { 0 };
            for (x, &c) in src.iter().zip(&codes) {
                assert_eq!(
                    c ^ flip,
                    q.quantize(*x),
                    "{} codes {x:e} at scale {scale:e}",
                    isa.name()
                );
            }
        }
    }
}

/// (in channels, out channels, height, width, kernel, stride, dilation, pads).
#[allow(clippy::too_many_arguments)]
fn geo(
    ci: usize,
    co: usize,
    h: usize,
    w: usize,
    kernel: [usize; 2],
    stride: [usize; 2],
    dilation: [usize; 2],
    pads: [usize; 4],
) -> Conv2dGeometry {
    Conv2dGeometry {
        in_channels: ci,
        out_channels: co,
        height: h,
        width: w,
        kernel,
        stride,
        dilation,
        pads,
    }
}

/// Layer shapes that reach every path of every family: direct and gathered panels, 1x1, wide
/// and narrow blocks, AMX k-steps, AVX2 reduction chunks.
fn conv_cases() -> Vec<(Conv2dGeometry, ActivationQuant)> {
    let int8 = ActivationQuant::int8(0.05, 0);
    let shifted = ActivationQuant::int8(0.02, -7);
    let uint8 = ActivationQuant::uint8(0.03, 131);
    let cases = [
        (geo(1, 1, 1, 1, [1, 1], [1, 1], [1, 1], [0; 4]), int8),
        (geo(3, 8, 9, 13, [3, 3], [1, 1], [1, 1], [1; 4]), int8),
        (geo(5, 9, 7, 20, [3, 3], [1, 1], [1, 1], [1, 1, 1, 1]), shifted),
        (geo(17, 20, 6, 5, [1, 1], [1, 1], [1, 1], [0; 4]), uint8),
        (geo(4, 16, 12, 40, [1, 1], [1, 1], [1, 1], [0; 4]), int8),
        (geo(3, 7, 23, 31, [7, 7], [2, 2], [1, 1], [3, 3, 3, 3]), shifted),
        (geo(6, 10, 10, 11, [3, 3], [2, 2], [1, 1], [0, 0, 1, 1]), int8), // TF-"same" style pads
        (geo(8, 12, 11, 17, [3, 3], [1, 1], [2, 2], [2, 2, 2, 2]), uint8), // dilated
        (geo(9, 3, 8, 9, [3, 1], [1, 2], [1, 1], [1, 0, 1, 0]), int8),    // rectangular kernel
        (geo(12, 33, 3, 10, [3, 3], [1, 1], [1, 1], [1; 4]), shifted),    // width < one vector
        (geo(16, 24, 20, 30, [3, 3], [1, 1], [1, 1], [1; 4]), int8),      // many tiles and blocks
        (geo(8, 16, 19, 21, [3, 3], [2, 2], [1, 1], [1; 4]), uint8),      // gather over tile groups
        (geo(96, 40, 9, 37, [3, 3], [1, 1], [1, 1], [1; 4]), shifted), // AMX: 2 k-steps of 12 groups
        (geo(68, 33, 13, 14, [3, 3], [2, 2], [1, 1], [1; 4]), int8), // AMX gather: 17 groups -> 2 x 9
        (geo(256, 64, 6, 20, [1, 3], [1, 1], [1, 1], [0, 1, 0, 1]), uint8), // AMX: 4 full k-steps
        (geo(62, 20, 7, 19, [3, 3], [1, 1], [1, 1], [1; 4]), int8), // AMX: 16 groups, the last one partial
        (geo(64, 17, 9, 23, [3, 3], [2, 2], [1, 1], [1, 0, 1, 0]), shifted), // AMX gather, one full k-step
        (geo(70, 20, 7, 29, [1, 1], [1, 1], [1, 1], [0; 4]), uint8), // 1x1 tiled: rows across tiles, partial group
        (geo(256, 24, 5, 61, [1, 1], [1, 1], [1, 1], [0; 4]), int8), // 1x1 tiled, 64 groups
        (geo(80, 13, 20, 30, [3, 3], [1, 1], [1, 1], [1; 4]), uint8), // AVX2: 2 reduction chunks, 3 runs of tiles
        (geo(80, 24, 20, 30, [3, 3], [1, 1], [1, 1], [1; 4]), shifted), // AVX2 8-channel blocks in 2 parts, 2 chunks
        (geo(5, 8, 9, 33, [3, 3], [2, 2], [1, 1], [1; 4]), int8), // AVX2 8-channel blocks, gathered
        (geo(260, 16, 6, 30, [3, 3], [1, 1], [1, 1], [1; 4]), uint8), // AVX2 bytes: 65 groups, 7 chunks
        (geo(16, 16, 24, 80, [3, 3], [2, 2], [1, 1], [1; 4]), shifted), // NEON: stride-2 quads in rows of 40
    ];
    cases.to_vec()
}

#[test]
fn convolutions_match_the_reference() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for (g, q) in conv_cases() {
        conv_case(&mut rng, g, q);
    }
}

/// Weights within +-32 (`calibrate --weight-bits 6`): on AVX2 without VNNI they take the byte
/// layout with paired `vpmaddubsw`, whose i16 sums of four products cannot saturate there, and
/// on NEON without dotprod four k-groups per 16-bit lane; the extremes (+-32 against codes 0
/// and 255) come often. Every family gives the reference's bits.
#[test]
fn six_bit_weights_take_the_byte_step_and_match_the_reference() {
    fn six_bit(rng: &mut ChaCha8Rng, n: usize) -> Vec<i8> {
        (0..n)
            .map(|i| match i % 4 {
                0 => -32,
                1 => 32,
                _ => rng.gen_range(-32..=32),
            })
            .collect()
    }
    let mut rng = ChaCha8Rng::seed_from_u64(71);
    for (g, q) in conv_cases() {
        conv_case_weights(&mut rng, g, q, six_bit, &[(Isa::Avx2, "_bytes_"), (Isa::Neon, "_w6")]);
    }
    // The largest i16 sums: four products of 255 (saturated codes) and +-32 in every lane.
    let g = geo(16, 8, 5, 11, [3, 3], [1, 1], [1, 1], [0; 4]);
    let q = ActivationQuant::int8(0.05, 0);
    let x = vec![1e6f32; 16 * 5 * 11];
    for extreme in [-32i8, 32] {
        let w = vec![extreme; 8 * 16 * 9];
        let run = |isa| {
            let conv = QConv2d::new(g.clone(), q, w.clone(), &[0.01], None, isa).unwrap();
            let mut y = vec![f32::NAN; 8 * 3 * 9];
            conv.run(&x, &mut y, 1).unwrap();
            (y, conv.kernel_name())
        };
        let (expected, _) = run(Isa::Portable);
        let sum = 127.0 * 144.0 * extreme as f64 * (0.05f32 * 0.01f32) as f64;
        assert!((expected[0] as f64 - sum).abs() <= 1e-6 * sum.abs(), "{} vs {sum}", expected[0]);
        for isa in fast_isas() {
            let (got, name) = run(isa);
            assert!(got.iter().zip(&expected).all(|(a, e)| a.to_bits() == e.to_bits()), "{name}");
        }
    }
    // One code past +-32 anywhere keeps the layer on the words step.
    let g = geo(8, 8, 5, 9, [3, 3], [1, 1], [1, 1], [1; 4]);
    let mut w = six_bit(&mut rng, 8 * 8 * 9);
    w[100] = -33;
    if Isa::Avx2.is_supported() {
        let conv =
            QConv2d::new(g, ActivationQuant::int8(0.05, 0), w, &[0.01], None, Isa::Avx2).unwrap();
        assert!(!conv.kernel_name().contains("_bytes_"), "{}", conv.kernel_name());
    }
}

/// 16-bit activations (the few layers calibration keeps wider): the same exact integers on the
/// reference and on AVX2's word kernel, which every x86 family runs them on.
#[test]
fn sixteen_bit_convolutions_match_the_reference() {
    let mut rng = ChaCha8Rng::seed_from_u64(16);
    let geo = |ci, co, h, w, k, s, pads| geo(ci, co, h, w, k, s, [1, 1], pads);
    let symmetric = ActivationQuant::int16(0.0004, 0);
    let shifted = ActivationQuant::int16(0.0003, -1200);
    let cases = [
        (geo(3, 8, 9, 13, [3, 3], [1, 1], [1; 4]), symmetric),
        (geo(3, 16, 23, 31, [7, 7], [2, 2], [3; 4]), symmetric), // the stem: gather, K 147
        (geo(16, 8, 12, 40, [3, 3], [1, 1], [1; 4]), shifted),   // the head's last 3x3, K 144
        (geo(32, 16, 10, 21, [3, 3], [1, 1], [1; 4]), symmetric), // K 288
        (geo(56, 7, 6, 11, [3, 3], [1, 1], [1; 4]), symmetric),  // K 504: near the bound
        (geo(28, 9, 6, 11, [3, 3], [1, 1], [1; 4]), shifted),    // K 252 with a zero point
        (geo(32, 33, 5, 19, [1, 1], [1, 1], [0; 4]), symmetric),
    ];
    for (g, q) in cases {
        conv_case(&mut rng, g.clone(), q);
        let n = g.out_channels * g.in_channels * g.kernel[0] * g.kernel[1];
        for isa in fast_isas() {
            let conv = QConv2d::new(g.clone(), q, vec![1; n], &[0.1], None, isa).unwrap();
            let name = conv.kernel_name();
            // x86: AVX2's word kernel under every family; aarch64: NEON's byte planes.
            let family = if cfg!(target_arch = "x86_64") { "avx2_i8_conv" } else { "neon" };
            assert!(name.starts_with(family) && name.contains("_a16"), "{isa:?}: {name}");
        }
    }
    // Past the bound the i32 sum could overflow: an error, with or without a zero point.
    for (g, q) in [
        (geo(57, 4, 5, 5, [3, 3], [1, 1], [1; 4]), symmetric),
        (geo(29, 4, 5, 5, [3, 3], [1, 1], [1; 4]), shifted),
    ] {
        let n = g.out_channels * g.in_channels * 9;
        let e = QConv2d::new(g, q, vec![0; n], &[0.1], None, Isa::Portable).unwrap_err();
        assert!(e.to_string().contains("could overflow"), "{e}");
    }
    let e = QLinear::new(8, 4, symmetric, vec![0; 32], &[0.1], None, Isa::Portable).unwrap_err();
    assert!(e.to_string().contains("convolutions only"), "{e}");
}

/// 16-bit weights as two int8 planes: the definition within f32 rounding on every family, and
/// the same bits on every family (the same i32 planes, the same combination).
#[test]
fn sixteen_bit_weights_match_the_definition() {
    use edge_depth_kernels::conv_w16::{QConv2dW16, BALANCED_MAX};
    use edge_depth_kernels::resize::{Bilinear, CoordinateMode};
    let mut rng = ChaCha8Rng::seed_from_u64(1616);
    let g = |ci, co, h, w, k: usize, s| geo(ci, co, h, w, [k, k], [s, s], [1, 1], [k / 2; 4]);
    let wide = ActivationQuant::int16(0.0003, -900);
    let uint8 = ActivationQuant::uint8(0.03, 17);
    // (geometry, activations, codes up to, an up-sample before it): the head's 16-bit 3x3 after
    // its up-sample, an 8-bit layer, a strided one, codes past the balanced split (the channel
    // of ones), many blocks.
    let cases = [
        (g(16, 32, 14, 22, 3, 1), wide, BALANCED_MAX, Some((7, 11))),
        (g(16, 32, 14, 22, 3, 1), wide, i16::MAX, Some((7, 11))),
        (g(12, 9, 9, 30, 3, 1), uint8, BALANCED_MAX, None),
        (g(7, 5, 13, 17, 3, 2), uint8, i16::MAX, None),
        (g(40, 24, 6, 20, 1, 1), wide, i16::MAX, None),
    ];
    for (geo, q, top, resized_from) in cases {
        let (co, ci) = (geo.out_channels, geo.in_channels);
        let taps = geo.kernel[0] * geo.kernel[1];
        let w: Vec<i16> = (0..co * ci * taps)
            .map(|i| match i % 13 {
                0 => top,
                1 => i16::MIN,
                2 => -top,
                3 => rng.gen_range(-300..300),
                _ => rng.gen_range(-top..=top),
            })
            .collect();
        let ws: Vec<f32> = (0..co).map(|i| 1e-5 * (1 + i % 4) as f32).collect();
        let b: Vec<f32> = (0..co).map(|i| i as f32 * 0.125 - 1.0).collect();
        let relu = co % 2 == 1;
        let resize = resized_from.map(|ihw| {
            Bilinear::new(
                ci,
                ihw,
                (geo.height, geo.width),
                CoordinateMode::HalfPixel,
                Isa::Portable,
            )
            .unwrap()
        });
        let (ih, iw) = resized_from.unwrap_or((geo.height, geo.width));
        let x = activations(&mut rng, ci * ih * iw, &q);
        let seen = match &resize {
            Some(r) => r.reference(&x),
            None => x.clone(),
        };
        let w32: Vec<i32> = w.iter().map(|&v| v as i32).collect();
        let exact = conv_codes_f64(&geo, &q, &seen, &w32, &ws, &b);
        // The f32 combination rounds each plane's sum once: bound by the terms' magnitude.
        let magnitude = {
            let abs: Vec<i32> = w32.iter().map(|v| v.abs()).collect();
            let zero = vec![0.0; co];
            let mut qa = q;
            qa.zero_point = 0;
            let xa: Vec<f32> =
                seen.iter().map(|&v| q.scale * (q.code(v) - q.zero_point).abs() as f32).collect();
            conv_codes_f64(&geo, &qa, &xa, &abs, &ws, &zero)
        };
        let mut first: Option<Vec<f32>> = None;
        for isa in [Isa::Portable].into_iter().chain(fast_isas()) {
            let mut kernel =
                QConv2dW16::new(geo.clone(), q, &w, &ws, Some(&b), isa).unwrap().with_relu(relu);
            if let Some(r) = &resize {
                kernel = kernel.with_input_resize(r.clone()).unwrap();
            }
            let name = kernel.kernel_name();
            assert!(name.contains("_w16"), "{name}");
            assert_eq!(name.contains("_ones"), top > BALANCED_MAX, "{name}");
            for threads in [1, 2] {
                let mut got = vec![f32::NAN; exact.len()];
                pool(threads).install(|| kernel.run(&x, &mut got, threads)).unwrap();
                for (i, ((&y, &e), &m)) in got.iter().zip(&exact).zip(&magnitude).enumerate() {
                    let e = if relu { e.max(0.0) } else { e };
                    assert!(
                        (y as f64 - e).abs() <= 2e-6 * (m + e.abs()) + 1e-6,
                        "{name} {geo:?} threads {threads}: {y} vs definition {e} at {i}"
                    );
                }
                match &first {
                    None => first = Some(got),
                    Some(f) => assert!(
                        f.iter().zip(&got).all(|(a, b)| a.to_bits() == b.to_bits()),
                        "{name} threads {threads}: not the reference's bits"
                    ),
                }
            }
        }
    }
    // Bad shapes are errors.
    let geo = g(4, 2, 5, 5, 3, 1);
    let e = QConv2dW16::new(geo.clone(), uint8, &[0; 71], &[0.1], None, Isa::Portable).unwrap_err();
    assert!(e.to_string().contains("16-bit weight has 71 values"), "{e}");
    let e =
        QConv2dW16::new(geo, uint8, &[0; 72], &[0.1, 0.2, 0.3], None, Isa::Portable).unwrap_err();
    assert!(e.to_string().contains("weight scale has 3 values"), "{e}");
}

#[test]
fn convolutions_on_a_resized_input_match_resize_then_convolve() {
    use edge_depth_kernels::resize::{Bilinear, CoordinateMode};
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    let int8 = ActivationQuant::int8(0.04, 3);
    let wide = ActivationQuant::int16(0.0002, 0);
    // (channels, out channels, input hw, resized hw, kernel, mode, quantization): AMX direct
    // with whole and partial k-steps, AVX-512 (narrow), 1x1, an odd down-sample, the head's
    // 16-bit 3x3 after its up-sample.
    let cases = [
        (128, 32, (6, 17), (12, 34), 3, CoordinateMode::AlignCorners, int8),
        (70, 20, (5, 9), (10, 18), 3, CoordinateMode::HalfPixel, int8),
        (12, 9, (7, 11), (14, 22), 3, CoordinateMode::AlignCorners, int8),
        (64, 16, (9, 13), (18, 26), 1, CoordinateMode::HalfPixel, int8),
        (8, 5, (9, 13), (5, 7), 3, CoordinateMode::HalfPixel, int8),
        (16, 8, (7, 11), (14, 22), 3, CoordinateMode::AlignCorners, wide),
    ];
    for (ci, co, ihw, ohw, k, mode, q) in cases {
        let geo = Conv2dGeometry {
            in_channels: ci,
            out_channels: co,
            height: ohw.0,
            width: ohw.1,
            kernel: [k, k],
            stride: [1, 1],
            dilation: [1, 1],
            pads: [k / 2; 4],
        };
        let resize = Bilinear::new(ci, ihw, ohw, mode, Isa::Portable).unwrap();
        let x = activations(&mut rng, ci * ihw.0 * ihw.1, &q);
        let w = weights(&mut rng, co * ci * k * k);
        let ws: Vec<f32> = (0..co).map(|i| 0.002 * (1 + i % 3) as f32).collect();
        let mut resized = vec![0f32; ci * ohw.0 * ohw.1];
        resize.run(&x, &mut resized, 1).unwrap();
        assert_eq!(resized, resize.reference(&x), "the resize's vector and scalar rows");
        let (ho, wo) = geo.output().unwrap();
        let mut expected = vec![0f32; co * ho * wo];
        QConv2d::new(geo.clone(), q, w.clone(), &ws, None, Isa::Portable)
            .unwrap()
            .run(&resized, &mut expected, 1)
            .unwrap();
        for isa in [Isa::Portable].into_iter().chain(fast_isas()) {
            let kernel = QConv2d::new(geo.clone(), q, w.clone(), &ws, None, isa)
                .unwrap()
                .with_input_resize(resize.clone())
                .unwrap();
            assert!(kernel.kernel_name().contains("_on_bilinear"), "{}", kernel.kernel_name());
            assert!(
                kernel.run(&resized, &mut vec![0f32; expected.len()], 1).is_err(),
                "the resized size is not the input size"
            );
            for threads in [1, 2] {
                let mut got = vec![f32::NAN; expected.len()];
                pool(threads).install(|| kernel.run(&x, &mut got, threads)).unwrap();
                for (i, (&g, &e)) in got.iter().zip(&expected).enumerate() {
                    assert!(
                        g.to_bits() == e.to_bits(),
                        "{} {geo:?} threads {threads}: {g} != {e} at {i}",
                        kernel.kernel_name()
                    );
                }
            }
        }
        let wrong = Bilinear::new(ci, ihw, (ohw.0 + 1, ohw.1), mode, Isa::Portable).unwrap();
        let e = QConv2d::new(geo.clone(), q, w.clone(), &ws, None, Isa::Portable)
            .unwrap()
            .with_input_resize(wrong)
            .unwrap_err();
        assert!(e.to_string().contains("cannot feed a convolution"), "{e}");
    }
}

#[test]
fn matrix_products_match_the_reference() {
    matrix_products_case(11, weights, &[]);
}

/// Matrix products with weights within +-32: the byte-pair step on AVX2 (see the convolution
/// test above), the reference's bits everywhere.
#[test]
fn six_bit_weights_take_the_byte_step_in_matrix_products() {
    fn six_bit(rng: &mut ChaCha8Rng, n: usize) -> Vec<i8> {
        (0..n)
            .map(|i| if i % 3 == 0 { [-32, 32][i % 2] } else { rng.gen_range(-32..=32) })
            .collect()
    }
    matrix_products_case(12, six_bit, &[(Isa::Avx2, "_bytes"), (Isa::Neon, "_w6")]);
}

/// Every shape and quantization of the matrix-product tests with the weights of `weights`;
/// on each family of `names` the kernel's name contains its string.
fn matrix_products_case(
    seed: u64,
    weights: fn(&mut ChaCha8Rng, usize) -> Vec<i8>,
    names: &[(Isa, &str)],
) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let quants = [
        ActivationQuant::int8(0.04, 0),
        ActivationQuant::int8(0.01, 5),
        ActivationQuant::uint8(0.02, 128),
    ];
    // Odd sizes against every blocking: rows (6 / 4), columns (64 / 16), K (4 / 16 bytes), and
    // several 32-row AMX blocks with partial last ones.
    let shapes = [
        (1, 1, 1),
        (5, 3, 15),
        (6, 4, 16),
        (7, 5, 17),
        (13, 64, 64),
        (37, 70, 65),
        (12, 96, 130),
        (8, 256, 48),
        (3, 17, 33),
        (70, 200, 45),
        (33, 130, 70),
        (131, 200, 40),
        (250, 128, 97),
    ];
    for (i, &(m, k, n)) in shapes.iter().enumerate() {
        let q = quants[i % quants.len()];
        let x = activations(&mut rng, m * k, &q);
        let w = weights(&mut rng, k * n);
        let ws: Vec<f32> = (0..n).map(|c| 0.002 * (1 + c % 3) as f32).collect();
        let b: Vec<f32> = (0..n).map(|c| c as f32 * 0.1).collect();
        let reference = QLinear::new(k, n, q, w.clone(), &ws, Some(&b), Isa::Portable).unwrap();
        let mut expected = vec![0f32; m * n];
        reference.run(&x, m, &mut expected, 1).unwrap();
        for r in 0..m {
            for c in 0..n {
                let d: f64 = (0..k)
                    .map(|kk| {
                        (q.quantize(x[r * k + kk]) as i32 - q.zero_point) as f64
                            * q.scale as f64
                            * w[kk * n + c] as f64
                            * ws[c] as f64
                    })
                    .sum::<f64>()
                    + b[c] as f64;
                let e = expected[r * n + c] as f64;
                assert!(
                    (e - d).abs() <= 1e-4 * d.abs().max(1.0),
                    "{m}x{k}x{n}: reference {e} vs definition {d}"
                );
            }
        }
        // The residual is added after the bias, in f32: exactly `product + residual`.
        let residual: Vec<f32> = (0..m * n).map(|i| (i % 23) as f32 * 0.37 - 4.0).collect();
        let with_residual: Vec<f32> =
            expected.iter().zip(&residual).map(|(&e, &r)| e + r).collect();
        for isa in [Isa::Portable].into_iter().chain(fast_isas()) {
            let kernel = QLinear::new(k, n, q, w.clone(), &ws, Some(&b), isa).unwrap();
            for (family, name) in names.iter().filter(|(f, _)| *f == isa) {
                assert!(kernel.kernel_name().contains(name), "{family}: {}", kernel.kernel_name());
            }
            for threads in [1, 2] {
                let mut got = vec![f32::NAN; m * n];
                pool(threads).install(|| kernel.run(&x, m, &mut got, threads)).unwrap();
                for (j, (&g, &e)) in got.iter().zip(&expected).enumerate() {
                    assert!(
                        g.to_bits() == e.to_bits(),
                        "{} {m}x{k}x{n} threads {threads}: {g} != {e} at {j}",
                        kernel.kernel_name()
                    );
                }
                pool(threads)
                    .install(|| kernel.run_adding(&x, m, Some(&residual), &mut got, threads))
                    .unwrap();
                for (j, (&g, &e)) in got.iter().zip(&with_residual).enumerate() {
                    assert!(
                        g.to_bits() == e.to_bits(),
                        "{} {m}x{k}x{n} + residual, threads {threads}: {g} != {e} at {j}",
                        kernel.kernel_name()
                    );
                }
            }
            // A layer norm of the input rows, done while quantizing: the product of the
            // normalised rows.
            let norm = edge_depth_kernels::norm::LayerNorm::new(
                k,
                1e-5,
                (0..k).map(|i| 0.5 + (i % 7) as f32 * 0.1).collect(),
                (0..k).map(|i| (i % 5) as f32 * 0.2 - 0.4).collect(),
                Isa::Portable,
            )
            .unwrap();
            let mut normalized = vec![0f32; m * k];
            norm.run(&x, &mut normalized, 1).unwrap();
            let mut expected_normed = vec![0f32; m * n];
            kernel.run(&normalized, m, &mut expected_normed, 1).unwrap();
            let on_norm = kernel.clone().with_input_layer_norm(norm).unwrap();
            assert!(on_norm.kernel_name().ends_with("_on_layer_norm"), "{}", on_norm.kernel_name());
            for threads in [1, 2] {
                let mut got = vec![f32::NAN; m * n];
                pool(threads).install(|| on_norm.run(&x, m, &mut got, threads)).unwrap();
                for (j, (&g, &e)) in got.iter().zip(&expected_normed).enumerate() {
                    assert!(
                        g.to_bits() == e.to_bits(),
                        "{} {m}x{k}x{n} threads {threads}: {g} != {e} at {j}",
                        on_norm.kernel_name()
                    );
                }
            }
            let wrong = edge_depth_kernels::norm::LayerNorm::new(
                k + 1,
                1e-5,
                vec![1.0; k + 1],
                vec![0.0; k + 1],
                Isa::Portable,
            )
            .unwrap();
            assert!(kernel.clone().with_input_layer_norm(wrong).is_err());
            let short = &residual[..m * n - 1];
            let e = kernel.run_adding(&x, m, Some(short), &mut vec![0f32; m * n], 1).unwrap_err();
            assert!(e.to_string().contains("residual has"), "{e}");
        }
    }
}

/// GELU after the product: every family (fused in the epilogue or as a pass) against the
/// reference's scalar GELU of the same f32 products.
#[test]
fn matrix_products_with_gelu_match_the_reference() {
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    let q = ActivationQuant::int8(0.04, 0);
    for (m, k, n) in [(37, 70, 65), (50, 128, 96), (3, 17, 33)] {
        let x = activations(&mut rng, m * k, &q);
        let w = weights(&mut rng, k * n);
        let ws: Vec<f32> = (0..n).map(|c| 0.002 * (1 + c % 3) as f32).collect();
        let b: Vec<f32> = (0..n).map(|c| c as f32 * 0.1 - 3.0).collect();
        let plain = QLinear::new(k, n, q, w.clone(), &ws, Some(&b), Isa::Portable).unwrap();
        let mut pre = vec![0f32; m * n];
        plain.run(&x, m, &mut pre, 1).unwrap();
        let reference = plain.clone().with_gelu(true);
        let mut expected = vec![0f32; m * n];
        reference.run(&x, m, &mut expected, 1).unwrap();
        assert!(
            pre.iter().any(|&v| v < -1.0) && pre.iter().any(|&v| v > 1.0),
            "both tails exercised"
        );
        for (&p, &e) in pre.iter().zip(&expected) {
            assert!((edge_depth_kernels::gelu::gelu(p) - e).abs() <= 1e-6, "reference GELU");
        }
        for isa in fast_isas() {
            let kernel =
                QLinear::new(k, n, q, w.clone(), &ws, Some(&b), isa).unwrap().with_gelu(true);
            assert!(kernel.kernel_name().ends_with("_gelu"), "{}", kernel.kernel_name());
            for threads in [1, 2] {
                let mut got = vec![f32::NAN; m * n];
                pool(threads).install(|| kernel.run(&x, m, &mut got, threads)).unwrap();
                for (j, (&g, &e)) in got.iter().zip(&expected).enumerate() {
                    assert!(
                        (g - e).abs() <= 2e-6 * (1.0 + e.abs()),
                        "{} {m}x{k}x{n} threads {threads}: {g} vs {e} at {j}",
                        kernel.kernel_name()
                    );
                }
            }
        }
    }
}

/// The products' extremes: weights at -128 (the high byte plane of 16-bit weights reaches it,
/// and foreign files may) or at -127, against activations saturated at both ends. Two
/// (-128) x (-128) products overflow an i16 lane, so NEON without dotprod must not pair
/// k-groups there (`_unpaired`), while -127 lets it; every family gives the reference's
/// result, and the reference the definition's.
#[test]
fn extreme_codes_give_the_reference_on_every_family() {
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    let q = ActivationQuant::int8(0.05, 0);
    for lowest in [i8::MIN, -127] {
        let weights_near = |rng: &mut ChaCha8Rng, n: usize| -> Vec<i8> {
            (0..n).map(|i| if i % 5 == 4 { rng.gen_range(-128..=127) } else { lowest }).collect()
        };
        let saturated = |rng: &mut ChaCha8Rng, n: usize| -> Vec<f32> {
            (0..n)
                .map(|i| match i % 7 {
                    0..=3 => -1e6,
                    4 => 1e6,
                    5 => 0.0,
                    _ => rng.gen_range(-8.0..8.0),
                })
                .collect()
        };
        let paired = if lowest == i8::MIN { "_unpaired" } else { "" };
        // 3 x 3 over 12 channels: 27 k-groups, pairs across channel groups and one left over.
        let g = geo(12, 9, 7, 15, [3, 3], [1, 1], [1, 1], [1; 4]);
        let (ho, wo) = g.output().unwrap();
        let x = saturated(&mut rng, 12 * 7 * 15);
        let w = weights_near(&mut rng, 9 * 12 * 9);
        let ws = [0.001f32];
        let b: Vec<f32> = (0..9).map(|i| i as f32 * 0.5).collect();
        let reference =
            QConv2d::new(g.clone(), q, w.clone(), &ws, Some(&b), Isa::Portable).unwrap();
        let mut expected = vec![0f32; 9 * ho * wo];
        reference.run(&x, &mut expected, 1).unwrap();
        let exact = conv_qdq_f64(&g, &q, &x, &w, &[0.001; 9], &b);
        for (&e, &d) in expected.iter().zip(&exact) {
            assert!((e as f64 - d).abs() <= 1e-4 * d.abs().max(1.0), "reference {e} vs {d}");
        }
        for isa in fast_isas() {
            let conv = QConv2d::new(g.clone(), q, w.clone(), &ws, Some(&b), isa).unwrap();
            let mut got = vec![f32::NAN; expected.len()];
            conv.run(&x, &mut got, 1).unwrap();
            let name = conv.kernel_name();
            assert!(got.iter().zip(&expected).all(|(a, e)| a.to_bits() == e.to_bits()), "{name}");
            if isa == Isa::Neon {
                assert!(name.starts_with("neon_i8_conv") && name.ends_with(paired), "{name}");
            }
        }
        // A matrix product: K 48 (12 k-groups of 4), 20 columns (a partial second panel).
        let (m, k, n) = (5, 48, 20);
        let x = saturated(&mut rng, m * k);
        let w = weights_near(&mut rng, k * n);
        let reference = QLinear::new(k, n, q, w.clone(), &ws, None, Isa::Portable).unwrap();
        let mut expected = vec![0f32; m * n];
        reference.run(&x, m, &mut expected, 1).unwrap();
        for isa in fast_isas() {
            let linear = QLinear::new(k, n, q, w.clone(), &ws, None, isa).unwrap();
            let mut got = vec![f32::NAN; m * n];
            linear.run(&x, m, &mut got, 1).unwrap();
            let name = linear.kernel_name();
            assert!(got.iter().zip(&expected).all(|(a, e)| a.to_bits() == e.to_bits()), "{name}");
            if isa == Isa::Neon {
                assert!(name.starts_with("neon_i8_matmul") && name.ends_with(paired), "{name}");
            }
        }
    }
}

/// Which fusions each family's matrix-product epilogue does itself is stated as data, shown in
/// the kernel's name (`_gelu` in the epilogue, `_then_gelu` as a pass), and the same result
/// either way: GELU and the residual, fused or not, against the reference's passes.
#[test]
fn each_familys_epilogue_is_stated_named_and_gives_the_reference() {
    use edge_depth_kernels::isa::Epilogue;
    let expected = |isa: Isa| match isa {
        Isa::Amx | Isa::Avx512Vnni | Isa::Avx2Vnni | Isa::Avx2 => {
            Epilogue { gelu: true, residual: true }
        }
        Isa::NeonDotprod | Isa::Neon | Isa::Portable => Epilogue { gelu: false, residual: false },
    };
    let mut rng = ChaCha8Rng::seed_from_u64(41);
    let q = ActivationQuant::uint8(0.03, 100);
    let (m, k, n) = (13, 40, 35);
    let x = activations(&mut rng, m * k, &q);
    let w = weights(&mut rng, k * n);
    let residual: Vec<f32> = (0..m * n).map(|i| (i % 17) as f32 * 0.25 - 2.0).collect();
    let reference =
        QLinear::new(k, n, q, w.clone(), &[0.004], None, Isa::Portable).unwrap().with_gelu(true);
    let mut want = vec![0f32; m * n];
    reference.run_adding(&x, m, Some(&residual), &mut want, 1).unwrap();
    for isa in Isa::supported() {
        assert_eq!(isa.matmul_epilogue(), expected(isa), "{isa}");
        let kernel = QLinear::new(k, n, q, w.clone(), &[0.004], None, isa).unwrap().with_gelu(true);
        let suffix = if kernel.epilogue().gelu { "_gelu" } else { "_then_gelu" };
        assert!(kernel.kernel_name().ends_with(suffix), "{isa}: {}", kernel.kernel_name());
        let mut got = vec![f32::NAN; m * n];
        kernel.run_adding(&x, m, Some(&residual), &mut got, 2).unwrap();
        for (j, (&g, &e)) in got.iter().zip(&want).enumerate() {
            assert!(
                (g - e).abs() <= 2e-6 * (1.0 + e.abs()),
                "{}: {g} vs {e} at {j}",
                kernel.kernel_name()
            );
        }
    }
}

#[test]
fn bad_parameters_are_errors_not_panics() {
    let q = ActivationQuant::int8(0.1, 0);
    let geo = Conv2dGeometry {
        in_channels: 2,
        out_channels: 2,
        height: 2,
        width: 2,
        kernel: [3, 3],
        stride: [1, 1],
        dilation: [1, 1],
        pads: [0; 4],
    };
    let e = QConv2d::new(geo.clone(), q, vec![0; 36], &[1.0], None, Isa::Portable).unwrap_err();
    assert!(e.0.contains("does not fit"), "{e}");
    let ok = Conv2dGeometry { pads: [1; 4], ..geo };
    assert!(QConv2d::new(ok.clone(), q, vec![0; 35], &[1.0], None, Isa::Portable)
        .unwrap_err()
        .0
        .contains("weight has 35"));
    assert!(QConv2d::new(ok.clone(), q, vec![0; 36], &[1.0, 2.0, 3.0], None, Isa::Portable)
        .unwrap_err()
        .0
        .contains("weight scale has 3"));
    assert!(QConv2d::new(
        ok.clone(),
        ActivationQuant::int8(0.0, 0),
        vec![0; 36],
        &[1.0],
        None,
        Isa::Portable
    )
    .is_err());
    let conv = QConv2d::new(ok, q, vec![0; 36], &[1.0], None, Isa::best()).unwrap();
    assert!(conv.run(&[0.0; 7], &mut [0.0; 8], 1).unwrap_err().0.contains("input has 7"));
    let lin = QLinear::new(4, 3, q, vec![0; 12], &[f32::NAN], None, Isa::Portable);
    assert!(lin.unwrap_err().0.contains("not a positive finite"));
    let lin = QLinear::new(4, 3, q, vec![1; 12], &[1.0], None, Isa::best()).unwrap();
    assert!(lin.run(&[0.0; 8], 3, &mut [0.0; 9], 1).unwrap_err().0.contains("input has 8"));
}

#[test]
fn fused_attention_matches_the_materialised_softmax() {
    use edge_depth_kernels::attention::{attention_reference, Attention, AttentionShape};
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let shapes = [
        (1, 1, 1, 1, 1),
        (2, 17, 8, 33, 64),
        (1, 40, 64, 23, 70),
        (3, 9, 70, 16, 130),
        (1, 100, 3, 257, 8),
        (1, 70, 16, 700, 40),
        // Position attention's dk 1; 3 and 5 vectors of 4 columns; key and row remainders.
        (1, 25, 1, 130, 12),
        (1, 7, 5, 6, 20),
        // V narrower than one AVX2 vector (the tiny model's position attention has 8 columns).
        (1, 31, 1, 200, 5),
        (2, 13, 1, 129, 8),
        // Query-lane blocks (dk <= 4, dv <= 8): row remainders, every dk, V of 1..8 columns.
        (1, 61, 1, 300, 8),
        (2, 19, 2, 77, 3),
        (1, 9, 3, 40, 7),
        (1, 33, 4, 129, 1),
        (3, 8, 4, 8, 6),
        (1, 5, 1, 3, 2),
        // 12 and 16 columns: query lanes on NEON (the level-2 position attention: dk 2, dv 16).
        (1, 43, 2, 97, 16),
        (2, 6, 3, 21, 12),
    ];
    // A large scale as well: most exponentials fall below the flush bound.
    let cases = shapes
        .iter()
        .map(|&s| (s, 0.37f32))
        .chain([((1, 40, 1, 90, 8), 60.0), ((1, 17, 3, 50, 4), 25.0)]);
    for ((batch, n, dk, m, dv), scale) in cases {
        let s = AttentionShape { batch, n, dk, m, dv };
        let a: Vec<f32> = (0..batch * n * dk).map(|_| rng.gen_range(-2.0..2.0)).collect();
        let b: Vec<f32> = (0..batch * dk * m).map(|_| rng.gen_range(-2.0..2.0)).collect();
        let v: Vec<f32> = (0..batch * m * dv).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let expected = attention_reference(s, scale, &a, &b, &v);
        for isa in Isa::supported() {
            let kernel = Attention::f32(isa).unwrap();
            #[cfg(target_arch = "x86_64")]
            if matches!(isa, Isa::Avx2 | Isa::Avx2Vnni) {
                let lanes = dk <= 4 && dv <= 8;
                assert_eq!(kernel.kernel_name(&s).contains("query_lanes"), lanes, "{s:?}");
            }
            for threads in [1, 2] {
                let mut got = vec![f32::NAN; expected.len()];
                pool(threads)
                    .install(|| kernel.run(s, scale, &a, &b, &v, &mut got, threads))
                    .unwrap();
                for (i, (&g, &e)) in got.iter().zip(&expected).enumerate() {
                    assert!(
                        (g - e).abs() <= 2e-5 * (1.0 + e.abs()),
                        "{} threads {threads}: {g} vs {e} at {i}",
                        kernel.kernel_name(&s)
                    );
                }
            }
        }
    }
    let s = AttentionShape { batch: 1, n: 2, dk: 2, m: 2, dv: 2 };
    for isa in Isa::supported() {
        assert!(Attention::f32(isa)
            .unwrap()
            .run(s, 1.0, &[0.0; 3], &[0.0; 4], &[0.0; 4], &mut [0.0; 4], 1)
            .unwrap_err()
            .0
            .contains("A has 3"));
    }
    for isa in Isa::ALL.into_iter().filter(|i| !i.is_supported()) {
        assert!(Attention::f32(isa).unwrap_err().0.contains("do not run on this CPU"));
    }
    // On aarch64 every family's f32 attention is the NEON block where V's columns make whole
    // vectors, and the plain one elsewhere (both checked above).
    #[cfg(target_arch = "aarch64")]
    for isa in Isa::supported() {
        let k = Attention::f32(isa).unwrap();
        let shape = |dv| AttentionShape { batch: 1, n: 4, dk: 2, m: 4, dv };
        assert!(k.kernel_name(&shape(8)).starts_with("neon_softmax_attention_f32"), "{isa}");
        let lanes = |dk, dv| k.kernel_name(&AttentionShape { batch: 1, n: 4, dk, m: 4, dv });
        assert!(lanes(1, 8).starts_with("neon_softmax_attention_f32_query_lanes"), "{isa}");
        assert!(lanes(2, 16).contains("query_lanes") && lanes(1, 12).contains("query_lanes"));
        assert!(!lanes(5, 8).contains("query_lanes") && !lanes(1, 10).contains("query_lanes"));
        assert!(!lanes(1, 20).contains("query_lanes"), "{isa}");
        assert!(k.kernel_name(&shape(70)).starts_with("fused_softmax_attention_f32"), "{isa}");
    }
}

/// bf16 attention against the f64 reference: rounding Q, K, P and V to 8-bit mantissas moves
/// each output by a fraction of a percent of max |V|; a wrong layout or softmax moves it by
/// tens of percent.
#[test]
fn bf16_attention_stays_within_bf16_rounding_of_the_reference() {
    use edge_depth_kernels::attention::{
        attention_reference, Attention, AttentionPrecision, AttentionShape,
    };
    let kernel = match Attention::new(AttentionPrecision::Bf16, Isa::best()) {
        Ok(k) => k,
        Err(e) => {
            assert!(!AttentionPrecision::bf16_supported() && e.0.contains("AMX-BF16"), "{e}");
            eprintln!("no AMX-BF16 on this CPU: only the error path was checked");
            return;
        }
    };
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    // Odd sizes everywhere: partial query blocks, key chunks, k-steps and column tiles; a head
    // count; dk 8 as position attention has it, 64 as ViT; 7680 keys in the largest.
    let shapes = [
        (1, 1, 1, 1, 1),
        (2, 17, 8, 33, 64),
        (1, 40, 64, 23, 70),
        (3, 9, 70, 16, 130),
        (1, 100, 3, 257, 8),
        (12, 50, 64, 481, 64),
        (1, 33, 8, 7680, 64),
        (1, 20, 24, 120, 192),
    ];
    for (batch, n, dk, m, dv) in shapes {
        let s = AttentionShape { batch, n, dk, m, dv };
        let a: Vec<f32> = (0..batch * n * dk).map(|_| rng.gen_range(-2.0..2.0)).collect();
        let b: Vec<f32> = (0..batch * dk * m).map(|_| rng.gen_range(-2.0..2.0)).collect();
        // Offset values, so that an unnormalised or wrongly normalised softmax shows.
        let v: Vec<f32> = (0..batch * m * dv).map(|_| rng.gen_range(-1.0..3.0)).collect();
        let scale = 0.37;
        let expected = attention_reference(s, scale, &a, &b, &v);
        for threads in [1, 2] {
            let mut got = vec![f32::NAN; expected.len()];
            pool(threads).install(|| kernel.run(s, scale, &a, &b, &v, &mut got, threads)).unwrap();
            let worst = got.iter().zip(&expected).map(|(g, e)| (g - e).abs()).fold(0f32, f32::max);
            eprintln!("{s:?} threads {threads}: worst {worst}");
            assert!(worst <= 0.03, "{s:?} threads {threads}: worst error {worst} (|V| <= 3)");
            assert!(got.iter().all(|g| g.is_finite()));
        }
    }
    // Scores growing along the keys (by 1 every 16 keys, up to 249: integers that bf16 holds
    // exactly): the context is rescaled every 256 keys.
    let s = AttentionShape { batch: 1, n: 16, dk: 1, m: 4000, dv: 16 };
    let a = vec![1.0f32; 16];
    let b: Vec<f32> = (0..4000).map(|j| (j / 16) as f32).collect();
    let v: Vec<f32> = (0..4000 * 16).map(|i| ((i / 16) % 7) as f32).collect();
    let expected = attention_reference(s, 1.0, &a, &b, &v);
    let mut got = vec![0f32; expected.len()];
    kernel.run(s, 1.0, &a, &b, &v, &mut got, 1).unwrap();
    let worst = got.iter().zip(&expected).map(|(g, e)| (g - e).abs()).fold(0f32, f32::max);
    eprintln!("growing scores: worst {worst}");
    assert!(worst <= 0.01, "growing scores: worst error {worst}");
}

/// Interleaved heads read in place (one fused QKV buffer, the output [samples][tokens][heads][dv])
/// give the dense result, in f32 and in bf16.
#[test]
fn attention_reads_interleaved_heads_in_place() {
    use edge_depth_kernels::attention::{
        attention_reference, Attention, AttentionLayout, AttentionPrecision, AttentionShape,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    for (samples, tokens, heads, d) in [(1, 481, 12, 64), (2, 37, 3, 24), (1, 5, 2, 7)] {
        let c = heads * d;
        let qkv: Vec<f32> =
            (0..samples * tokens * 3 * c).map(|_| rng.gen_range(-1.5..1.5)).collect();
        let s = AttentionShape { batch: samples * heads, n: tokens, dk: d, m: tokens, dv: d };
        let layout = AttentionLayout::interleaved_heads(
            &s,
            heads,
            tokens,
            tokens,
            [3 * c; 3],
            [0, c, 2 * c],
        );
        // The same attention from dense copies: a [b][t][d], b = K^T [b][d][t], v [b][t][d].
        let at = |n: usize, t: usize, h: usize, part: usize, e: usize| {
            qkv[(n * tokens + t) * 3 * c + part * c + h * d + e]
        };
        let (mut a, mut b, mut v) = (Vec::new(), vec![0f32; s.batch * d * tokens], Vec::new());
        for n in 0..samples {
            for h in 0..heads {
                let bi = n * heads + h;
                for t in 0..tokens {
                    for e in 0..d {
                        a.push(at(n, t, h, 0, e));
                        b[(bi * d + e) * tokens + t] = at(n, t, h, 1, e);
                        v.push(at(n, t, h, 2, e));
                    }
                }
            }
        }
        let dense = attention_reference(s, 0.3, &a, &b, &v);
        let mut kernels: Vec<(Attention, f32)> =
            Isa::supported().into_iter().map(|isa| (Attention::f32(isa).unwrap(), 2e-5)).collect();
        if AttentionPrecision::bf16_supported() {
            kernels.push((Attention::new(AttentionPrecision::Bf16, Isa::best()).unwrap(), 0.03));
        }
        for (kernel, tolerance) in kernels {
            let precision = kernel.kernel_name(&s);
            for threads in [1, 2] {
                let mut got = vec![f32::NAN; samples * tokens * c];
                pool(threads)
                    .install(|| {
                        kernel.run_strided(s, &layout, 0.3, &qkv, &qkv, &qkv, &mut got, threads)
                    })
                    .unwrap();
                for n in 0..samples {
                    for h in 0..heads {
                        for t in 0..tokens {
                            for e in 0..d {
                                let (g, x) = (
                                    got[((n * tokens + t) * heads + h) * d + e],
                                    dense[(((n * heads + h) * tokens) + t) * d + e],
                                );
                                assert!(
                                    (g - x).abs() <= tolerance * (1.0 + x.abs()),
                                    "{precision} threads {threads}: {g} vs {x}"
                                );
                            }
                        }
                    }
                }
            }
        }
        // An output buffer too short for the layout is an error, not a write past its end.
        let e = Attention::f32(Isa::best())
            .unwrap()
            .run_strided(
                s,
                &layout,
                0.3,
                &qkv,
                &qkv,
                &qkv,
                &mut vec![0f32; samples * tokens * c - 1],
                1,
            )
            .unwrap_err();
        assert!(e.0.contains("output has"), "{e}");
    }
}

/// The few-output 1x1 conv against its definition, with and without ReLU, over chunk edges.
#[test]
fn pointwise_conv_matches_its_definition() {
    use edge_depth_kernels::pointwise::Pointwise;
    let mut rng = ChaCha8Rng::seed_from_u64(19);
    for (batch, ci, co, plane, relu) in
        [(1, 32, 1, 122_880, true), (2, 5, 4, 4097, false), (1, 1, 2, 3, true)]
    {
        let x: Vec<f32> = (0..batch * ci * plane).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let w: Vec<f32> = (0..co * ci).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let b: Vec<f32> = (0..co).map(|_| rng.gen_range(-0.5..0.5)).collect();
        for (k, threads) in Isa::supported().into_iter().flat_map(|isa| {
            [1, 2].map(|t| {
                (Pointwise::new(ci, co, w.clone(), Some(b.clone()), relu, isa).unwrap(), t)
            })
        }) {
            let mut got = vec![f32::NAN; batch * co * plane];
            pool(threads).install(|| k.run(&x, batch, plane, &mut got, threads)).unwrap();
            for n in 0..batch {
                for o in 0..co {
                    for p in (0..plane).step_by(97).chain([plane - 1]) {
                        let d = b[o] as f64
                            + (0..ci)
                                .map(|c| w[o * ci + c] as f64 * x[(n * ci + c) * plane + p] as f64)
                                .sum::<f64>();
                        let d = if relu { d.max(0.0) } else { d };
                        let g = got[(n * co + o) * plane + p] as f64;
                        assert!(
                            (g - d).abs() < 1e-4,
                            "{:?} {batch}x{ci}->{co} at {p}: {g} vs {d}",
                            k.isa
                        );
                    }
                }
            }
        }
    }
    assert!(Pointwise::new(4, 5, vec![0.0; 20], None, false, Isa::Portable)
        .unwrap_err()
        .0
        .contains("1 to 4 outputs"));
    let k = Pointwise::new(2, 1, vec![1.0; 2], None, false, Isa::best()).unwrap();
    assert!(k.run(&[0.0; 5], 1, 3, &mut [0.0; 3], 1).unwrap_err().0.contains("input has 5"));
}

/// Group norm and layer norm against their definitions in f64, on activations with a large
/// mean (where a one-pass E[x^2] - E[x]^2 variance would cancel).
#[test]
fn group_and_layer_norm_match_their_definitions() {
    use edge_depth_kernels::norm::{GroupNorm, LayerNorm};
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    for (batch, channels, spatial, groups, relu) in [
        (1, 64, 7680, 32, true),
        (2, 6, 5, 3, false),
        (1, 32, 1, 32, true),
        (1, 256, 121, 32, false),
    ] {
        let x: Vec<f32> = (0..batch * channels * spatial)
            .map(|_| rng.gen_range(-1.0..1.0) * 3.0 + 40.0)
            .collect();
        let gamma: Vec<f32> = (0..channels).map(|_| rng.gen_range(-2.0..2.0)).collect();
        let beta: Vec<f32> = (0..channels).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let per = channels / groups * spatial;
        let mut expected = vec![0f32; x.len()];
        for (g, (xg, eg)) in x.chunks(per).zip(expected.chunks_mut(per)).enumerate() {
            let mean = xg.iter().map(|&v| v as f64).sum::<f64>() / per as f64;
            let var = xg.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / per as f64;
            for (i, (&v, e)) in xg.iter().zip(eg.iter_mut()).enumerate() {
                let c = (g % groups) * (channels / groups) + i / spatial;
                let y = (v as f64 - mean) / (var + 1e-5).sqrt() * gamma[c] as f64 + beta[c] as f64;
                *e = if relu { y.max(0.0) } else { y } as f32;
            }
        }
        for (isa, threads) in Isa::supported().into_iter().flat_map(|isa| [(isa, 1), (isa, 2)]) {
            let p = GroupNorm::new(
                batch,
                channels,
                spatial,
                groups,
                1e-5,
                gamma.clone(),
                beta.clone(),
                relu,
                isa,
            )
            .unwrap();
            let mut got = vec![f32::NAN; x.len()];
            pool(threads).install(|| p.run(&x, &mut got, threads)).unwrap();
            let worst = got.iter().zip(&expected).map(|(g, e)| (g - e).abs()).fold(0f32, f32::max);
            assert!(
                worst < 2e-4,
                "{isa} group norm {batch}x{channels}x{spatial}/{groups}: worst {worst}"
            );
        }
    }
    // With a residual added before the ReLU: relu(norm(x) + r).
    let (channels, spatial) = (8, 50);
    let x: Vec<f32> = (0..channels * spatial).map(|_| rng.gen_range(-1.0..1.0)).collect();
    let r: Vec<f32> = (0..channels * spatial).map(|_| rng.gen_range(-1.0..1.0)).collect();
    for isa in Isa::supported() {
        let plain = GroupNorm::new(
            1,
            channels,
            spatial,
            4,
            1e-5,
            vec![0.7; channels],
            vec![0.1; channels],
            false,
            isa,
        )
        .unwrap();
        let mut normed = vec![0f32; x.len()];
        plain.run(&x, &mut normed, 1).unwrap();
        let with_relu = GroupNorm { relu: true, ..plain.clone() };
        let mut got = vec![0f32; x.len()];
        with_relu.run_with_residual(&x, Some(&r), &mut got, 2).unwrap();
        for ((g, n), r) in got.iter().zip(&normed).zip(&r) {
            assert!((g - (n + r).max(0.0)).abs() < 1e-6, "{isa}: {g} vs relu({n} + {r})");
        }
    }
    let with_relu = GroupNorm::new(
        1,
        channels,
        spatial,
        4,
        1e-5,
        vec![0.7; channels],
        vec![0.1; channels],
        true,
        Isa::best(),
    )
    .unwrap();
    let mut got = vec![0f32; x.len()];
    assert!(with_relu
        .run_with_residual(&x, Some(&r[1..]), &mut got, 1)
        .unwrap_err()
        .0
        .contains("residual"));
    assert!(GroupNorm::new(1, 10, 4, 3, 1e-5, vec![1.0; 10], vec![0.0; 10], false, Isa::Portable)
        .unwrap_err()
        .0
        .contains("do not split"));
    assert!(GroupNorm::new(1, 9, 4, 3, 1e-5, vec![1.0; 8], vec![0.0; 9], false, Isa::Portable)
        .unwrap_err()
        .0
        .contains("8 scales"));
    let p =
        GroupNorm::new(1, 9, 4, 3, 1e-5, vec![1.0; 9], vec![0.0; 9], false, Isa::best()).unwrap();
    assert!(p.run(&[0.0; 35], &mut [0.0; 36], 1).unwrap_err().0.contains("input has 35"));

    for (rows, cols) in [(481, 768), (3, 5), (1, 1)] {
        let x: Vec<f32> = (0..rows * cols).map(|_| rng.gen_range(-1.0..1.0) * 2.0 + 10.0).collect();
        let gamma: Vec<f32> = (0..cols).map(|_| rng.gen_range(-2.0..2.0)).collect();
        let beta: Vec<f32> = (0..cols).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let mut expected = vec![0f32; x.len()];
        for (xr, er) in x.chunks(cols).zip(expected.chunks_mut(cols)) {
            let mean = xr.iter().map(|&v| v as f64).sum::<f64>() / cols as f64;
            let var = xr.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / cols as f64;
            for (c, (&v, e)) in xr.iter().zip(er.iter_mut()).enumerate() {
                *e = ((v as f64 - mean) / (var + 1e-6).sqrt() * gamma[c] as f64 + beta[c] as f64)
                    as f32;
            }
        }
        for (isa, threads) in Isa::supported().into_iter().flat_map(|isa| [(isa, 1), (isa, 2)]) {
            let p = LayerNorm::new(cols, 1e-6, gamma.clone(), beta.clone(), isa).unwrap();
            let mut got = vec![f32::NAN; x.len()];
            pool(threads).install(|| p.run(&x, &mut got, threads)).unwrap();
            let worst = got.iter().zip(&expected).map(|(g, e)| (g - e).abs()).fold(0f32, f32::max);
            assert!(worst < 2e-4, "{isa} layer norm {rows}x{cols}: worst {worst}");
        }
    }
    assert!(LayerNorm::new(4, 1e-6, vec![1.0; 3], vec![0.0; 4], Isa::Portable)
        .unwrap_err()
        .0
        .contains("3 scales"));
    let p = LayerNorm::new(4, 1e-6, vec![1.0; 4], vec![0.0; 4], Isa::best()).unwrap();
    assert!(p.run(&[0.0; 6], &mut [0.0; 6], 1).unwrap_err().0.contains("rows of 4"));
}

#[test]
fn gated_channel_transformation_matches_its_definition() {
    use edge_depth_kernels::norm::Gct;
    let mut rng = ChaCha8Rng::seed_from_u64(29);
    for (batch, channels, spatial) in [(1, 3, 1), (1, 16, 37), (2, 24, 160)] {
        let x: Vec<f32> =
            (0..batch * channels * spatial).map(|_| rng.gen_range(-2.0..2.0)).collect();
        let param = |rng: &mut ChaCha8Rng| {
            (0..channels).map(|_| rng.gen_range(-1.0..1.0)).collect::<Vec<f32>>()
        };
        let (alpha, gamma, beta) = (param(&mut rng), param(&mut rng), param(&mut rng));
        for (isa, threads) in Isa::supported().into_iter().flat_map(|isa| [(isa, 1), (isa, 2)]) {
            let k = Gct::new(
                batch,
                channels,
                spatial,
                1e-5,
                1e-5,
                alpha.clone(),
                gamma.clone(),
                beta.clone(),
                isa,
            )
            .unwrap();
            let mut y = vec![f32::NAN; x.len()];
            pool(threads).install(|| k.run(&x, &mut y, threads)).unwrap();
            for b in 0..batch {
                let plane =
                    |c: usize| &x[(b * channels + c) * spatial..(b * channels + c + 1) * spatial];
                let e: Vec<f64> = (0..channels)
                    .map(|c| {
                        (plane(c).iter().map(|&v| v as f64 * v as f64).sum::<f64>() + 1e-5).sqrt()
                            * alpha[c] as f64
                    })
                    .collect();
                let rms = (e.iter().map(|v| v * v).sum::<f64>() / channels as f64 + 1e-5).sqrt();
                for c in 0..channels {
                    let gate = 1.0 + (e[c] * gamma[c] as f64 / rms + beta[c] as f64).tanh();
                    for (i, &v) in plane(c).iter().enumerate() {
                        let (want, got) =
                            (v as f64 * gate, y[(b * channels + c) * spatial + i] as f64);
                        assert!(
                            (want - got).abs() <= 1e-5 * want.abs().max(1.0),
                            "{isa} {batch}x{channels}x{spatial} threads {threads}: {got} vs {want}"
                        );
                    }
                }
            }
        }
    }
    assert!(Gct::new(1, 4, 8, 1e-5, 1e-5, vec![1.0; 3], vec![1.0; 4], vec![0.0; 4], Isa::Portable)
        .is_err());
    let k = Gct::new(1, 4, 8, 1e-5, 1e-5, vec![1.0; 4], vec![1.0; 4], vec![0.0; 4], Isa::best())
        .unwrap();
    assert!(k.run(&[0.0; 31], &mut [0.0; 32], 1).is_err());
}

#[test]
fn max_pool_matches_its_definition() {
    use edge_depth_kernels::pool::MaxPool2d;
    let mut rng = ChaCha8Rng::seed_from_u64(31);
    // The ResNet stem's 3x3 / 2 with TF-style pads, symmetric pads, none, a rectangular window.
    for (planes, h, w, k, s, pads) in [
        (3, 9, 13, [3, 3], [2, 2], [0, 0, 1, 1]),
        (2, 8, 8, [3, 3], [2, 2], [1, 1, 1, 1]),
        (4, 7, 5, [2, 2], [1, 1], [0; 4]),
        (1, 6, 11, [3, 1], [1, 2], [1, 0, 1, 0]),
        // Rows wide enough for the vector loops of the windows inside the row, and their ends.
        (2, 7, 70, [3, 3], [2, 2], [0, 0, 1, 1]),
        (1, 5, 67, [3, 3], [2, 2], [1, 1, 1, 1]),
        (1, 4, 45, [3, 3], [1, 1], [1, 1, 1, 1]),
        (1, 4, 64, [2, 2], [2, 2], [0; 4]),
        (1, 3, 50, [1, 5], [1, 3], [0, 2, 0, 2]),
    ] {
        let x: Vec<f32> = (0..planes * h * w).map(|_| rng.gen_range(-5.0..5.0)).collect();
        let (oh, ow) = MaxPool2d::new(planes, (h, w), k, s, pads, Isa::Portable).unwrap().output;
        assert_eq!(
            (oh, ow),
            ((h + pads[0] + pads[2] - k[0]) / s[0] + 1, (w + pads[1] + pads[3] - k[1]) / s[1] + 1)
        );
        for (isa, threads) in Isa::supported().into_iter().flat_map(|isa| [(isa, 1), (isa, 2)]) {
            let p = MaxPool2d::new(planes, (h, w), k, s, pads, isa).unwrap();
            let mut y = vec![f32::NAN; planes * oh * ow];
            pool(threads).install(|| p.run(&x, &mut y, threads)).unwrap();
            for c in 0..planes {
                for oy in 0..oh {
                    for ox in 0..ow {
                        let mut want = f32::NEG_INFINITY;
                        for ky in 0..k[0] {
                            for kx in 0..k[1] {
                                let (iy, ix) = (
                                    (oy * s[0] + ky) as isize - pads[0] as isize,
                                    (ox * s[1] + kx) as isize - pads[1] as isize,
                                );
                                if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < w {
                                    want = want.max(x[(c * h + iy as usize) * w + ix as usize]);
                                }
                            }
                        }
                        assert_eq!(
                            y[(c * oh + oy) * ow + ox],
                            want,
                            "{isa} {planes}x{h}x{w} k {k:?} s {s:?} pads {pads:?} at {c},{oy},{ox}"
                        );
                    }
                }
            }
        }
    }
    assert!(MaxPool2d::new(1, (2, 2), [3, 3], [1, 1], [0; 4], Isa::Portable).is_err());
    assert!(MaxPool2d::new(1, (4, 4), [2, 2], [1, 1], [2, 0, 0, 0], Isa::Portable).is_err());
    let p = MaxPool2d::new(1, (4, 4), [2, 2], [2, 2], [0; 4], Isa::best()).unwrap();
    assert!(p.run(&[0.0; 15], &mut [0.0; 4], 1).is_err());
}

#[test]
fn bilinear_resize_follows_the_onnx_coordinate_modes() {
    use edge_depth_kernels::resize::{Bilinear, CoordinateMode};
    let (c, ih, iw) = (3, 5, 7);
    let x: Vec<f32> = (0..c * ih * iw).map(|i| (i * 13 % 29) as f32).collect();
    let cases = [
        (CoordinateMode::HalfPixel, 10, 14),
        (CoordinateMode::AlignCorners, 9, 13),
        (CoordinateMode::HalfPixel, 3, 4),
        (CoordinateMode::AlignCorners, 1, 1),
        (CoordinateMode::HalfPixel, 11, 37),
    ];
    for (isa, (mode, oh, ow)) in
        Isa::supported().into_iter().flat_map(|isa| cases.map(|c| (isa, c)))
    {
        let r = Bilinear::new(c, (ih, iw), (oh, ow), mode, isa).unwrap();
        let mut got = vec![0f32; c * oh * ow];
        r.run(&x, &mut got, 1).unwrap();
        // The ONNX definition, in f64.
        let coord = |o: usize, inp: usize, out: usize| -> f64 {
            match mode {
                CoordinateMode::HalfPixel => {
                    ((o as f64 + 0.5) * inp as f64 / out as f64 - 0.5).clamp(0.0, (inp - 1) as f64)
                }
                CoordinateMode::AlignCorners if out > 1 => {
                    o as f64 * (inp - 1) as f64 / (out - 1) as f64
                }
                CoordinateMode::AlignCorners => 0.0,
            }
        };
        for ch in 0..c {
            for oy in 0..oh {
                for ox in 0..ow {
                    let (y, xx) = (coord(oy, ih, oh), coord(ox, iw, ow));
                    let (y0, x0) = (y.floor() as usize, xx.floor() as usize);
                    let (y1, x1) = ((y0 + 1).min(ih - 1), (x0 + 1).min(iw - 1));
                    let (wy, wx) = (y - y0 as f64, xx - x0 as f64);
                    let p = |yy: usize, xq: usize| x[(ch * ih + yy) * iw + xq] as f64;
                    let e = (1.0 - wy) * ((1.0 - wx) * p(y0, x0) + wx * p(y0, x1))
                        + wy * ((1.0 - wx) * p(y1, x0) + wx * p(y1, x1));
                    let g = got[(ch * oh + oy) * ow + ox] as f64;
                    assert!(
                        (g - e).abs() < 1e-4,
                        "{isa} {mode:?} {oh}x{ow} at {ch},{oy},{ox}: {g} vs {e}"
                    );
                }
            }
        }
    }
}

#[test]
fn amx_takes_the_wide_layers_and_avx512_the_narrow_ones() {
    if !Isa::Amx.is_supported() {
        eprintln!("no AMX-INT8 on this CPU (or the OS refused the tile state): nothing to check");
        return;
    }
    let q = ActivationQuant::int8(0.1, 0);
    let conv = |ci: usize, k: usize| {
        let geo = Conv2dGeometry {
            in_channels: ci,
            out_channels: 8,
            height: 4,
            width: 4,
            kernel: [k, k],
            stride: [1, 1],
            dilation: [1, 1],
            pads: [k / 2; 4],
        };
        QConv2d::new(geo, q, vec![1; 8 * ci * k * k], &[1.0], None, Isa::Amx).unwrap()
    };
    assert_eq!(conv(64, 3).isa(), Isa::Amx, "{}", conv(64, 3).kernel_name());
    assert!(conv(64, 3).kernel_name().starts_with("amx_i8_conv"));
    assert_eq!(conv(16, 3).isa(), Isa::Avx512Vnni, "{}", conv(16, 3).kernel_name());
    assert_eq!(conv(256, 1).isa(), Isa::Avx512Vnni, "{}", conv(256, 1).kernel_name());
    let lin = |k: usize| QLinear::new(k, 8, q, vec![1; 8 * k], &[1.0], None, Isa::Amx).unwrap();
    assert_eq!(lin(128).isa(), Isa::Amx);
    assert!(lin(128).kernel_name().starts_with("amx_i8_matmul"));
    assert_eq!(lin(64).isa(), Isa::Avx512Vnni);
}
