//! The float convolution on every family this CPU runs against the definition in f64: every
//! output written, each within float rounding of the exact sum, across the shapes that reach
//! every path (tile widths and partial vectors, partial channel blocks, input chunks, bands of
//! one row and of many, several channel groups, batches, threads).

use edge_depth_kernels::{Conv2dGeometry, FloatConv, Isa};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn geo(
    ci: usize,
    co: usize,
    h: usize,
    w: usize,
    kernel: [usize; 2],
    pads: [usize; 4],
) -> Conv2dGeometry {
    Conv2dGeometry {
        in_channels: ci,
        out_channels: co,
        height: h,
        width: w,
        kernel,
        stride: [1, 1],
        dilation: [1, 1],
        pads,
    }
}

/// Each output in f64, and the sum of the magnitudes of its terms (the rounding scale).
fn definition(
    g: &Conv2dGeometry,
    x: &[f32],
    weights: &[f32],
    bias: &[f32],
    relu: bool,
) -> (Vec<f64>, Vec<f64>) {
    let (oh, ow) = g.output().unwrap();
    let (kh, kw) = (g.kernel[0], g.kernel[1]);
    let mut y = vec![0f64; g.out_channels * oh * ow];
    let mut scale = vec![0f64; y.len()];
    for o in 0..g.out_channels {
        for r in 0..oh {
            for c in 0..ow {
                let (mut s, mut m) = (bias[o] as f64, bias[o].abs() as f64);
                for i in 0..g.in_channels {
                    for a in 0..kh {
                        for b in 0..kw {
                            let (ih, iw) = (
                                (r + a) as isize - g.pads[0] as isize,
                                (c + b) as isize - g.pads[1] as isize,
                            );
                            if ih < 0 || iw < 0 || ih as usize >= g.height || iw as usize >= g.width
                            {
                                continue;
                            }
                            let xv = x[(i * g.height + ih as usize) * g.width + iw as usize] as f64;
                            let wv = weights[((o * g.in_channels + i) * kh + a) * kw + b] as f64;
                            s += xv * wv;
                            m += (xv * wv).abs();
                        }
                    }
                }
                let at = (o * oh + r) * ow + c;
                y[at] = if relu { s.max(0.0) } else { s };
                scale[at] = m;
            }
        }
    }
    (y, scale)
}

fn check(
    isa: Isa,
    g: Conv2dGeometry,
    batch: usize,
    relu: bool,
    with_bias: bool,
    threads: usize,
    rng: &mut ChaCha8Rng,
) {
    let (oh, ow) = g.output().unwrap();
    let taps = g.kernel[0] * g.kernel[1];
    let x: Vec<f32> =
        (0..batch * g.in_channels * g.height * g.width).map(|_| rng.gen_range(-2.0..2.0)).collect();
    let w: Vec<f32> =
        (0..g.out_channels * g.in_channels * taps).map(|_| rng.gen_range(-0.5..0.5)).collect();
    let bias: Vec<f32> = (0..g.out_channels)
        .map(|_| if with_bias { rng.gen_range(-1.0..1.0) } else { 0.0 })
        .collect();
    let conv = FloatConv::new(g.clone(), &w, with_bias.then_some(&bias[..]), relu, isa).unwrap();
    assert_eq!(conv.output_hw(), (oh, ow));
    let per_out = g.out_channels * oh * ow;
    let mut y = vec![f32::NAN; batch * per_out];
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    pool.install(|| conv.run(&x, batch, &mut y, threads)).unwrap();
    let per_in = g.in_channels * g.height * g.width;
    for b in 0..batch {
        let (want, scale) = definition(&g, &x[b * per_in..(b + 1) * per_in], &w, &bias, relu);
        for (i, (&got, (&want, &scale))) in
            y[b * per_out..(b + 1) * per_out].iter().zip(want.iter().zip(&scale)).enumerate()
        {
            let tol = 1e-5 * scale + 1e-6;
            assert!(
                (got as f64 - want).abs() <= tol,
                "{isa} {g:?} batch item {b} output {i}: {got} against {want} (tolerance {tol:.2e}), {}",
                conv.kernel_name()
            );
        }
    }
}

#[test]
fn float_convolutions_match_the_definition_on_every_family() {
    let mut rng = ChaCha8Rng::seed_from_u64(19);
    let cases = [
        // 3x3 "same" at widths that take every tile (3, 2 and 1 vectors, partial vectors).
        (geo(3, 4, 5, 1, [3, 3], [1, 1, 1, 1]), 1),
        // One vector per row: three rows per spread tile, two rows' vectors left over.
        (geo(4, 5, 5, 6, [3, 3], [1, 1, 1, 1]), 1),
        (geo(4, 5, 4, 6, [3, 3], [1, 1, 1, 1]), 1),
        (geo(5, 7, 6, 8, [3, 3], [1, 1, 1, 1]), 1),
        (geo(8, 9, 4, 13, [3, 3], [1, 1, 1, 1]), 2),
        (geo(16, 4, 3, 24, [3, 3], [1, 1, 1, 1]), 1),
        (geo(16, 5, 3, 31, [3, 3], [1, 1, 1, 1]), 1),
        (geo(7, 6, 5, 40, [3, 3], [1, 1, 1, 1]), 1),
        (geo(6, 8, 2, 80, [3, 3], [1, 1, 1, 1]), 1),
        // More input channels than a chunk, a short last chunk; more outputs than a group.
        (geo(70, 70, 6, 10, [3, 3], [1, 1, 1, 1]), 1),
        (geo(130, 12, 4, 9, [3, 3], [1, 1, 1, 1]), 1),
        // A row so long the band holds one output row and fewer channels.
        (geo(40, 4, 3, 700, [3, 3], [1, 1, 1, 1]), 1),
        // Other kernels and pads: none, asymmetric, 1x1, 1x3, 5x5.
        (geo(9, 6, 7, 11, [3, 3], [0, 0, 0, 0]), 1),
        (geo(9, 6, 7, 11, [3, 3], [1, 0, 2, 1]), 1),
        (geo(12, 10, 5, 17, [1, 1], [0, 0, 0, 0]), 1),
        (geo(12, 10, 5, 17, [1, 3], [0, 1, 0, 1]), 1),
        (geo(6, 5, 9, 12, [5, 5], [2, 2, 2, 2]), 2),
    ];
    for isa in Isa::supported() {
        for (i, (g, batch)) in cases.iter().enumerate() {
            check(isa, g.clone(), *batch, i % 2 == 0, i % 3 != 1, 1 + i % 2, &mut rng);
        }
    }
}

#[test]
fn a_float_convolution_it_does_not_compute_is_an_error_that_says_why() {
    let isa = Isa::Portable;
    let mut g = geo(4, 4, 6, 6, [3, 3], [1, 1, 1, 1]);
    let w = vec![0.1f32; 4 * 4 * 9];
    g.stride = [2, 2];
    assert!(FloatConv::new(g, &w, None, false, isa)
        .unwrap_err()
        .0
        .contains("stride and dilation must be 1"));
    let g = geo(4, 4, 6, 6, [3, 3], [1, 1, 1, 1]);
    assert!(FloatConv::new(g.clone(), &w[1..], None, false, isa)
        .unwrap_err()
        .0
        .contains("143 weights"));
    assert!(FloatConv::new(g.clone(), &w, Some(&[0.0; 3]), false, isa)
        .unwrap_err()
        .0
        .contains("3 biases"));
    let wide = geo(4, 4, 6, 6, [3, 3], [3, 1, 1, 1]);
    assert!(FloatConv::new(wide, &w, None, false, isa)
        .unwrap_err()
        .0
        .contains("as wide as the kernel"));
    let conv = FloatConv::new(g.clone(), &w, None, false, isa).unwrap();
    let mut y = vec![0f32; 4 * 36];
    let e = conv.run(&vec![0f32; 4 * 35], 1, &mut y, 1).unwrap_err();
    assert!(e.0.contains("input has 140 values"), "{e}");
    for unsupported in Isa::ALL.into_iter().filter(|i| !i.is_supported()) {
        assert!(FloatConv::new(g.clone(), &w, None, false, unsupported).is_err());
    }
}
