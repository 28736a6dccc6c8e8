//! openpi's numpy-over-msgpack encoding (`openpi_client/msgpack_numpy.py`).
//!
//! An array is a map with **binary** keys, in this order: `b"__ndarray__": True`, `b"data": <bin, C order>`,
//! `b"dtype": <str, numpy's dtype.str such as "|u1" or "<f4">`, `b"shape": <array of ints>`. A numpy scalar is
//! `{b"__npgeneric__": True, b"data": <python scalar>, b"dtype": <str>}`. Object, void and complex dtypes are
//! refused, as openpi's `pack_array` does.

use crate::msgpack::{Value, Writer};

/// Element type of an encoded array, parsed from numpy's `dtype.str`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    Bool,
    U8,
    I8,
    U16,
    I16,
    U32,
    I32,
    U64,
    I64,
    F32,
    F64,
}

impl Dtype {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Dtype::Bool | Dtype::U8 | Dtype::I8 => 1,
            Dtype::U16 | Dtype::I16 => 2,
            Dtype::U32 | Dtype::I32 | Dtype::F32 => 4,
            Dtype::U64 | Dtype::I64 | Dtype::F64 => 8,
        }
    }

    /// Parses numpy's `dtype.str` (`"|u1"`, `"<f4"`, `">i8"`, ...); returns the type and whether it is big-endian.
    pub fn parse(raw: &str) -> Result<(Dtype, bool), String> {
        let s = raw;
        let shown = crate::error::one_line(raw, 16);
        let b = s.as_bytes();
        // An object array is refused by name, with or without numpy's byte-order prefix ("|O", "O").
        if s.trim_start_matches(['<', '>', '|', '=']).starts_with('O') {
            return Err(format!("object dtype '{shown}' is not supported (arrays must be numeric)"));
        }
        if b.len() < 2 || !s.is_ascii() {
            return Err(format!("dtype '{shown}' is not a numpy dtype string such as '|u1' or '<f4'"));
        }
        let big = match b[0] {
            b'<' | b'|' | b'=' => false,
            b'>' => true,
            _ => return Err(format!("dtype '{shown}' has no byte-order prefix ('<', '>' or '|')")),
        };
        let kind = b[1] as char;
        let size: usize = s[2..]
            .parse()
            .map_err(|_| format!("dtype '{shown}' is not supported (expected bool, int, uint, float32 or float64)"))?;
        let t = match (kind, size) {
            ('b', 1) => Dtype::Bool,
            ('u', 1) => Dtype::U8,
            ('i', 1) => Dtype::I8,
            ('u', 2) => Dtype::U16,
            ('i', 2) => Dtype::I16,
            ('u', 4) => Dtype::U32,
            ('i', 4) => Dtype::I32,
            ('u', 8) => Dtype::U64,
            ('i', 8) => Dtype::I64,
            ('f', 4) => Dtype::F32,
            ('f', 8) => Dtype::F64,
            _ => {
                return Err(format!("dtype '{shown}' is not supported (expected bool, int, uint, float32 or float64)"))
            }
        };
        Ok((t, big))
    }
}

/// A decoded array that borrows its element bytes from the request.
#[derive(Debug, Clone)]
pub struct ArrayRef<'a> {
    pub dtype: Dtype,
    /// numpy's dtype string as sent (for error messages).
    pub dtype_str: &'a str,
    pub big_endian: bool,
    pub shape: Vec<usize>,
    /// C-order element bytes, `shape.product() * dtype.size()` long.
    pub data: &'a [u8],
}

impl ArrayRef<'_> {
    /// Number of elements.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Converts every element to f32 (C order).
    pub fn to_f32(&self) -> Vec<f32> {
        let n = self.dtype.size();
        self.data
            .chunks_exact(n)
            .map(|c| {
                let mut a = [0u8; 8];
                a[..n].copy_from_slice(c);
                if self.big_endian {
                    a[..n].reverse();
                }
                match self.dtype {
                    Dtype::Bool => (a[0] != 0) as u8 as f32,
                    Dtype::U8 => a[0] as f32,
                    Dtype::I8 => a[0] as i8 as f32,
                    Dtype::U16 => u16::from_le_bytes([a[0], a[1]]) as f32,
                    Dtype::I16 => i16::from_le_bytes([a[0], a[1]]) as f32,
                    Dtype::U32 => u32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f32,
                    Dtype::I32 => i32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f32,
                    Dtype::F32 => f32::from_le_bytes([a[0], a[1], a[2], a[3]]),
                    Dtype::U64 => u64::from_le_bytes(a) as f32,
                    Dtype::I64 => i64::from_le_bytes(a) as f32,
                    Dtype::F64 => f64::from_le_bytes(a) as f32,
                }
            })
            .collect()
    }
}

/// What an encoded value holds: an array, a numpy scalar (as f64), or something else.
pub enum Decoded<'a> {
    Array(ArrayRef<'a>),
    Scalar(f64),
    Other,
}

fn map_get<'v, 'a>(pairs: &'v [(Value<'a>, Value<'a>)], key: &[u8]) -> Option<&'v Value<'a>> {
    pairs.iter().find_map(|(k, v)| match k {
        Value::Bin(b) if *b == key => Some(v),
        _ => None,
    })
}

fn has_str_key(pairs: &[(Value<'_>, Value<'_>)], key: &str) -> bool {
    pairs.iter().any(|(k, _)| matches!(k, Value::Str(s) if *s == key))
}

/// Interprets `v` under openpi's encoding. Errors are one line without the key name (the caller prefixes it).
pub fn decode_value<'a>(v: &Value<'a>) -> Result<Decoded<'a>, String> {
    let Value::Map(pairs) = v else { return Ok(Decoded::Other) };
    if map_get(pairs, b"__ndarray__").is_some() {
        return decode_array(pairs).map(Decoded::Array);
    }
    if map_get(pairs, b"__npgeneric__").is_some() {
        return decode_scalar(pairs).map(Decoded::Scalar);
    }
    if has_str_key(pairs, "__ndarray__") || has_str_key(pairs, "__npgeneric__") {
        return Err("array map has str keys; openpi's msgpack_numpy encoding uses binary keys \
                    (b'__ndarray__', b'data', b'dtype', b'shape')"
            .into());
    }
    Ok(Decoded::Other)
}

fn decode_array<'a>(pairs: &[(Value<'a>, Value<'a>)]) -> Result<ArrayRef<'a>, String> {
    let missing = |k: &str| format!("ndarray map lacks the binary key b'{k}'");
    let data = match map_get(pairs, b"data").ok_or_else(|| missing("data"))? {
        Value::Bin(b) => *b,
        o => return Err(format!("ndarray b'data' must be bin, got {}", o.kind())),
    };
    let dtype_str = match map_get(pairs, b"dtype").ok_or_else(|| missing("dtype"))? {
        Value::Str(s) => *s,
        o => return Err(format!("ndarray b'dtype' must be str, got {}", o.kind())),
    };
    let (dtype, big_endian) = Dtype::parse(dtype_str)?;
    let shape = match map_get(pairs, b"shape").ok_or_else(|| missing("shape"))? {
        Value::Array(dims) => dims
            .iter()
            .map(|d| match d {
                Value::Int(i) if *i >= 0 => Ok(*i as usize),
                o => Err(format!("ndarray b'shape' must hold non-negative ints, got {o:?}")),
            })
            .collect::<Result<Vec<usize>, String>>()?,
        o => return Err(format!("ndarray b'shape' must be an array, got {}", o.kind())),
    };
    let n_bytes = shape
        .iter()
        .try_fold(dtype.size(), |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| format!("ndarray shape {shape:?} overflows"))?;
    if n_bytes != data.len() {
        return Err(format!(
            "ndarray of shape {shape:?} and dtype {dtype_str} needs {n_bytes} data bytes, got {}",
            data.len()
        ));
    }
    Ok(ArrayRef { dtype, dtype_str, big_endian, shape, data })
}

fn decode_scalar(pairs: &[(Value<'_>, Value<'_>)]) -> Result<f64, String> {
    if let Some(Value::Str(s)) = map_get(pairs, b"dtype") {
        Dtype::parse(s)?;
    }
    match map_get(pairs, b"data") {
        Some(Value::Int(i)) => Ok(*i as f64),
        Some(Value::UInt(u)) => Ok(*u as f64),
        Some(Value::F64(f)) => Ok(*f),
        Some(Value::F32(f)) => Ok(*f as f64),
        Some(Value::Bool(b)) => Ok(*b as u8 as f64),
        Some(o) => Err(format!("numpy scalar b'data' must be a number, got {}", o.kind())),
        None => Err("numpy scalar map lacks the binary key b'data'".into()),
    }
}

/// Writes an array the way openpi's `pack_array` does: binary keys in the order `__ndarray__, data, dtype, shape`.
pub fn write_array(w: &mut Writer, dtype_str: &str, shape: &[usize], data: &[u8]) {
    w.map_len(4);
    w.bin(b"__ndarray__");
    w.bool(true);
    w.bin(b"data");
    w.bin(data);
    w.bin(b"dtype");
    w.str(dtype_str);
    w.bin(b"shape");
    w.array_len(shape.len());
    for &d in shape {
        w.uint(d as u64);
    }
}

/// Writes a float32 array of `shape` from `values` (C order, little-endian `<f4`).
pub fn write_f32_array(w: &mut Writer, shape: &[usize], values: &[f32]) {
    let mut bytes = Vec::with_capacity(values.len() * 4);
    for v in values {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    write_array(w, "<f4", shape, &bytes);
}
