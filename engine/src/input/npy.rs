//! Bounded `.npy` reading, shared by every reader of arrays (heightfields, OCT volumes,
//! crater clouds): the header is parsed and checked — magic, version, header length,
//! dtype, shape (checked multiplication), the bytes it declares against the file's real
//! length and against the reader's ceiling — before anything is allocated for the data.
//!
//! # Format (NumPy's `.npy`, versions 1.0, 2.0, 3.0)
//! `\x93NUMPY`, major and minor version bytes, the header length (u16 LE in 1.0, u32 LE in
//! 2.0 and 3.0), then the header: a Python dict literal
//! `{'descr': '<f8', 'fortran_order': False, 'shape': (3, 4), }` padded with spaces and a
//! newline, then the data, `shape` elements of `descr` in C (row-major) or Fortran
//! (column-major) order. [`parse_header`] is pure (bytes in, [`Header`] out);
//! [`read`] opens a file, checks it against an [`Expect`] and decodes the values.

use crate::error::{EngineError, Result};
use crate::input::human_bytes;
use std::io::Read;
use std::path::Path;

/// The `.npy` magic string.
pub const MAGIC: &[u8; 6] = b"\x93NUMPY";

/// Longest header accepted (bytes): 64 KiB. NumPy's own `np.load` refuses headers over
/// 10 000 bytes unless told otherwise (`max_header_size`); a version-2 header may declare up
/// to 4 GiB, which must not be read on the file's word.
pub const MAX_HEADER_BYTES: usize = 64 << 10;

/// Most dimensions a shape may have (NumPy's own limit is 64).
pub const MAX_NDIM: usize = 64;

/// What went wrong in a header (the file readers add the file's name).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum HeaderError {
    /// The file does not start with `\x93NUMPY`.
    #[error("not a .npy file (it does not start with the \\x93NUMPY magic)")]
    NotNpy,
    /// A version other than 1.0, 2.0, 3.0.
    #[error("unsupported .npy format version {0}.{1} (1.0, 2.0 and 3.0 are known)")]
    Version(u8, u8),
    /// The header is longer than [`MAX_HEADER_BYTES`].
    #[error("its header declares {0} bytes, more than the {MAX_HEADER_BYTES}-byte ceiling for a .npy header")]
    HeaderTooLong(u64),
    /// The file ends inside the header.
    #[error("truncated: the file ends inside its header ({have} of {need} bytes)")]
    Truncated {
        /// Bytes the header needs (magic and length included).
        need: u64,
        /// Bytes there are.
        have: u64,
    },
    /// The header is not a dict literal of the three keys.
    #[error("malformed header at byte {at} of the dict {text:?}: {what}")]
    Syntax {
        /// Offset in the dict text.
        at: usize,
        /// What was expected.
        what: String,
        /// The dict text (cut at 200 characters).
        text: String,
    },
    /// `descr` is not a plain numeric dtype.
    #[error("unsupported dtype descr {0:?} (a plain numeric type such as '<f8' or '|u1' is needed)")]
    Descr(String),
    /// The shape's product or its byte count exceeds 2^64.
    #[error("header shape {0} of {1} declares more than 2^64 bytes")]
    Overflow(String, String),
}

/// Byte order of multi-byte values.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Order {
    /// `<` (or `|` for one-byte types, or `=` on a little-endian machine).
    Little,
    /// `>`.
    Big,
}

/// A plain numeric dtype: kind (`b` bool, `i` signed, `u` unsigned, `f` float), size in
/// bytes and byte order.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dtype {
    /// `b`, `i`, `u` or `f`.
    pub kind: char,
    /// Bytes per element.
    pub size: usize,
    /// Byte order.
    pub order: Order,
}

impl std::fmt::Display for Dtype {
    /// NumPy's short name without the byte order: `f8`, `u1`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}{}", self.kind, self.size)
    }
}

impl Dtype {
    /// Parses a `descr` string such as `<f8`, `|u1`, `>i2`, `=f4`.
    pub fn parse(descr: &str) -> std::result::Result<Self, HeaderError> {
        let bad = || HeaderError::Descr(descr.chars().take(40).collect());
        let b = descr.as_bytes();
        let (order, rest) = match b.first() {
            Some(b'<') => (Some(Order::Little), &b[1..]),
            Some(b'>') => (Some(Order::Big), &b[1..]),
            Some(b'=') if cfg!(target_endian = "little") => (Some(Order::Little), &b[1..]),
            Some(b'=') => (Some(Order::Big), &b[1..]),
            Some(b'|') => (None, &b[1..]),
            _ => return Err(bad()),
        };
        let (&kind, size) = rest.split_first().ok_or_else(bad)?;
        let size: usize = std::str::from_utf8(size)
            .ok()
            .filter(|s| !s.is_empty() && s.bytes().all(|c| c.is_ascii_digit()))
            .and_then(|s| s.parse().ok())
            .ok_or_else(bad)?;
        let ok = match kind {
            b'b' => size == 1,
            b'i' | b'u' => matches!(size, 1 | 2 | 4 | 8),
            b'f' => matches!(size, 4 | 8),
            _ => false,
        };
        if !ok {
            return Err(bad());
        }
        let order = match order {
            Some(o) => o,
            None if size == 1 => Order::Little,
            None => return Err(bad()), // '|' (not applicable) on a multi-byte number
        };
        Ok(Dtype {
            kind: kind as char,
            size,
            order,
        })
    }

    /// One element as f64 (exact for every integer up to 2^53 and for f4).
    fn decode(&self, b: &[u8]) -> f64 {
        macro_rules! num {
            ($t:ty, $n:expr) => {{
                let mut a = [0u8; $n];
                a.copy_from_slice(&b[..$n]);
                match self.order {
                    Order::Little => <$t>::from_le_bytes(a) as f64,
                    Order::Big => <$t>::from_be_bytes(a) as f64,
                }
            }};
        }
        match (self.kind, self.size) {
            ('b', _) => (b[0] != 0) as u8 as f64,
            ('u', 1) => b[0] as f64,
            ('i', 1) => b[0] as i8 as f64,
            ('u', 2) => num!(u16, 2),
            ('i', 2) => num!(i16, 2),
            ('u', 4) => num!(u32, 4),
            ('i', 4) => num!(i32, 4),
            ('u', 8) => num!(u64, 8),
            ('i', 8) => num!(i64, 8),
            ('f', 4) => num!(f32, 4),
            _ => num!(f64, 8),
        }
    }
}

/// A parsed and checked header.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Header {
    /// Element type.
    pub dtype: Dtype,
    /// Column-major data.
    pub fortran_order: bool,
    /// The shape (each dimension as declared).
    pub shape: Vec<u64>,
    /// Bytes before the data (magic, version, length and dict).
    pub data_offset: u64,
    /// Product of the shape.
    pub elements: u64,
    /// Bytes of data the header declares (`elements × dtype.size`).
    pub data_bytes: u64,
}

impl Header {
    /// The shape as Python writes it: `(100000000000, 3)`, `(5,)`, `()`.
    pub fn shape_text(&self) -> String {
        shape_text(&self.shape)
    }
}

fn shape_text(s: &[u64]) -> String {
    match s {
        [one] => format!("({one},)"),
        _ => format!("({})", s.iter().map(u64::to_string).collect::<Vec<_>>().join(", ")),
    }
}

/// Bytes before the dict: magic, version, then 2 (version 1) or 4 length bytes.
fn prelude_len(major: u8) -> usize {
    if major == 1 {
        10
    } else {
        12
    }
}

/// Parses the header at the start of `bytes` (the file's first bytes: at least the whole
/// header, or the whole file when it is shorter). Pure; allocates only for the dict text's
/// tokens, never for the data.
pub fn parse_header(bytes: &[u8]) -> std::result::Result<Header, HeaderError> {
    if bytes.len() < 8 || &bytes[..6] != MAGIC {
        if bytes.len() < 8 && MAGIC.starts_with(&bytes[..bytes.len().min(6)]) && !bytes.is_empty() {
            return Err(HeaderError::Truncated {
                need: 10,
                have: bytes.len() as u64,
            });
        }
        return Err(HeaderError::NotNpy);
    }
    let (major, minor) = (bytes[6], bytes[7]);
    if !matches!((major, minor), (1..=3, 0)) {
        return Err(HeaderError::Version(major, minor));
    }
    let pre = prelude_len(major);
    if bytes.len() < pre {
        return Err(HeaderError::Truncated {
            need: pre as u64,
            have: bytes.len() as u64,
        });
    }
    let dict_len = if major == 1 {
        u16::from_le_bytes([bytes[8], bytes[9]]) as u64
    } else {
        u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as u64
    };
    if dict_len > MAX_HEADER_BYTES as u64 {
        return Err(HeaderError::HeaderTooLong(dict_len));
    }
    let end = pre + dict_len as usize;
    let dict = bytes.get(pre..end).ok_or(HeaderError::Truncated {
        need: end as u64,
        have: bytes.len() as u64,
    })?;
    let fields = DictParser::new(dict).parse()?;
    let dtype = Dtype::parse(&fields.descr)?;
    let elements = fields
        .shape
        .iter()
        .try_fold(1u64, |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| HeaderError::Overflow(shape_text(&fields.shape), dtype.to_string()))?;
    let data_bytes = elements
        .checked_mul(dtype.size as u64)
        .ok_or_else(|| HeaderError::Overflow(shape_text(&fields.shape), dtype.to_string()))?;
    Ok(Header {
        dtype,
        fortran_order: fields.fortran_order,
        shape: fields.shape,
        data_offset: end as u64,
        elements,
        data_bytes,
    })
}

struct Fields {
    descr: String,
    fortran_order: bool,
    shape: Vec<u64>,
}

enum Value {
    Str(String),
    Bool(bool),
    Tuple(Vec<u64>),
}

/// A parser for exactly the dict literals NumPy writes (strings, True/False, tuples of
/// integers), no more.
struct DictParser<'a> {
    s: &'a [u8],
    at: usize,
}

impl<'a> DictParser<'a> {
    fn new(s: &'a [u8]) -> Self {
        DictParser { s, at: 0 }
    }

    fn err(&self, what: &str) -> HeaderError {
        HeaderError::Syntax {
            at: self.at,
            what: what.to_string(),
            text: String::from_utf8_lossy(&self.s[..self.s.len().min(200)]).into_owned(),
        }
    }

    fn ws(&mut self) {
        while self.s.get(self.at).is_some_and(|c| c.is_ascii_whitespace()) {
            self.at += 1;
        }
    }

    fn eat(&mut self, c: u8) -> bool {
        self.ws();
        if self.s.get(self.at) == Some(&c) {
            self.at += 1;
            true
        } else {
            false
        }
    }

    fn expect(&mut self, c: u8) -> std::result::Result<(), HeaderError> {
        if self.eat(c) {
            Ok(())
        } else {
            Err(self.err(&format!("expected '{}'", c as char)))
        }
    }

    fn string(&mut self) -> std::result::Result<String, HeaderError> {
        self.ws();
        let q = match self.s.get(self.at) {
            Some(&q @ (b'\'' | b'"')) => q,
            _ => return Err(self.err("expected a quoted string")),
        };
        let start = self.at + 1;
        let len = self.s[start..]
            .iter()
            .position(|&c| c == q || c == b'\\')
            .ok_or_else(|| self.err("unterminated string"))?;
        if self.s[start + len] == b'\\' {
            self.at = start + len;
            return Err(self.err("escapes are not used in .npy headers"));
        }
        self.at = start + len + 1;
        std::str::from_utf8(&self.s[start..start + len])
            .map(str::to_string)
            .map_err(|_| self.err("the string is not UTF-8"))
    }

    fn word(&mut self, w: &str) -> bool {
        self.ws();
        if self.s[self.at..].starts_with(w.as_bytes()) {
            self.at += w.len();
            true
        } else {
            false
        }
    }

    fn int(&mut self) -> std::result::Result<u64, HeaderError> {
        self.ws();
        let start = self.at;
        while self.s.get(self.at).is_some_and(u8::is_ascii_digit) {
            self.at += 1;
        }
        if self.at == start {
            return Err(self.err("expected a non-negative integer"));
        }
        let text = std::str::from_utf8(&self.s[start..self.at]).map_err(|_| self.err("not ASCII"))?;
        let v = text
            .parse::<u64>()
            .map_err(|_| self.err("dimension larger than 2^64"))?;
        // Python 2 wrote long integers with an `L` suffix.
        if self.s.get(self.at) == Some(&b'L') {
            self.at += 1;
        }
        Ok(v)
    }

    fn value(&mut self) -> std::result::Result<Value, HeaderError> {
        self.ws();
        match self.s.get(self.at) {
            Some(b'\'' | b'"') => Ok(Value::Str(self.string()?)),
            Some(b'(') => {
                self.at += 1;
                let mut dims = Vec::new();
                if self.eat(b')') {
                    return Ok(Value::Tuple(dims));
                }
                loop {
                    if dims.len() == MAX_NDIM {
                        return Err(self.err(&format!("more than {MAX_NDIM} dimensions")));
                    }
                    dims.push(self.int()?);
                    if self.eat(b')') {
                        break;
                    }
                    self.expect(b',')?;
                    if self.eat(b')') {
                        break;
                    }
                }
                Ok(Value::Tuple(dims))
            }
            Some(b'[') => Err(self.err("structured dtypes (a list descr) are not supported")),
            _ if self.word("True") => Ok(Value::Bool(true)),
            _ if self.word("False") => Ok(Value::Bool(false)),
            _ => Err(self.err("expected a string, True, False or a tuple")),
        }
    }

    fn parse(mut self) -> std::result::Result<Fields, HeaderError> {
        self.expect(b'{')?;
        let (mut descr, mut fortran, mut shape) = (None, None, None);
        loop {
            if self.eat(b'}') {
                break;
            }
            let key_at = self.at;
            let key = self.string()?;
            if !matches!(key.as_str(), "descr" | "fortran_order" | "shape") {
                self.at = key_at;
                return Err(self.err(&format!("unknown key {key:?} (only 'descr', 'fortran_order', 'shape')")));
            }
            self.expect(b':')?;
            let v = self.value()?;
            let slot_taken = match (key.as_str(), v) {
                ("descr", Value::Str(s)) => descr.replace(s).is_some(),
                ("fortran_order", Value::Bool(b)) => fortran.replace(b).is_some(),
                ("shape", Value::Tuple(t)) => shape.replace(t).is_some(),
                _ => {
                    self.at = key_at;
                    return Err(self.err(&format!("`{key}` has the wrong type")));
                }
            };
            if slot_taken {
                self.at = key_at;
                return Err(self.err(&format!("`{key}` appears twice")));
            }
            if self.eat(b'}') {
                break;
            }
            self.expect(b',')?;
        }
        self.ws();
        if self.at != self.s.len() {
            return Err(self.err("bytes after the closing '}'"));
        }
        match (descr, fortran, shape) {
            (Some(descr), Some(fortran_order), Some(shape)) => Ok(Fields {
                descr,
                fortran_order,
                shape,
            }),
            _ => Err(self.err("the dict needs 'descr', 'fortran_order' and 'shape'")),
        }
    }
}

/// What a reader accepts.
#[derive(Clone, Copy, Debug)]
pub struct Expect {
    /// What the array is, with its article, for messages: `"a point cloud"`.
    pub what: &'static str,
    /// Dimensions required.
    pub ndim: usize,
    /// Accepted dtypes in NumPy's short form (`"f4"`, `"f8"`, `"u1"`, `"u2"`).
    pub dtypes: &'static [&'static str],
    /// Most elements (product of the shape) accepted: the reader's ceiling.
    pub max_elements: u64,
}

/// A decoded array: its shape and its values in C (row-major) order.
#[derive(Clone, Debug, PartialEq)]
pub struct Array<T> {
    /// The shape.
    pub shape: Vec<usize>,
    /// The header's dtype.
    pub dtype: Dtype,
    /// Values, row-major.
    pub data: Vec<T>,
}

/// Checks a parsed header against what a reader accepts and what the file really holds
/// (`file_len` bytes in all). The order is that of the questions a user would ask: is it
/// the right kind of array, does the file hold what its header declares, is it within the
/// ceiling.
pub fn check(path: &Path, h: &Header, file_len: u64, e: &Expect) -> Result<()> {
    let field = |field: &str, value: String, reason: String| EngineError::InvalidField {
        path: path.display().to_string(),
        field: field.to_string(),
        value,
        reason,
    };
    if h.shape.len() != e.ndim {
        return Err(field(
            "shape",
            format!("{} ({}-D array)", h.shape_text(), h.shape.len()),
            format!("{} is a {}-D array", e.what, e.ndim),
        ));
    }
    let dt = h.dtype.to_string();
    if !e.dtypes.contains(&dt.as_str()) {
        return Err(field(
            "dtype",
            dt,
            format!("{} must be one of {}", e.what, e.dtypes.join(", ")),
        ));
    }
    let have = file_len.saturating_sub(h.data_offset);
    let holds = format!(
        "the file holds {} ({} after its {}-byte header)",
        human_bytes(file_len),
        human_bytes(have),
        h.data_offset
    );
    let ceiling_note = if h.elements > e.max_elements {
        format!(
            "; it is also over the ceiling of {} values for {}",
            e.max_elements, e.what
        )
    } else {
        String::new()
    };
    if have < h.data_bytes {
        return Err(EngineError::array(
            path,
            format!(
                "truncated: header shape {} of {} needs {} of data but {holds}{ceiling_note}",
                h.shape_text(),
                h.dtype,
                human_bytes(h.data_bytes),
            ),
        ));
    }
    if have > h.data_bytes {
        return Err(EngineError::array(
            path,
            format!(
                "header shape {} of {} needs {} of data but {holds}: {} bytes too many, not one array{ceiling_note}",
                h.shape_text(),
                h.dtype,
                human_bytes(h.data_bytes),
                have - h.data_bytes
            ),
        ));
    }
    if h.elements > e.max_elements {
        return Err(EngineError::array(
            path,
            format!(
                "header shape {} of {} declares {} values ({}), more than the ceiling of {} values for {}",
                h.shape_text(),
                h.dtype,
                h.elements,
                human_bytes(h.data_bytes),
                e.max_elements,
                e.what
            ),
        ));
    }
    Ok(())
}

/// Reads a `.npy` file as values of `T` (each element converted through f64 by `conv`),
/// after [`parse_header`] and [`check`]: nothing is allocated for the data before the header
/// has been checked against the file's length and `expect.max_elements`.
pub fn read<T: Copy + Default>(path: &Path, expect: &Expect, conv: impl Fn(f64) -> T) -> Result<Array<T>> {
    let f = std::fs::File::open(path).map_err(|e| EngineError::array(path, format!("cannot read: {e}")))?;
    let file_len = f
        .metadata()
        .map_err(|e| EngineError::array(path, format!("cannot read: {e}")))?
        .len();
    let mut r = std::io::BufReader::new(f);
    let mut head = Vec::new();
    (&mut r)
        .take((12 + MAX_HEADER_BYTES) as u64)
        .read_to_end(&mut head)
        .map_err(|e| EngineError::array(path, format!("cannot read: {e}")))?;
    let h = parse_header(&head).map_err(|e| EngineError::array(path, e.to_string()))?;
    check(path, &h, file_len.max(head.len() as u64), expect)?;
    // Checked above: elements ≤ max_elements and the file holds data_bytes.
    let n = h.elements as usize;
    let size = h.dtype.size;
    let mut data = vec![T::default(); n];
    let shape: Vec<usize> = h.shape.iter().map(|&d| d as usize).collect();
    // Fortran order: file element k has the multi-index (k mod n0, (k / n0) mod n1, …);
    // an odometer over the dims (first fastest) carries its row-major position.
    let c_strides: Vec<usize> = (0..shape.len())
        .map(|i| shape[i + 1..].iter().product::<usize>())
        .collect();
    let mut idx = vec![0usize; shape.len()];
    let mut c_pos = 0usize;
    let mut k = 0usize;
    let mut pending: Vec<u8> = head[(h.data_offset as usize).min(head.len())..].to_vec();
    let mut chunk = vec![0u8; (1 << 16) * size];
    loop {
        let whole = pending.len() / size * size;
        for e in pending[..whole].chunks_exact(size) {
            if k == n {
                break;
            }
            let v = conv(h.dtype.decode(e));
            if h.fortran_order {
                data[c_pos] = v;
                for d in 0..shape.len() {
                    idx[d] += 1;
                    c_pos += c_strides[d];
                    if idx[d] < shape[d] {
                        break;
                    }
                    c_pos -= c_strides[d] * shape[d];
                    idx[d] = 0;
                }
            } else {
                data[k] = v;
            }
            k += 1;
        }
        pending.drain(..whole);
        if k == n {
            break;
        }
        let got = r
            .read(&mut chunk)
            .map_err(|e| EngineError::array(path, format!("cannot read: {e}")))?;
        if got == 0 {
            return Err(EngineError::array(
                path,
                format!(
                    "truncated: the data ends after {k} of the {n} values its header shape {} declares",
                    h.shape_text()
                ),
            ));
        }
        pending.extend_from_slice(&chunk[..got]);
    }
    Ok(Array {
        shape,
        dtype: h.dtype,
        data,
    })
}

/// Reads only the header of a `.npy` file (at most `12 + MAX_HEADER_BYTES` bytes), e.g. to
/// tell a 3-D volume from an N×3 cloud before choosing a reader.
pub fn read_header(path: &Path) -> Result<Header> {
    let f = std::fs::File::open(path).map_err(|e| EngineError::array(path, format!("cannot read: {e}")))?;
    let mut head = Vec::new();
    f.take((12 + MAX_HEADER_BYTES) as u64)
        .read_to_end(&mut head)
        .map_err(|e| EngineError::array(path, format!("cannot read: {e}")))?;
    parse_header(&head).map_err(|e| EngineError::array(path, e.to_string()))
}

/// The bytes of a `.npy` file (version 1.0) holding `data` as `descr` with `shape`: for
/// tests and for writers of small arrays. `data` is the raw element bytes.
pub fn encode(descr: &str, fortran_order: bool, shape: &[u64], data: &[u8]) -> Vec<u8> {
    let dict = format!(
        "{{'descr': '{descr}', 'fortran_order': {}, 'shape': {}, }}",
        if fortran_order { "True" } else { "False" },
        shape_text(shape)
    );
    // Pad with spaces to a multiple of 64 bytes in all, ending with a newline.
    let unpadded = 10 + dict.len() + 1;
    let total = unpadded.div_ceil(64) * 64;
    let mut out = Vec::with_capacity(total + data.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&((total - 10) as u16).to_le_bytes());
    out.extend_from_slice(dict.as_bytes());
    out.resize(total - 1, b' ');
    out.push(b'\n');
    out.extend_from_slice(data);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const F8: Expect = Expect {
        what: "a test array",
        ndim: 2,
        dtypes: &["f4", "f8"],
        max_elements: 1000,
    };

    fn f8_bytes(v: &[f64]) -> Vec<u8> {
        v.iter().flat_map(|x| x.to_le_bytes()).collect()
    }

    #[test]
    fn headers_written_by_ndarray_npy_parse() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("a.npy");
        let a = ndarray::Array2::from_shape_fn((3, 4), |(i, j)| (i * 4 + j) as f64);
        ndarray_npy::write_npy(&p, &a).unwrap();
        let h = parse_header(&std::fs::read(&p).unwrap()).unwrap();
        assert_eq!(h.shape, vec![3, 4]);
        assert_eq!(h.dtype.to_string(), "f8");
        assert!(!h.fortran_order);
        assert_eq!(h.data_bytes, 96);
        let r = read(&p, &F8, |v| v).unwrap();
        assert_eq!(r.shape, vec![3, 4]);
        assert_eq!(r.data, a.iter().copied().collect::<Vec<_>>());
    }

    #[test]
    fn fortran_order_is_read_into_row_major() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("f.npy");
        // The 2×3 array [[0, 1, 2], [3, 4, 5]] stored column by column.
        let col_major = [0.0, 3.0, 1.0, 4.0, 2.0, 5.0];
        std::fs::write(&p, encode("<f8", true, &[2, 3], &f8_bytes(&col_major))).unwrap();
        let r = read(&p, &F8, |v| v).unwrap();
        assert_eq!(r.data, vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
        // 3-D, and big-endian u2.
        let shape = [2u64, 3, 4];
        let vals: Vec<u16> = (0..24).collect();
        // Column-major element k holds the value of row-major index of its multi-index.
        let mut f_order = Vec::new();
        for k in 0..2 * 3 * 4 {
            let (i, j, l) = (k % 2, (k / 2) % 3, k / 6);
            f_order.extend_from_slice(&vals[i * 12 + j * 4 + l].to_be_bytes());
        }
        std::fs::write(&p, encode(">u2", true, &shape, &f_order)).unwrap();
        let e3 = Expect {
            ndim: 3,
            dtypes: &["u2"],
            ..F8
        };
        let r = read(&p, &e3, |v| v as u16).unwrap();
        assert_eq!(r.data, vals);
    }

    #[test]
    fn headers_that_lie_are_refused_before_allocating() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("cloud.npy");
        let bytes = encode("<f8", false, &[100_000_000_000, 3], &f8_bytes(&[1.0; 3]));
        std::fs::write(&p, &bytes).unwrap();
        let e = read(&p, &F8, |v| v).unwrap_err().to_string();
        assert!(
            e.contains("cloud.npy")
                && e.contains("(100000000000, 3)")
                && e.contains("f8")
                && e.contains("2.4 TB")
                && e.contains("the file holds 152 bytes (24 bytes after its 128-byte header)"),
            "{e}"
        );
        // Honest about its length but over the ceiling (a sparse file: nothing is read).
        let h = encode("<f8", false, &[10_000, 3], &[]);
        let f = std::fs::File::create(&p).unwrap();
        f.set_len(h.len() as u64 + 240_000).unwrap();
        drop(f);
        let mut f = std::fs::OpenOptions::new().write(true).open(&p).unwrap();
        std::io::Write::write_all(&mut f, &h).unwrap();
        drop(f);
        let e = read(&p, &F8, |v| v).unwrap_err().to_string();
        assert!(e.contains("30000 values") && e.contains("ceiling of 1000"), "{e}");
        // Product overflow, extra bytes, 1-D, wrong dtype, bad magic, long header.
        let cases: [(Vec<u8>, &str); 6] = [
            (encode("<f8", false, &[u64::MAX, 3], &[]), "more than 2^64"),
            (encode("<f8", false, &[1, 1], &[0; 16]), "8 bytes too many"),
            (encode("<f8", false, &[3], &[0; 24]), "1-D"),
            (encode("<i8", false, &[1, 1], &[0; 8]), "dtype"),
            (b"PK\x03\x04 a zip file".to_vec(), "not a .npy file"),
            (
                [&MAGIC[..], &[2, 0], &u32::MAX.to_le_bytes()].concat(),
                "4294967295 bytes",
            ),
        ];
        for (b, want) in cases {
            std::fs::write(&p, &b).unwrap();
            let e = read(&p, &F8, |v| v).unwrap_err().to_string();
            assert!(e.contains("cloud.npy") && e.contains(want), "{want}: {e}");
        }
    }

    #[test]
    fn malformed_dicts_are_syntax_errors() {
        for (dict, want) in [
            ("{'descr': '<f8', 'fortran_order': False}", "needs"),
            ("{'descr': '<f8', 'fortran_order': 'no', 'shape': (1,)}", "wrong type"),
            (
                "{'descr': '<f8', 'fortran_order': False, 'shape': (1,), 'x': 1}",
                "unknown key",
            ),
            (
                "{'descr': '<f8', 'descr': '<f8', 'fortran_order': False, 'shape': ()}",
                "twice",
            ),
            (
                "{'descr': [('a', '<f8')], 'fortran_order': False, 'shape': ()}",
                "structured",
            ),
            (
                "{'descr': '<f8', 'fortran_order': False, 'shape': (-1,)}",
                "non-negative",
            ),
            (
                "{'descr': '<f8', 'fortran_order': False, 'shape': (99999999999999999999,)}",
                "2^64",
            ),
            ("{'descr': '<f8', 'fortran_order': False, 'shape': ()} junk", "after"),
            ("{'descr': '<f8", "unterminated"),
        ] {
            let mut b = MAGIC.to_vec();
            b.extend_from_slice(&[1, 0]);
            b.extend_from_slice(&(dict.len() as u16).to_le_bytes());
            b.extend_from_slice(dict.as_bytes());
            let e = parse_header(&b).unwrap_err().to_string();
            assert!(e.contains(want), "{dict}: {e}");
        }
        // Python 2's long integers and double quotes still parse.
        let dict = "{\"descr\": \"<u2\", \"fortran_order\": False, \"shape\": (3L, 4L), }\n";
        let mut b = MAGIC.to_vec();
        b.extend_from_slice(&[1, 0]);
        b.extend_from_slice(&(dict.len() as u16).to_le_bytes());
        b.extend_from_slice(dict.as_bytes());
        assert_eq!(parse_header(&b).unwrap().shape, vec![3, 4]);
    }
}
