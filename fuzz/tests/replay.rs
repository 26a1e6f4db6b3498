//! The fuzz targets inside the normal test run: every seed (`corpus/<target>/`), every crash the
//! fuzzer found (`regressions/<target>/`, each fixed and kept), and seeded mutations of the seeds
//! (bit flips, cut, spliced and repeated bytes), a few hundred per target, in a few seconds.

use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn files(kind: &str, target: &str) -> Vec<(PathBuf, Vec<u8>)> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join(kind).join(target);
    let Ok(entries) = std::fs::read_dir(&dir) else { return Vec::new() };
    let mut out: Vec<(PathBuf, Vec<u8>)> = entries
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_file())
        .map(|p| (p.clone(), std::fs::read(&p).unwrap()))
        .collect();
    out.sort();
    out
}

fn mutate(rng: &mut ChaCha8Rng, seed: &[u8], seeds: &[(PathBuf, Vec<u8>)]) -> Vec<u8> {
    let mut v = seed.to_vec();
    for _ in 0..rng.gen_range(1..=4) {
        let at = if v.is_empty() { 0 } else { rng.gen_range(0..v.len()) };
        match rng.gen_range(0..6) {
            0 if !v.is_empty() => v[at] ^= 1 << rng.gen_range(0..8),
            1 if !v.is_empty() => {
                v[at] = [0x00, 0xFF, 0x7F, 0x80, b'\n', b' ', b'9'][rng.gen_range(0..7)]
            }
            2 => v.truncate(at),
            3 => {
                let (_, other) = &seeds[rng.gen_range(0..seeds.len())];
                let from = rng.gen_range(0..=other.len());
                v.splice(at..at, other[from..].iter().copied().take(64));
            }
            4 if !v.is_empty() => {
                let end = (at + rng.gen_range(1..16)).min(v.len());
                let chunk = v[at..end].to_vec();
                for _ in 0..rng.gen_range(1..8) {
                    v.splice(at..at, chunk.iter().copied());
                }
            }
            _ => v.insert(at, rng.gen()),
        }
    }
    v
}

#[test]
fn every_target_has_seeds() {
    for (name, _) in edge_depth_fuzz::TARGETS {
        assert!(!files("corpus", name).is_empty(), "corpus/{name}/ has no seed");
        for (path, bytes) in files("corpus", name) {
            assert!(
                bytes.len() < 100 * 1024,
                "{}: seeds stay small ({} bytes)",
                path.display(),
                bytes.len()
            );
        }
    }
}

#[test]
fn seeds_and_found_crashes_replay_without_panic() {
    for (name, run) in edge_depth_fuzz::TARGETS {
        for (path, bytes) in files("corpus", name).into_iter().chain(files("regressions", name)) {
            eprintln!("{}", path.display());
            run(&bytes);
        }
    }
}

#[test]
fn seeded_mutations_run_without_panic() {
    for (name, run) in edge_depth_fuzz::TARGETS {
        let seeds = files("corpus", name);
        // Lowering builds a tract plan (milliseconds): the mutations stop at preparation.
        let run: &dyn Fn(&[u8]) =
            if *name == "onnx" { &|d: &[u8]| edge_depth_fuzz::onnx_with(d, false) } else { run };
        let rounds = if *name == "onnx" { 60 } else { 300 };
        let mut rng = ChaCha8Rng::seed_from_u64(18);
        for _ in 0..rounds {
            let (_, seed) = &seeds[rng.gen_range(0..seeds.len())];
            run(&mutate(&mut rng, seed, &seeds));
        }
    }
}

/// The real graph (micro MonoFormer), whole and with protobuf bytes flipped, cut and spliced:
/// decoding, validation and preparation must refuse or accept it, never panic.
#[test]
fn mutated_real_model_is_prepared_or_refused() {
    let model = edge_depth_fuzz::micro_monoformer().unwrap();
    // The unmutated model goes all the way through lowering into a tract plan and runs.
    let loaded =
        edge_depth_runtime::model::load_model_bytes(Path::new("micro.onnx"), &model).unwrap();
    let session = edge_depth_runtime::session::Session::new(&loaded, &Default::default()).unwrap();
    let depth =
        session.infer(&image::RgbImage::from_pixel(40, 30, image::Rgb([90, 120, 200]))).unwrap();
    assert_eq!((depth.width, depth.height), (32, 32));
    edge_depth_fuzz::onnx(&model);
    let seeds = vec![(PathBuf::from("micro"), model.clone())];
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for _ in 0..40 {
        edge_depth_fuzz::onnx_with(&mutate(&mut rng, &model, &seeds), false);
    }
}

/// The foreign exports and peer-quantized files (tests/fixtures/foreign: timm's hybrid through
/// the TorchScript exporter and onnxsim, ONNX Runtime's and NNCF's QDQ files), with protobuf
/// bytes flipped, cut and spliced: the preparation passes they exercise (ReduceMean and shape
/// folding, Gemm and readout rewrites with int8-coded weights) and, for some, the int8 stages
/// (constants stored as codes, pairs moved and absorbed) must refuse or accept, never panic.
#[test]
fn mutated_foreign_files_are_prepared_or_refused() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/foreign");
    let names = [
        "micro.torchscript.onnx",
        "micro.torchscript.sim.ort.onnx",
        "micro.torchscript.sim.nncf.onnx",
    ];
    let seeds: Vec<(PathBuf, Vec<u8>)> =
        names.iter().map(|n| (dir.join(n), std::fs::read(dir.join(n)).unwrap())).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    for round in 0..30 {
        let (_, seed) = &seeds[round % seeds.len()];
        // every fifth input goes on through the int8 stages into a tract plan
        edge_depth_fuzz::onnx_with(&mutate(&mut rng, seed, &seeds), round % 5 == 0);
    }
}
