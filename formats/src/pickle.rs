//! A minimal pickle reader for what numpy writes when it saves an object array of numeric arrays
//! (`np.save(..., allow_pickle=True)` of `np.array([a, b, ...], dtype=object)`): protocols 2 to 5,
//! the `numpy.core` (1.x) and `numpy._core` (2.x) module names, data as bytes (protocol 3+) or as
//! `_codecs.encode(str, 'latin1')` (protocol 2 under Python 3) or as Python 2 strings, and
//! `_frombuffer` (protocol 5 in-band buffers). Nothing is executed: the few callables numpy
//! references are recognised by name and modelled, every other global is refused.

use std::cell::RefCell;
use std::io::Read;
use std::rc::Rc;

/// The opcodes read, under the names Python's `pickletools` gives them.
mod op {
    pub const PROTO: u8 = 0x80;
    pub const FRAME: u8 = 0x95;
    pub const STOP: u8 = b'.';
    pub const MARK: u8 = b'(';
    pub const POP: u8 = b'0';
    pub const POP_MARK: u8 = b'1';
    pub const DUP: u8 = b'2';
    pub const NONE: u8 = b'N';
    pub const NEWTRUE: u8 = 0x88;
    pub const NEWFALSE: u8 = 0x89;
    pub const BININT: u8 = b'J';
    pub const BININT1: u8 = b'K';
    pub const BININT2: u8 = b'M';
    pub const LONG1: u8 = 0x8a;
    pub const BINUNICODE: u8 = b'X';
    pub const SHORT_BINUNICODE: u8 = 0x8c;
    pub const BINUNICODE8: u8 = 0x8d;
    pub const BINBYTES: u8 = b'B';
    pub const SHORT_BINBYTES: u8 = b'C';
    pub const BINBYTES8: u8 = 0x8e;
    pub const BYTEARRAY8: u8 = 0x96;
    pub const BINSTRING: u8 = b'T';
    pub const SHORT_BINSTRING: u8 = b'U';
    pub const GLOBAL: u8 = b'c';
    pub const STACK_GLOBAL: u8 = 0x93;
    pub const REDUCE: u8 = b'R';
    pub const BUILD: u8 = b'b';
    pub const TUPLE: u8 = b't';
    pub const EMPTY_TUPLE: u8 = b')';
    pub const TUPLE1: u8 = 0x85;
    pub const TUPLE2: u8 = 0x86;
    pub const TUPLE3: u8 = 0x87;
    pub const EMPTY_LIST: u8 = b']';
    pub const LIST: u8 = b'l';
    pub const APPEND: u8 = b'a';
    pub const APPENDS: u8 = b'e';
    pub const BINPUT: u8 = b'q';
    pub const LONG_BINPUT: u8 = b'r';
    pub const MEMOIZE: u8 = 0x94;
    pub const BINGET: u8 = b'h';
    pub const LONG_BINGET: u8 = b'j';
    pub const NEXT_BUFFER: u8 = 0x97;
    pub const READONLY_BUFFER: u8 = 0x98;
}

/// A numpy dtype as pickled: `numpy.dtype('f4', False, True)` then `BUILD (3, '<', ...)`.
#[derive(Debug, Clone, PartialEq)]
pub struct Dtype {
    /// The type string without byte order: `f4`, `f8`, `O8`, `u2`, ...
    pub code: String,
    /// `<`, `>`, `|` or `=`.
    pub order: char,
}

/// An ndarray being rebuilt.
#[derive(Debug, Clone, Default)]
pub struct Array {
    pub shape: Vec<usize>,
    pub dtype: Option<Dtype>,
    pub fortran: bool,
    pub data: ArrayData,
}

#[derive(Debug, Clone, Default)]
pub enum ArrayData {
    #[default]
    Empty,
    Bytes(Rc<Vec<u8>>),
    Objects(Vec<Value>),
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Global {
    Reconstruct,
    NdArray,
    Dtype,
    CodecsEncode,
    FromBuffer,
}

#[derive(Debug, Clone)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    Str(Rc<str>),
    Bytes(Rc<Vec<u8>>),
    Tuple(Rc<Vec<Value>>),
    List(Rc<RefCell<Vec<Value>>>),
    Global(Global),
    Dtype(Rc<RefCell<Dtype>>),
    Array(Rc<RefCell<Array>>),
}

impl Value {
    fn kind(&self) -> &'static str {
        match self {
            Value::None => "None",
            Value::Bool(_) => "bool",
            Value::Int(_) => "int",
            Value::Str(_) => "str",
            Value::Bytes(_) => "bytes",
            Value::Tuple(_) => "tuple",
            Value::List(_) => "list",
            Value::Global(_) => "global",
            Value::Dtype(_) => "dtype",
            Value::Array(_) => "ndarray",
        }
    }

    /// Text of a `str`, or of a Python 2 `str` (bytes, latin-1).
    fn text(&self) -> Option<String> {
        match self {
            Value::Str(s) => Some(s.to_string()),
            Value::Bytes(b) => Some(b.iter().map(|&c| c as char).collect()),
            _ => None,
        }
    }

    fn truth(&self) -> Option<bool> {
        match self {
            Value::Bool(b) => Some(*b),
            Value::Int(i) => Some(*i != 0),
            _ => None,
        }
    }
}

/// A pickle decoding failure, with the byte offset where it happened.
pub type PResult<T> = std::result::Result<T, String>;

/// Cap on single allocations driven by lengths in the stream (truncated or hostile files must not
/// make us allocate gigabytes before failing).
const MAX_CHUNK: u64 = 1 << 34;

struct Machine<R: Read> {
    src: R,
    pos: u64,
    stack: Vec<Value>,
    marks: Vec<usize>,
    memo: Vec<Memo>,
}

/// A memo slot. Large byte strings (array payloads) are not kept: numpy never refers back to
/// them, and keeping them would hold every payload in memory twice.
#[derive(Debug, Clone)]
enum Memo {
    Unset,
    Set(Value),
    Elided,
}

/// Byte (and text) strings at least this long are not memoised.
const ELIDE_BYTES: usize = 1 << 16;

impl<R: Read> Machine<R> {
    fn err<T>(&self, msg: impl AsRef<str>) -> PResult<T> {
        Err(format!("pickle at byte {}: {}", self.pos, msg.as_ref()))
    }

    fn read_exact(&mut self, buf: &mut [u8]) -> PResult<()> {
        match self.src.read_exact(buf) {
            Ok(()) => {
                self.pos += buf.len() as u64;
                Ok(())
            }
            Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => self.err("truncated"),
            Err(e) => self.err(format!("read error: {e}")),
        }
    }

    fn byte(&mut self) -> PResult<u8> {
        let mut b = [0u8; 1];
        self.read_exact(&mut b)?;
        Ok(b[0])
    }

    fn le<const N: usize>(&mut self) -> PResult<[u8; N]> {
        let mut b = [0u8; N];
        self.read_exact(&mut b)?;
        Ok(b)
    }

    fn bytes(&mut self, n: u64) -> PResult<Vec<u8>> {
        if n > MAX_CHUNK {
            return self.err(format!("length {n} is implausible"));
        }
        let mut out = Vec::new();
        let got = (&mut self.src)
            .take(n)
            .read_to_end(&mut out)
            .map_err(|e| format!("pickle read error: {e}"))?;
        self.pos += got as u64;
        if (got as u64) < n {
            return self.err(format!("truncated: {n} bytes announced, {got} present"));
        }
        Ok(out)
    }

    fn line(&mut self) -> PResult<String> {
        let mut out = Vec::new();
        loop {
            let b = self.byte()?;
            if b == b'\n' {
                break;
            }
            out.push(b);
            if out.len() > 4096 {
                return self.err("unterminated text line");
            }
        }
        String::from_utf8(out).or_else(|_| self.err("text line is not UTF-8"))
    }

    fn pop(&mut self) -> PResult<Value> {
        match self.stack.pop() {
            Some(v) => Ok(v),
            None => self.err("stack underflow"),
        }
    }

    fn top(&self) -> PResult<&Value> {
        match self.stack.last() {
            Some(v) => Ok(v),
            None => self.err("stack underflow"),
        }
    }

    fn pop_mark(&mut self) -> PResult<Vec<Value>> {
        let Some(m) = self.marks.pop() else { return self.err("no MARK") };
        if m > self.stack.len() {
            return self.err("MARK beyond stack");
        }
        Ok(self.stack.split_off(m))
    }

    fn put(&mut self, idx: usize) -> PResult<()> {
        let v = self.top()?.clone();
        if idx > 1 << 21 {
            return self.err(format!("memo index {idx} is implausible"));
        }
        if self.memo.len() <= idx {
            self.memo.resize(idx + 1, Memo::Unset);
        }
        self.memo[idx] = match v {
            Value::Bytes(b) if b.len() >= ELIDE_BYTES => Memo::Elided,
            Value::Str(t) if t.len() >= ELIDE_BYTES => Memo::Elided,
            v => Memo::Set(v),
        };
        Ok(())
    }

    fn get(&mut self, idx: usize) -> PResult<()> {
        match self.memo.get(idx).cloned() {
            Some(Memo::Set(v)) => {
                self.stack.push(v);
                Ok(())
            }
            Some(Memo::Elided) => self
                .err(format!("memo entry {idx} refers back to an array payload (not supported)")),
            _ => self.err(format!("memo entry {idx} was never stored")),
        }
    }

    fn global(&self, module: &str, name: &str) -> PResult<Global> {
        let numpy_core = |m: &str, sub: &str| {
            m == format!("numpy.core.{sub}") || m == format!("numpy._core.{sub}")
        };
        Ok(match (module, name) {
            (m, "_reconstruct") if numpy_core(m, "multiarray") => Global::Reconstruct,
            (m, "_frombuffer") if numpy_core(m, "numeric") => Global::FromBuffer,
            ("numpy", "ndarray") => Global::NdArray,
            ("numpy", "dtype") => Global::Dtype,
            ("_codecs", "encode") => Global::CodecsEncode,
            _ => {
                return self.err(format!(
                    "unsupported global {module}.{name} (only numpy arrays are read)"
                ))
            }
        })
    }

    fn reduce(&mut self, f: Value, args: Value) -> PResult<Value> {
        let Value::Global(g) = f else { return self.err(format!("REDUCE on a {}", f.kind())) };
        let Value::Tuple(args) = args else {
            return self.err(format!("REDUCE arguments are a {}", args.kind()));
        };
        match g {
            Global::Reconstruct => {
                match args.first() {
                    Some(Value::Global(Global::NdArray)) => {}
                    _ => return self.err("_reconstruct of something other than numpy.ndarray"),
                }
                Ok(Value::Array(Rc::new(RefCell::new(Array::default()))))
            }
            Global::Dtype => {
                let Some(code) = args.first().and_then(Value::text) else {
                    return self.err("numpy.dtype without a type string");
                };
                let (order, code) = split_order(&code);
                Ok(Value::Dtype(Rc::new(RefCell::new(Dtype { code, order }))))
            }
            Global::CodecsEncode => {
                let (Some(Value::Str(s)), enc) = (args.first(), args.get(1).and_then(Value::text))
                else {
                    return self.err("_codecs.encode without a str");
                };
                if enc.as_deref().is_some_and(|e| e != "latin1" && e != "latin-1") {
                    return self.err(format!("_codecs.encode with encoding {enc:?}"));
                }
                let mut out = Vec::with_capacity(s.len());
                for c in s.chars() {
                    let Ok(b) = u8::try_from(c as u32) else {
                        return self.err("latin1 text with a character above U+00FF");
                    };
                    out.push(b);
                }
                Ok(Value::Bytes(Rc::new(out)))
            }
            Global::FromBuffer => {
                // _frombuffer(buffer, dtype, shape, order)
                let (Some(Value::Bytes(b)), Some(Value::Dtype(d)), Some(shape), order) =
                    (args.first(), args.get(1), args.get(2), args.get(3).and_then(Value::text))
                else {
                    return self.err("_frombuffer with unexpected arguments");
                };
                let shape = self.shape(shape)?;
                let array = Array {
                    shape,
                    dtype: Some(d.borrow().clone()),
                    fortran: order.as_deref() == Some("F"),
                    data: ArrayData::Bytes(b.clone()),
                };
                Ok(Value::Array(Rc::new(RefCell::new(array))))
            }
            Global::NdArray => self.err("calling numpy.ndarray directly is not supported"),
        }
    }

    fn shape(&self, v: &Value) -> PResult<Vec<usize>> {
        let Value::Tuple(items) = v else { return self.err(format!("shape is a {}", v.kind())) };
        let mut out = Vec::with_capacity(items.len());
        for it in items.iter() {
            match it {
                Value::Int(i) if *i >= 0 => out.push(*i as usize),
                _ => return self.err("shape entry is not a non-negative int"),
            }
        }
        Ok(out)
    }

    fn build(&mut self, state: Value) -> PResult<()> {
        let obj = self.top()?.clone();
        let Value::Tuple(state) = state else {
            return self.err(format!("BUILD state is a {}", state.kind()));
        };
        match obj {
            Value::Dtype(d) => {
                // (version, byteorder, subarray, names, fields, elsize, alignment, flags)
                let Some(order) = state.get(1).and_then(Value::text) else {
                    return self.err("dtype state without a byte order");
                };
                let order = order.chars().next().unwrap_or('|');
                if order != '|' {
                    d.borrow_mut().order = order;
                }
                Ok(())
            }
            Value::Array(a) => {
                // (version, shape, dtype, is_fortran, data), or the 4-tuple without version.
                let s: &[Value] = match state.len() {
                    5 => &state[1..],
                    4 => &state[..],
                    n => return self.err(format!("ndarray state has {n} items")),
                };
                let shape = self.shape(&s[0])?;
                let Value::Dtype(d) = &s[1] else {
                    return self.err("ndarray state without a dtype");
                };
                let Some(fortran) = s[2].truth() else {
                    return self.err("ndarray is_fortran is not a bool");
                };
                let data = match &s[3] {
                    Value::Bytes(b) => ArrayData::Bytes(b.clone()),
                    Value::List(l) => ArrayData::Objects(l.borrow().clone()),
                    v => return self.err(format!("ndarray data is a {}", v.kind())),
                };
                let mut a = a.borrow_mut();
                a.shape = shape;
                a.dtype = Some(d.borrow().clone());
                a.fortran = fortran;
                a.data = data;
                Ok(())
            }
            v => self.err(format!("BUILD on a {}", v.kind())),
        }
    }

    fn run(&mut self) -> PResult<Value> {
        loop {
            let op = self.byte()?;
            match op {
                op::PROTO => {
                    let proto = self.byte()?;
                    if !(2..=5).contains(&proto) {
                        return self.err(format!("pickle protocol {proto} (2 to 5 are read)"));
                    }
                }
                op::FRAME => {
                    self.le::<8>()?; // FRAME: a length hint only
                }
                op::STOP => return self.pop(),
                op::MARK => self.marks.push(self.stack.len()),
                op::POP => {
                    self.pop()?;
                }
                op::POP_MARK => {
                    self.pop_mark()?;
                }
                op::DUP => {
                    let v = self.top()?.clone();
                    self.stack.push(v);
                }
                op::NONE => self.stack.push(Value::None),
                op::NEWTRUE => self.stack.push(Value::Bool(true)),
                op::NEWFALSE => self.stack.push(Value::Bool(false)),
                op::BININT => {
                    let v = i32::from_le_bytes(self.le()?);
                    self.stack.push(Value::Int(v as i64));
                }
                op::BININT1 => {
                    let v = self.byte()?;
                    self.stack.push(Value::Int(v as i64));
                }
                op::BININT2 => {
                    let v = u16::from_le_bytes(self.le()?);
                    self.stack.push(Value::Int(v as i64));
                }
                op::LONG1 => {
                    // LONG1: little-endian two's complement of n bytes
                    let n = self.byte()? as usize;
                    if n > 8 {
                        return self.err("LONG1 wider than 64 bits");
                    }
                    let b = self.bytes(n as u64)?;
                    let mut v: i64 = 0;
                    for (k, &x) in b.iter().enumerate() {
                        v |= (x as i64) << (8 * k);
                    }
                    if n > 0 && n < 8 && b[n - 1] & 0x80 != 0 {
                        v -= 1i64 << (8 * n);
                    }
                    self.stack.push(Value::Int(v));
                }
                op::BINUNICODE | op::SHORT_BINUNICODE | op::BINUNICODE8 => {
                    let n = match op {
                        op::BINUNICODE => u32::from_le_bytes(self.le()?) as u64,
                        op::SHORT_BINUNICODE => self.byte()? as u64,
                        _ => u64::from_le_bytes(self.le()?),
                    };
                    let b = self.bytes(n)?;
                    let Ok(s) = String::from_utf8(b) else {
                        return self.err("unicode string is not UTF-8");
                    };
                    self.stack.push(Value::Str(Rc::from(s)));
                }
                op::BINBYTES
                | op::SHORT_BINBYTES
                | op::BINBYTES8
                | op::BYTEARRAY8
                | op::BINSTRING
                | op::SHORT_BINSTRING => {
                    let n = match op {
                        op::BINBYTES => u32::from_le_bytes(self.le()?) as u64,
                        op::SHORT_BINBYTES | op::SHORT_BINSTRING => self.byte()? as u64,
                        op::BINSTRING => {
                            let n = i32::from_le_bytes(self.le()?);
                            if n < 0 {
                                return self.err("negative BINSTRING length");
                            }
                            n as u64
                        }
                        _ => u64::from_le_bytes(self.le()?),
                    };
                    let b = self.bytes(n)?;
                    self.stack.push(Value::Bytes(Rc::new(b)));
                }
                op::GLOBAL => {
                    let module = self.line()?;
                    let name = self.line()?;
                    let g = self.global(&module, &name)?;
                    self.stack.push(Value::Global(g));
                }
                op::STACK_GLOBAL => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    let (Value::Str(m), Value::Str(n)) = (&module, &name) else {
                        return self.err("STACK_GLOBAL needs two str");
                    };
                    let g = self.global(m, n)?;
                    self.stack.push(Value::Global(g));
                }
                op::REDUCE => {
                    let args = self.pop()?;
                    let f = self.pop()?;
                    let v = self.reduce(f, args)?;
                    self.stack.push(v);
                }
                op::BUILD => {
                    let state = self.pop()?;
                    self.build(state)?;
                }
                op::TUPLE => {
                    let items = self.pop_mark()?;
                    self.stack.push(Value::Tuple(Rc::new(items)));
                }
                op::EMPTY_TUPLE => self.stack.push(Value::Tuple(Rc::new(Vec::new()))),
                op::TUPLE1 | op::TUPLE2 | op::TUPLE3 => {
                    let n = (op - op::TUPLE1 + 1) as usize;
                    if self.stack.len() < n {
                        return self.err("stack underflow");
                    }
                    let items = self.stack.split_off(self.stack.len() - n);
                    self.stack.push(Value::Tuple(Rc::new(items)));
                }
                op::EMPTY_LIST => self.stack.push(Value::List(Rc::new(RefCell::new(Vec::new())))),
                op::LIST => {
                    let items = self.pop_mark()?;
                    self.stack.push(Value::List(Rc::new(RefCell::new(items))));
                }
                op::APPEND => {
                    let v = self.pop()?;
                    let Value::List(l) = self.top()? else {
                        return self.err("APPEND to a non-list");
                    };
                    l.borrow_mut().push(v);
                }
                op::APPENDS => {
                    let items = self.pop_mark()?;
                    let Value::List(l) = self.top()? else {
                        return self.err("APPENDS to a non-list");
                    };
                    l.borrow_mut().extend(items);
                }
                op::BINPUT => {
                    let i = self.byte()? as usize;
                    self.put(i)?;
                }
                op::LONG_BINPUT => {
                    let i = u32::from_le_bytes(self.le()?) as usize;
                    self.put(i)?;
                }
                op::MEMOIZE => {
                    let i = self.memo.len();
                    self.put(i)?;
                }
                op::BINGET => {
                    let i = self.byte()? as usize;
                    self.get(i)?;
                }
                op::LONG_BINGET => {
                    let i = u32::from_le_bytes(self.le()?) as usize;
                    self.get(i)?;
                }
                op::NEXT_BUFFER | op::READONLY_BUFFER => {
                    return self.err("out-of-band pickle buffers are not supported")
                }
                _ => {
                    self.pos -= 1;
                    return self.err(format!("unsupported opcode 0x{op:02x}"));
                }
            }
        }
    }
}

/// Splits a numpy type string `<f4` into (`<`, `f4`); no prefix gives `|`.
pub fn split_order(code: &str) -> (char, String) {
    match code.chars().next() {
        Some(c @ ('<' | '>' | '|' | '=')) => (c, code[1..].to_string()),
        _ => ('|', code.to_string()),
    }
}

/// Runs the pickle in `src` (positioned at its first byte) to its STOP and returns the result.
pub fn load<R: Read>(src: R) -> PResult<Value> {
    let mut m = Machine { src, pos: 0, stack: Vec::new(), marks: Vec::new(), memo: Vec::new() };
    m.run()
}
