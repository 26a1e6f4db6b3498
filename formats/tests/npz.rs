//! `gt_depths.npz`: round trips through the fixture writer, hand-written malformed archives, and
//! (with `EDGE_DEPTH_PYTHON` pointing at a Python with numpy) files numpy itself writes.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;

use edge_depth_formats::kitti::fixture;
use edge_depth_formats::kitti::{read_gt_npz, GtMap};
use edge_depth_formats::Error;

fn map(name: &str, w: usize, h: usize, seed: usize) -> GtMap {
    GtMap::new(name, w, h, (0..w * h).map(|i| ((i + seed) % 997) as f32 * 0.25).collect()).unwrap()
}

/// A zip holding the given entries (deflate).
fn zip_with(path: &Path, entries: &[(&str, &[u8])]) {
    let f = std::fs::File::create(path).unwrap();
    let mut z = zip::ZipWriter::new(f);
    for (name, bytes) in entries {
        z.start_file(*name, zip::write::SimpleFileOptions::default()).unwrap();
        z.write_all(bytes).unwrap();
    }
    z.finish().unwrap();
}

fn npy(header: &str, payload: &[u8]) -> Vec<u8> {
    let mut h = header.to_string();
    while !(10 + h.len() + 1).is_multiple_of(64) {
        h.push(' ');
    }
    h.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(h.len() as u16).to_le_bytes());
    out.extend_from_slice(h.as_bytes());
    out.extend_from_slice(payload);
    out
}

fn err_of(path: &Path) -> String {
    let e = read_gt_npz(path).unwrap_err();
    let msg = e.to_string();
    assert!(msg.contains(&path.display().to_string()), "error does not name the file: {msg}");
    msg
}

#[test]
fn ragged_object_array_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("gt_depths.npz");
    let maps = vec![map("a", 7, 3, 0), map("b", 5, 4, 11), map("c", 1242, 375, 5)];
    fixture::write_gt_npz(&p, &maps, true).unwrap();
    let back = read_gt_npz(&p).unwrap();
    assert_eq!(back.len(), 3);
    for (i, (b, m)) in back.iter().zip(&maps).enumerate() {
        assert_eq!((b.width, b.height), (m.width, m.height));
        assert_eq!(b.depth, m.depth);
        assert_eq!(b.name, format!("{}[{i}]", p.display()));
    }
}

#[test]
fn many_elements_use_several_appends_batches() {
    // > 1000 elements: several APPENDS batches.
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("gt_depths.npz");
    let maps: Vec<GtMap> = (0..1203).map(|i| map("m", 2 + i % 3, 1 + i % 2, i)).collect();
    fixture::write_gt_npz(&p, &maps, true).unwrap();
    let back = read_gt_npz(&p).unwrap();
    assert_eq!(back.len(), maps.len());
    assert!(back.iter().zip(&maps).all(|(b, m)| b.depth == m.depth && b.width == m.width));
}

#[test]
fn dense_array_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("gt_depths.npz");
    let maps = vec![map("a", 6, 4, 0), map("b", 6, 4, 3)];
    fixture::write_gt_npz(&p, &maps, false).unwrap();
    let back = read_gt_npz(&p).unwrap();
    assert_eq!(back.len(), 2);
    assert_eq!(back[1].depth, maps[1].depth);
    assert!(fixture::write_gt_npz(&p, &[map("a", 2, 2, 0), map("b", 3, 2, 0)], false).is_err());
}

#[test]
fn dense_float64_big_endian_and_fortran() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("d.npz");
    // (2, 2, 3) big-endian float64: values 0..12 / 2
    let payload: Vec<u8> = (0..12).flat_map(|i| (i as f64 / 2.0).to_be_bytes()).collect();
    zip_with(
        &p,
        &[(
            "data.npy",
            &npy("{'descr': '>f8', 'fortran_order': False, 'shape': (2, 2, 3), }", &payload),
        )],
    );
    let back = read_gt_npz(&p).unwrap();
    assert_eq!((back[1].width, back[1].height), (3, 2));
    assert_eq!(back[1].depth, vec![3.0, 3.5, 4.0, 4.5, 5.0, 5.5]);
    // (2, 3) Fortran order float32: [[1,2,3],[4,5,6]] stored column by column.
    let payload: Vec<u8> =
        [1f32, 4., 2., 5., 3., 6.].iter().flat_map(|v| v.to_le_bytes()).collect();
    zip_with(
        &p,
        &[(
            "data.npy",
            &npy("{'descr': '<f4', 'fortran_order': True, 'shape': (2, 3), }", &payload),
        )],
    );
    assert_eq!(read_gt_npz(&p).unwrap()[0].depth, vec![1., 2., 3., 4., 5., 6.]);
}

#[test]
fn malformed_archives_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();

    let missing = d.join("nope.npz");
    let e = read_gt_npz(&missing).unwrap_err();
    assert!(matches!(e, Error::Missing { .. }) && e.to_string().contains("nope.npz"), "{e}");

    let p = d.join("notzip.npz");
    std::fs::write(&p, b"PK\x03\x04 definitely not a zip").unwrap();
    assert!(err_of(&p).contains("zip"));

    let p = d.join("nokey.npz");
    zip_with(&p, &[("depth.npy", b"x"), ("other.npy", b"y")]);
    let m = err_of(&p);
    assert!(m.contains("`data`") && m.contains("depth") && m.contains("other"), "{m}");

    let p = d.join("magic.npz");
    zip_with(&p, &[("data.npy", b"\x93NUMPX\x01\x00\x10\x00{}")]);
    assert!(err_of(&p).contains("magic"));

    let p = d.join("version.npz");
    zip_with(&p, &[("data.npy", b"\x93NUMPY\x09\x00\x10\x00{}")]);
    assert!(err_of(&p).contains("version 9"));

    let p = d.join("shorthdr.npz");
    zip_with(&p, &[("data.npy", b"\x93NUMPY\x01\x00\x40\x00{'descr'")]);
    assert!(err_of(&p).contains("truncated"));

    let p = d.join("dtype.npz");
    zip_with(
        &p,
        &[(
            "data.npy",
            &npy("{'descr': '<i8', 'fortran_order': False, 'shape': (1, 1, 1), }", &[0; 8]),
        )],
    );
    assert!(err_of(&p).contains("<i8"));

    let p = d.join("struct.npz");
    zip_with(
        &p,
        &[(
            "data.npy",
            &npy("{'descr': [('a', '<f4')], 'fortran_order': False, 'shape': (1,), }", &[0; 4]),
        )],
    );
    assert!(err_of(&p).contains("structured"));

    let p = d.join("shortdata.npz");
    zip_with(
        &p,
        &[(
            "data.npy",
            &npy("{'descr': '<f4', 'fortran_order': False, 'shape': (2, 2, 2), }", &[0; 20]),
        )],
    );
    let m = err_of(&p);
    assert!(m.contains("truncated") && m.contains("map 1"), "{m}");

    let p = d.join("shape.npz");
    zip_with(
        &p,
        &[(
            "data.npy",
            &npy("{'descr': '<f4', 'fortran_order': False, 'shape': (8,), }", &[0; 32]),
        )],
    );
    assert!(err_of(&p).contains("shape"));
}

/// The object-array pickle of a good file, cut or altered.
fn pickle_of(maps: &[GtMap]) -> (String, Vec<u8>) {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("g.npz");
    fixture::write_gt_npz(&p, maps, true).unwrap();
    let mut z = zip::ZipArchive::new(std::fs::File::open(&p).unwrap()).unwrap();
    let mut raw = Vec::new();
    std::io::Read::read_to_end(&mut z.by_name("data.npy").unwrap(), &mut raw).unwrap();
    let hl = u16::from_le_bytes([raw[8], raw[9]]) as usize;
    let header = String::from_utf8(raw[10..10 + hl].to_vec()).unwrap();
    (header, raw[10 + hl..].to_vec())
}

fn with_pickle(path: &Path, header: &str, pickle: &[u8]) {
    let mut b = b"\x93NUMPY\x01\x00".to_vec();
    b.extend_from_slice(&(header.len() as u16).to_le_bytes());
    b.extend_from_slice(header.as_bytes());
    b.extend_from_slice(pickle);
    zip_with(path, &[("data.npy", &b)]);
}

#[test]
fn malformed_pickles_are_errors_not_panics() {
    let dir = tempfile::tempdir().unwrap();
    let (header, good) = pickle_of(&[map("a", 4, 3, 0), map("b", 2, 2, 0)]);
    let p = dir.path().join("p.npz");
    with_pickle(&p, &header, &good);
    assert_eq!(read_gt_npz(&p).unwrap().len(), 2);

    // Every truncation fails cleanly.
    for cut in 0..good.len() {
        with_pickle(&p, &header, &good[..cut]);
        let m = err_of(&p);
        assert!(m.contains("pickle") || m.contains("truncated"), "cut {cut}: {m}");
    }
    // Flipping single bytes never panics.
    for i in 0..good.len() {
        let mut bad = good.clone();
        bad[i] ^= 0x5a;
        with_pickle(&p, &header, &bad);
        let _ = read_gt_npz(&p);
    }
    // A global other than numpy's is refused, not called.
    let evil = b"\x80\x02cos\nsystem\nX\x02\x00\x00\x00lsq\x00\x85R.";
    with_pickle(&p, &header, evil);
    assert!(err_of(&p).contains("os.system"));
    // Unsupported protocol.
    with_pickle(&p, &header, b"\x80\x01N.");
    assert!(err_of(&p).contains("protocol 1"));
    // A pickle that is not an array.
    with_pickle(&p, &header, b"\x80\x04N.");
    assert!(err_of(&p).contains("ndarray"));
    // Header count disagrees with the pickled array.
    with_pickle(&p, &header.replace("(2,)", "(3,)"), &good);
    assert!(err_of(&p).contains("holds 2 elements"));
}

// ---------------------------------------------------------------- numpy itself

fn python() -> Option<PathBuf> {
    match std::env::var_os("EDGE_DEPTH_PYTHON") {
        Some(p) if !p.is_empty() => Some(PathBuf::from(p)),
        _ => {
            println!("skipping numpy cross-check: EDGE_DEPTH_PYTHON is not set (e.g. /root/.cache/edge-depth/venv/bin/python)");
            None
        }
    }
}

fn run_python(py: &Path, script: &str, args: &[&Path]) {
    let out = Command::new(py).arg("-c").arg(script).args(args).output().unwrap();
    assert!(
        out.status.success(),
        "python failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Values both sides can compute exactly: element k, pixel i -> ((k * 7919 + i) % 4093) / 8.
fn expected(k: usize, i: usize) -> f32 {
    ((k * 7919 + i) % 4093) as f32 / 8.0
}

const WRITER: &str = r#"
import sys, io, zipfile, pickle
import numpy as np
out = sys.argv[1]
def elem(k, h, w, dtype, order='C'):
    v = ((k * 7919 + np.arange(h * w)) % 4093) / 8.0
    return np.asfortranarray(v.reshape(h, w).astype(dtype)) if order == 'F' else v.reshape(h, w).astype(dtype)
def ragged(shapes):
    a = np.empty(len(shapes), dtype=object)
    for k, (h, w, dt, order) in enumerate(shapes):
        a[k] = elem(k, h, w, dt, order)
    return a
base = [(3, 5, np.float32, 'C'), (4, 2, np.float64, 'C'), (375, 1242, np.float32, 'C'), (2, 3, '>f4', 'C'), (3, 2, np.float32, 'F')]
# numpy's own writer (protocol numpy chooses), the Monodepth2 call
np.savez_compressed(out + '/np_default.npz', data=ragged(base))
# many elements: memo indices beyond 255 (LONG_BINPUT / LONG_BINGET)
many = [(1 + k % 3, 2 + k % 2, np.float32, 'C') for k in range(300)]
np.savez_compressed(out + '/np_many.npz', data=ragged(many))
# explicit pickle protocols
def write(name, arr, protocol, numpy1=False):
    # numpy's own header, then the pickle at the requested protocol (numpy 2 always writes 4;
    # numpy 1.x wrote 3, Python 2 numpy 2)
    buf = io.BytesIO()
    np.lib.format.write_array(buf, arr, allow_pickle=True)
    raw = buf.getvalue()
    assert raw[6] == 1
    hl = int.from_bytes(raw[8:10], 'little')
    raw = raw[:10 + hl] + pickle.dumps(arr, protocol=protocol)
    if numpy1:
        # numpy 1.x pickles name the module numpy.core (GLOBAL text, no length prefixes at protocol 2-3)
        raw = raw.replace(b'numpy._core.', b'numpy.core.')
    with zipfile.ZipFile(out + '/' + name, 'w', compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr('data.npy', raw)
for p in (2, 3, 4, 5):
    write('p%d.npz' % p, ragged(base), p)
write('p2_numpy1.npz', ragged(base), 2, numpy1=True)
write('p3_numpy1.npz', ragged(base), 3, numpy1=True)
# protocol 3 numbers its memo explicitly: BINPUT, then LONG_BINPUT beyond 255
write('p3_many.npz', ragged(many), 3, numpy1=True)
# all maps the same size: numpy makes a plain (N, H, W) array
np.savez_compressed(out + '/dense.npz', data=np.array([elem(k, 4, 6, np.float32) for k in range(3)]))
"#;

#[test]
fn numpy_written_files_read_back() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    run_python(&py, WRITER, &[dir.path()]);
    let base: [(usize, usize); 5] = [(3, 5), (4, 2), (375, 1242), (2, 3), (3, 2)];
    for name in ["np_default", "p2", "p3", "p4", "p5", "p2_numpy1", "p3_numpy1"] {
        let p = dir.path().join(format!("{name}.npz"));
        let maps = read_gt_npz(&p).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(maps.len(), base.len(), "{name}");
        for (k, (m, &(h, w))) in maps.iter().zip(&base).enumerate() {
            assert_eq!((m.height, m.width), (h, w), "{name}[{k}]");
            for (i, v) in m.depth.iter().enumerate() {
                assert_eq!(*v, expected(k, i), "{name}[{k}] pixel {i}");
            }
        }
    }
    for name in ["np_many", "p3_many"] {
        let many = read_gt_npz(dir.path().join(format!("{name}.npz"))).unwrap();
        assert_eq!(many.len(), 300);
        for (k, m) in many.iter().enumerate() {
            assert_eq!((m.height, m.width), (1 + k % 3, 2 + k % 2));
            assert!(m.depth.iter().enumerate().all(|(i, v)| *v == expected(k, i)), "{name}[{k}]");
        }
    }
    let dense = read_gt_npz(dir.path().join("dense.npz")).unwrap();
    assert_eq!(dense.len(), 3);
    for (k, m) in dense.iter().enumerate() {
        assert_eq!((m.height, m.width), (4, 6));
        assert!(m.depth.iter().enumerate().all(|(i, v)| *v == expected(k, i)));
    }
}

const CHECKER: &str = r#"
import sys
import numpy as np
d = np.load(sys.argv[1], allow_pickle=True)['data']
assert d.dtype == object and d.shape == (3,), (d.dtype, d.shape)
for k, (h, w) in enumerate([(3, 5), (2, 2), (375, 1242)]):
    a = d[k]
    assert a.dtype == np.float32 and a.shape == (h, w), (k, a.dtype, a.shape)
    want = (((k * 7919 + np.arange(h * w)) % 4093) / 8.0).astype(np.float32).reshape(h, w)
    assert (a == want).all(), k
"#;

#[test]
fn numpy_reads_the_fixture_writer() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("gt_depths.npz");
    let maps: Vec<GtMap> = [(3, 5), (2, 2), (375, 1242)]
        .iter()
        .enumerate()
        .map(|(k, &(h, w))| {
            GtMap::new("x", w, h, (0..w * h).map(|i| expected(k, i)).collect()).unwrap()
        })
        .collect();
    fixture::write_gt_npz(&p, &maps, true).unwrap();
    run_python(&py, CHECKER, &[&p]);
}
