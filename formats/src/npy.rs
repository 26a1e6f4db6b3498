//! `gt_depths.npz` as Monodepth2's `export_gt_depth.py` writes it: a zip holding `data.npy`, a
//! ragged object array (`|O`, pickled) of float depth maps, or, when every map had the same size,
//! a plain `(N, H, W)` float array.
//!
//! The `.npy` format: magic `\x93NUMPY`, major/minor version, header length (u16 for 1.x, u32 for
//! 2.x/3.x), a Python dict literal `{'descr': ..., 'fortran_order': ..., 'shape': (...), }`, then
//! the payload (raw values, or a pickle for object arrays).

use std::io::{BufReader, Read};
use std::path::Path;

use crate::kitti::io_error;
use crate::pickle::{self, ArrayData, Value};
use crate::{Error, GtMap, Result};

/// Reads the `data` array of a `gt_depths.npz` into one map per element.
pub fn read_gt_npz(path: impl AsRef<Path>) -> Result<Vec<GtMap>> {
    let path = path.as_ref();
    let file = std::fs::File::open(path).map_err(|e| io_error(path, "ground-truth .npz", e))?;
    read_gt_npz_from(BufReader::new(file), path)
}

/// [`read_gt_npz`] on an open archive; `path` names it in errors.
pub(crate) fn read_gt_npz_from(
    reader: impl Read + std::io::Seek,
    path: &Path,
) -> Result<Vec<GtMap>> {
    let bad = |reason: String| Error::Malformed { path: path.to_path_buf(), reason };
    let mut archive = zip::ZipArchive::new(reader)
        .map_err(|e| bad(format!("not a readable .npz (zip) archive: {e}")))?;
    let names: Vec<String> = archive.file_names().map(str::to_string).collect();
    let entry = match archive.by_name("data.npy") {
        Ok(e) => e,
        Err(zip::result::ZipError::FileNotFound) => {
            let keys: Vec<&str> =
                names.iter().map(|n| n.strip_suffix(".npy").unwrap_or(n)).collect();
            return Err(bad(format!("no array `data` (holds: {})", keys.join(", "))));
        }
        Err(e) => return Err(bad(format!("data.npy: {e}"))),
    };
    let label = path.display().to_string();
    read_npy(BufReader::with_capacity(1 << 20, entry), &label)
        .map_err(|e| bad(format!("data.npy: {e}")))
}

/// The parsed `.npy` header.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Header {
    pub descr: String,
    pub fortran: bool,
    pub shape: Vec<usize>,
}

fn read_exact<R: Read>(r: &mut R, buf: &mut [u8], what: &str) -> std::result::Result<(), String> {
    r.read_exact(buf).map_err(|e| {
        if e.kind() == std::io::ErrorKind::UnexpectedEof {
            format!("truncated in the {what}")
        } else {
            format!("reading the {what}: {e}")
        }
    })
}

pub(crate) fn read_header<R: Read>(r: &mut R) -> std::result::Result<Header, String> {
    let mut magic = [0u8; 8];
    read_exact(r, &mut magic, "magic")?;
    if &magic[..6] != b"\x93NUMPY" {
        return Err("not a .npy array (bad magic)".into());
    }
    let len = match magic[6] {
        1 => {
            let mut b = [0u8; 2];
            read_exact(r, &mut b, "header length")?;
            u16::from_le_bytes(b) as usize
        }
        2 | 3 => {
            let mut b = [0u8; 4];
            read_exact(r, &mut b, "header length")?;
            u32::from_le_bytes(b) as usize
        }
        v => return Err(format!(".npy format version {v}.{} is not supported", magic[7])),
    };
    if len > 1 << 20 {
        return Err(format!("header length {len} is implausible"));
    }
    let mut text = vec![0u8; len];
    read_exact(r, &mut text, "header")?;
    let text: String = if magic[6] == 3 {
        String::from_utf8(text).map_err(|_| "header is not UTF-8".to_string())?
    } else {
        text.iter().map(|&c| c as char).collect()
    };
    parse_header(&text)
}

#[derive(Debug, Clone, PartialEq)]
enum Lit {
    Str(String),
    Bool(bool),
    Int(i64),
    Seq(Vec<Lit>),
    Dict(Vec<(Lit, Lit)>),
}

struct LitParser<'a> {
    s: &'a [u8],
    i: usize,
}

impl LitParser<'_> {
    fn ws(&mut self) {
        while self.i < self.s.len() && self.s[self.i].is_ascii_whitespace() {
            self.i += 1;
        }
    }

    fn peek(&mut self) -> Option<u8> {
        self.ws();
        self.s.get(self.i).copied()
    }

    fn expect(&mut self, c: u8) -> std::result::Result<(), String> {
        if self.peek() == Some(c) {
            self.i += 1;
            Ok(())
        } else {
            Err(format!("header: expected `{}` at column {}", c as char, self.i))
        }
    }

    fn value(&mut self) -> std::result::Result<Lit, String> {
        match self.peek() {
            Some(q @ (b'\'' | b'"')) => {
                self.i += 1;
                let start = self.i;
                while self.i < self.s.len() && self.s[self.i] != q {
                    self.i += 1;
                }
                if self.i >= self.s.len() {
                    return Err("header: unterminated string".into());
                }
                let v = String::from_utf8_lossy(&self.s[start..self.i]).into_owned();
                self.i += 1;
                Ok(Lit::Str(v))
            }
            Some(open @ (b'(' | b'[')) => {
                let close = if open == b'(' { b')' } else { b']' };
                self.i += 1;
                let mut items = Vec::new();
                loop {
                    if self.peek() == Some(close) {
                        self.i += 1;
                        return Ok(Lit::Seq(items));
                    }
                    items.push(self.value()?);
                    match self.peek() {
                        Some(b',') => self.i += 1,
                        Some(c) if c == close => {}
                        _ => return Err(format!("header: bad sequence at column {}", self.i)),
                    }
                }
            }
            Some(b'{') => {
                self.i += 1;
                let mut items = Vec::new();
                loop {
                    if self.peek() == Some(b'}') {
                        self.i += 1;
                        return Ok(Lit::Dict(items));
                    }
                    let k = self.value()?;
                    self.expect(b':')?;
                    let v = self.value()?;
                    items.push((k, v));
                    match self.peek() {
                        Some(b',') => self.i += 1,
                        Some(b'}') => {}
                        _ => return Err(format!("header: bad dict at column {}", self.i)),
                    }
                }
            }
            Some(_) => {
                let start = self.i;
                while self.i < self.s.len()
                    && (self.s[self.i].is_ascii_alphanumeric() || self.s[self.i] == b'-')
                {
                    self.i += 1;
                }
                let word = String::from_utf8_lossy(&self.s[start..self.i]).into_owned();
                match word.as_str() {
                    "True" => Ok(Lit::Bool(true)),
                    "False" => Ok(Lit::Bool(false)),
                    w => w
                        .trim_end_matches('L')
                        .parse::<i64>()
                        .map(Lit::Int)
                        .map_err(|_| format!("header: unexpected `{w}` at column {start}")),
                }
            }
            None => Err("header: ends early".into()),
        }
    }
}

pub(crate) fn parse_header(text: &str) -> std::result::Result<Header, String> {
    let mut p = LitParser { s: text.as_bytes(), i: 0 };
    let Lit::Dict(items) = p.value()? else { return Err("header is not a dict".into()) };
    let field = |name: &str| {
        items
            .iter()
            .find(|(k, _)| *k == Lit::Str(name.into()))
            .map(|(_, v)| v)
            .ok_or(format!("header has no `{name}`"))
    };
    let descr = match field("descr")? {
        Lit::Str(s) => s.clone(),
        _ => return Err("structured dtypes are not supported (descr is not a type string)".into()),
    };
    let fortran = match field("fortran_order")? {
        Lit::Bool(b) => *b,
        _ => return Err("header: fortran_order is not a bool".into()),
    };
    let shape = match field("shape")? {
        Lit::Seq(v) => v
            .iter()
            .map(|x| match x {
                Lit::Int(i) if *i >= 0 => Ok(*i as usize),
                _ => Err("header: shape entry is not a non-negative int".to_string()),
            })
            .collect::<std::result::Result<Vec<_>, _>>()?,
        _ => return Err("header: shape is not a tuple".into()),
    };
    Ok(Header { descr, fortran, shape })
}

/// A numeric element type the reader converts to f32.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Elem {
    F4,
    F8,
}

impl Elem {
    fn size(self) -> usize {
        match self {
            Elem::F4 => 4,
            Elem::F8 => 8,
        }
    }
}

/// (element type, big-endian) of a numpy type string such as `<f4`, or an explanation.
fn numeric(order: char, code: &str) -> std::result::Result<(Elem, bool), String> {
    let elem = match code {
        "f4" => Elem::F4,
        "f8" => Elem::F8,
        c => return Err(format!("dtype `{order}{c}` is not a float32/float64 depth map")),
    };
    let big = match order {
        '<' => false,
        '>' => true,
        '=' => cfg!(target_endian = "big"),
        c => return Err(format!("dtype `{c}{code}`: byte order `{c}`")),
    };
    Ok((elem, big))
}

fn convert(bytes: &[u8], elem: Elem, big: bool, out: &mut Vec<f32>) {
    match elem {
        Elem::F4 => out.extend(bytes.chunks_exact(4).map(|c| {
            let b = [c[0], c[1], c[2], c[3]];
            if big {
                f32::from_be_bytes(b)
            } else {
                f32::from_le_bytes(b)
            }
        })),
        Elem::F8 => out.extend(bytes.chunks_exact(8).map(|c| {
            let b = [c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]];
            (if big { f64::from_be_bytes(b) } else { f64::from_le_bytes(b) }) as f32
        })),
    }
}

/// Column-major `h x w` values to row-major.
fn transpose_fortran(v: Vec<f32>, h: usize, w: usize) -> Vec<f32> {
    let mut out = vec![0.0; v.len()];
    for c in 0..w {
        for r in 0..h {
            out[r * w + c] = v[c * h + r];
        }
    }
    out
}

/// Reads a `.npy` stream holding depth maps; `label` prefixes map names (`label[i]`).
pub(crate) fn read_npy<R: Read>(mut r: R, label: &str) -> std::result::Result<Vec<GtMap>, String> {
    let header = read_header(&mut r)?;
    let (order, code) = pickle::split_order(&header.descr);
    if code.starts_with('O') {
        let value = pickle::load(r)?;
        return object_maps(value, &header, label);
    }
    let (elem, big) = numeric(order, &code)?;
    let (n, h, w) = match header.shape[..] {
        [n, h, w] => (n, h, w),
        [h, w] => (1, h, w),
        _ => return Err(format!("shape {:?} is neither (N, H, W) nor (H, W)", header.shape)),
    };
    if header.fortran && n != 1 {
        return Err("a Fortran-ordered (N, H, W) array is not supported".into());
    }
    let bytes_per_map = h
        .checked_mul(w)
        .and_then(|p| p.checked_mul(elem.size()))
        .filter(|&b| (b as u64) <= 1u64 << 32)
        .ok_or(format!("maps of {h}x{w} are implausibly large"))?;
    let mut buf = vec![0u8; bytes_per_map];
    let mut out = Vec::with_capacity(n.min(1 << 16));
    for i in 0..n {
        read_exact(&mut r, &mut buf, &format!("values of map {i} (shape {:?})", header.shape))?;
        let mut depth = Vec::with_capacity(h * w);
        convert(&buf, elem, big, &mut depth);
        if header.fortran {
            depth = transpose_fortran(depth, h, w);
        }
        out.push(GtMap { width: w, height: h, depth, name: format!("{label}[{i}]") });
    }
    Ok(out)
}

fn object_maps(
    value: Value,
    header: &Header,
    label: &str,
) -> std::result::Result<Vec<GtMap>, String> {
    let Value::Array(outer) = value else {
        return Err("the pickle does not hold an ndarray".into());
    };
    let items = {
        let mut outer = outer.borrow_mut();
        if !matches!(outer.dtype.as_ref(), Some(d) if d.code.starts_with('O')) {
            return Err(format!(
                "the pickled array is not an object array (dtype {:?})",
                outer.dtype
            ));
        }
        let ArrayData::Objects(items) = std::mem::take(&mut outer.data) else {
            return Err("the pickled object array has no element list".into());
        };
        let count: usize = outer.shape.iter().product();
        if outer.shape.len() != 1 || count != items.len() || outer.shape != header.shape {
            return Err(format!(
                "object array of shape {:?} (header {:?}) holds {} elements; expected a 1-D list of maps",
                outer.shape,
                header.shape,
                items.len()
            ));
        }
        items
    };
    let mut out = Vec::with_capacity(items.len());
    for (i, item) in items.into_iter().enumerate() {
        let Value::Array(rc) = item else { return Err(format!("element {i} is not an ndarray")) };
        // Another element may be the same array (pickled once, referenced again from the memo).
        let shared = std::rc::Rc::strong_count(&rc) > 1;
        let mut a = rc.borrow_mut();
        let Some(dtype) = a.dtype.clone() else { return Err(format!("element {i} has no dtype")) };
        let (elem, big) =
            numeric(dtype.order, &dtype.code).map_err(|e| format!("element {i}: {e}"))?;
        let [h, w] = a.shape[..] else {
            return Err(format!("element {i} has shape {:?}, not a 2-D depth map", a.shape));
        };
        let ArrayData::Bytes(bytes) = &a.data else {
            return Err(format!("element {i} has no raw data"));
        };
        let bytes = bytes.clone();
        if !shared {
            // Free each element's payload once converted: peak memory stays near the output's.
            a.data = ArrayData::Empty;
        }
        let want = h.checked_mul(w).and_then(|p| p.checked_mul(elem.size()));
        if want != Some(bytes.len()) {
            return Err(format!(
                "element {i} ({h}x{w} {}) has {} bytes of data",
                dtype.code,
                bytes.len()
            ));
        }
        let mut depth = Vec::with_capacity(h * w);
        convert(&bytes, elem, big, &mut depth);
        if a.fortran {
            depth = transpose_fortran(depth, h, w);
        }
        out.push(GtMap { width: w, height: h, depth, name: format!("{label}[{i}]") });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_literals() {
        let h =
            parse_header("{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3, 4), }").unwrap();
        assert_eq!(h, Header { descr: "<f4".into(), fortran: false, shape: vec![2, 3, 4] });
        let h = parse_header("{'descr': '|O', 'fortran_order': True, 'shape': (697L,)}").unwrap();
        assert_eq!(h.shape, vec![697]);
        assert!(h.fortran);
        let h = parse_header("{'descr': '<f8', 'fortran_order': False, 'shape': (), }").unwrap();
        assert!(h.shape.is_empty());
        assert!(parse_header("{'descr': [('a', '<f4')], 'fortran_order': False, 'shape': (1,)}")
            .is_err());
        assert!(parse_header("{'descr': '<f4', 'shape': (1,)}").is_err());
        assert!(parse_header("{'descr': '<f4'").is_err());
    }

    #[test]
    fn fortran_transpose() {
        // 2x3 column-major [[1,2,3],[4,5,6]] is stored 1,4,2,5,3,6
        assert_eq!(
            transpose_fortran(vec![1., 4., 2., 5., 3., 6.], 2, 3),
            vec![1., 2., 3., 4., 5., 6.]
        );
    }
}
