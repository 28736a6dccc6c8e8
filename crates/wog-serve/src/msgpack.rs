//! A small, defensive msgpack reader and writer: exactly the subset openpi's `msgpack_numpy` produces.
//!
//! The reader never allocates more than the input can justify (every container element costs at least one byte,
//! so a declared length larger than the remaining input is an error, not an allocation), limits nesting depth,
//! and borrows `str`/`bin` payloads from the input instead of copying them. The writer emits the same encodings
//! as Python's `msgpack.Packer()` (smallest int form, float64 for floats, `use_bin_type=True`).

use std::fmt;

/// Deepest nesting accepted in a request (openpi's requests are at most 3 levels deep).
pub const MAX_DEPTH: usize = 32;

/// One decoded msgpack value; `Str` and `Bin` borrow from the input buffer.
#[derive(Debug, Clone, PartialEq)]
pub enum Value<'a> {
    Nil,
    Bool(bool),
    /// Any msgpack integer that fits in i64.
    Int(i64),
    /// A `uint64` above `i64::MAX`.
    UInt(u64),
    F32(f32),
    F64(f64),
    /// UTF-8 checked text.
    Str(&'a str),
    Bin(&'a [u8]),
    Array(Vec<Value<'a>>),
    /// Pairs in wire order (keys may be of any type: openpi uses binary keys for arrays).
    Map(Vec<(Value<'a>, Value<'a>)>),
    /// Extension type (type tag, payload); openpi never sends one, the decoder rejects it later with a clear error.
    Ext(i8, &'a [u8]),
}

impl Value<'_> {
    /// A short name of the value's kind, for error messages.
    pub fn kind(&self) -> &'static str {
        match self {
            Value::Nil => "nil",
            Value::Bool(_) => "bool",
            Value::Int(_) | Value::UInt(_) => "int",
            Value::F32(_) | Value::F64(_) => "float",
            Value::Str(_) => "str",
            Value::Bin(_) => "bin",
            Value::Array(_) => "array",
            Value::Map(_) => "map",
            Value::Ext(..) => "ext",
        }
    }

    /// Looks a key up in a map, matching either a `str` or a `bin` key with these bytes.
    pub fn get_any(&self, key: &str) -> Option<&Value<'_>> {
        match self {
            Value::Map(pairs) => pairs.iter().find_map(|(k, v)| match k {
                Value::Str(s) if *s == key => Some(v),
                Value::Bin(b) if *b == key.as_bytes() => Some(v),
                _ => None,
            }),
            _ => None,
        }
    }
}

/// Why a buffer is not valid msgpack.
#[derive(Debug, Clone, PartialEq)]
pub struct DecodeError {
    /// Byte offset where decoding failed.
    pub offset: usize,
    pub msg: String,
}

impl fmt::Display for DecodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "malformed msgpack at byte {}: {}", self.offset, self.msg)
    }
}

/// Decodes exactly one msgpack value that must span the whole buffer.
pub fn decode(buf: &[u8]) -> Result<Value<'_>, DecodeError> {
    let mut r = Reader { buf, pos: 0 };
    let v = r.value(0)?;
    if r.pos != buf.len() {
        return Err(r.err(format!("{} trailing bytes after the first value", buf.len() - r.pos)));
    }
    Ok(v)
}

struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn err(&self, msg: String) -> DecodeError {
        DecodeError { offset: self.pos, msg }
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], DecodeError> {
        let left = self.buf.len() - self.pos;
        if n > left {
            return Err(self.err(format!("truncated: needs {n} more bytes, {left} left")));
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn be<const N: usize>(&mut self) -> Result<[u8; N], DecodeError> {
        let s = self.take(N)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }

    fn len_u8(&mut self) -> Result<usize, DecodeError> {
        Ok(self.be::<1>()?[0] as usize)
    }
    fn len_u16(&mut self) -> Result<usize, DecodeError> {
        Ok(u16::from_be_bytes(self.be()?) as usize)
    }
    fn len_u32(&mut self) -> Result<usize, DecodeError> {
        Ok(u32::from_be_bytes(self.be()?) as usize)
    }

    fn str(&mut self, n: usize) -> Result<Value<'a>, DecodeError> {
        let start = self.pos;
        let b = self.take(n)?;
        std::str::from_utf8(b)
            .map(Value::Str)
            .map_err(|e| DecodeError { offset: start, msg: format!("str is not valid UTF-8 ({e})") })
    }

    fn array(&mut self, n: usize, depth: usize) -> Result<Value<'a>, DecodeError> {
        self.check_count(n, 1)?;
        let mut v = Vec::with_capacity(n);
        for _ in 0..n {
            v.push(self.value(depth + 1)?);
        }
        Ok(Value::Array(v))
    }

    fn map(&mut self, n: usize, depth: usize) -> Result<Value<'a>, DecodeError> {
        self.check_count(n, 2)?;
        let mut v = Vec::with_capacity(n);
        for _ in 0..n {
            let k = self.value(depth + 1)?;
            let val = self.value(depth + 1)?;
            v.push((k, val));
        }
        Ok(Value::Map(v))
    }

    /// A container of `n` entries needs at least `n * per` more bytes: refuse before allocating.
    fn check_count(&self, n: usize, per: usize) -> Result<(), DecodeError> {
        let left = self.buf.len() - self.pos;
        if n.saturating_mul(per) > left {
            return Err(self.err(format!("truncated: container declares {n} entries but only {left} bytes remain")));
        }
        Ok(())
    }

    fn ext(&mut self, n: usize) -> Result<Value<'a>, DecodeError> {
        let t = self.be::<1>()?[0] as i8;
        Ok(Value::Ext(t, self.take(n)?))
    }

    fn value(&mut self, depth: usize) -> Result<Value<'a>, DecodeError> {
        if depth > MAX_DEPTH {
            return Err(self.err(format!("nesting deeper than {MAX_DEPTH} levels")));
        }
        let tag = self.be::<1>()?[0];
        Ok(match tag {
            0x00..=0x7f => Value::Int(tag as i64),
            0x80..=0x8f => return self.map((tag & 0x0f) as usize, depth),
            0x90..=0x9f => return self.array((tag & 0x0f) as usize, depth),
            0xa0..=0xbf => return self.str((tag & 0x1f) as usize),
            0xc0 => Value::Nil,
            0xc1 => {
                self.pos -= 1;
                return Err(self.err("byte 0xc1 is never used in msgpack".into()));
            }
            0xc2 => Value::Bool(false),
            0xc3 => Value::Bool(true),
            0xc4 => {
                let n = self.len_u8()?;
                Value::Bin(self.take(n)?)
            }
            0xc5 => {
                let n = self.len_u16()?;
                Value::Bin(self.take(n)?)
            }
            0xc6 => {
                let n = self.len_u32()?;
                Value::Bin(self.take(n)?)
            }
            0xc7 => {
                let n = self.len_u8()?;
                return self.ext(n);
            }
            0xc8 => {
                let n = self.len_u16()?;
                return self.ext(n);
            }
            0xc9 => {
                let n = self.len_u32()?;
                return self.ext(n);
            }
            0xca => Value::F32(f32::from_be_bytes(self.be()?)),
            0xcb => Value::F64(f64::from_be_bytes(self.be()?)),
            0xcc => Value::Int(self.be::<1>()?[0] as i64),
            0xcd => Value::Int(u16::from_be_bytes(self.be()?) as i64),
            0xce => Value::Int(u32::from_be_bytes(self.be()?) as i64),
            0xcf => {
                let u = u64::from_be_bytes(self.be()?);
                i64::try_from(u).map(Value::Int).unwrap_or(Value::UInt(u))
            }
            0xd0 => Value::Int(self.be::<1>()?[0] as i8 as i64),
            0xd1 => Value::Int(i16::from_be_bytes(self.be()?) as i64),
            0xd2 => Value::Int(i32::from_be_bytes(self.be()?) as i64),
            0xd3 => Value::Int(i64::from_be_bytes(self.be()?)),
            0xd4 => return self.ext(1),
            0xd5 => return self.ext(2),
            0xd6 => return self.ext(4),
            0xd7 => return self.ext(8),
            0xd8 => return self.ext(16),
            0xd9 => {
                let n = self.len_u8()?;
                return self.str(n);
            }
            0xda => {
                let n = self.len_u16()?;
                return self.str(n);
            }
            0xdb => {
                let n = self.len_u32()?;
                return self.str(n);
            }
            0xdc => {
                let n = self.len_u16()?;
                return self.array(n, depth);
            }
            0xdd => {
                let n = self.len_u32()?;
                return self.array(n, depth);
            }
            0xde => {
                let n = self.len_u16()?;
                return self.map(n, depth);
            }
            0xdf => {
                let n = self.len_u32()?;
                return self.map(n, depth);
            }
            0xe0..=0xff => Value::Int(tag as i8 as i64),
        })
    }
}

/// Appends msgpack encodings to a byte buffer, with Python `msgpack.Packer()`'s choice of forms.
#[derive(Debug, Default)]
pub struct Writer {
    pub buf: Vec<u8>,
}

impl Writer {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn with_capacity(n: usize) -> Self {
        Self { buf: Vec::with_capacity(n) }
    }

    pub fn into_bytes(self) -> Vec<u8> {
        self.buf
    }

    pub fn nil(&mut self) {
        self.buf.push(0xc0);
    }

    pub fn bool(&mut self, b: bool) {
        self.buf.push(if b { 0xc3 } else { 0xc2 });
    }

    /// Smallest encoding, as msgpack-python: positive values use the unsigned forms.
    pub fn int(&mut self, v: i64) {
        if v >= 0 {
            self.uint(v as u64);
        } else if v >= -32 {
            self.buf.push(v as i8 as u8);
        } else if v >= i8::MIN as i64 {
            self.buf.push(0xd0);
            self.buf.push(v as i8 as u8);
        } else if v >= i16::MIN as i64 {
            self.buf.push(0xd1);
            self.buf.extend_from_slice(&(v as i16).to_be_bytes());
        } else if v >= i32::MIN as i64 {
            self.buf.push(0xd2);
            self.buf.extend_from_slice(&(v as i32).to_be_bytes());
        } else {
            self.buf.push(0xd3);
            self.buf.extend_from_slice(&v.to_be_bytes());
        }
    }

    pub fn uint(&mut self, v: u64) {
        if v < 0x80 {
            self.buf.push(v as u8);
        } else if v <= u8::MAX as u64 {
            self.buf.push(0xcc);
            self.buf.push(v as u8);
        } else if v <= u16::MAX as u64 {
            self.buf.push(0xcd);
            self.buf.extend_from_slice(&(v as u16).to_be_bytes());
        } else if v <= u32::MAX as u64 {
            self.buf.push(0xce);
            self.buf.extend_from_slice(&(v as u32).to_be_bytes());
        } else {
            self.buf.push(0xcf);
            self.buf.extend_from_slice(&v.to_be_bytes());
        }
    }

    /// Python floats are doubles: msgpack-python writes them as float64 (0xcb).
    pub fn f64(&mut self, v: f64) {
        self.buf.push(0xcb);
        self.buf.extend_from_slice(&v.to_be_bytes());
    }

    fn len_header(&mut self, n: usize, fix: Option<(u8, usize)>, t8: Option<u8>, t16: u8, t32: u8) {
        if let Some((base, max)) = fix {
            if n <= max {
                self.buf.push(base | n as u8);
                return;
            }
        }
        if let Some(t8) = t8 {
            if n <= u8::MAX as usize {
                self.buf.push(t8);
                self.buf.push(n as u8);
                return;
            }
        }
        if n <= u16::MAX as usize {
            self.buf.push(t16);
            self.buf.extend_from_slice(&(n as u16).to_be_bytes());
        } else {
            self.buf.push(t32);
            self.buf.extend_from_slice(&(n as u32).to_be_bytes());
        }
    }

    pub fn str(&mut self, s: &str) {
        self.len_header(s.len(), Some((0xa0, 31)), Some(0xd9), 0xda, 0xdb);
        self.buf.extend_from_slice(s.as_bytes());
    }

    pub fn bin(&mut self, b: &[u8]) {
        self.bin_header(b.len());
        self.buf.extend_from_slice(b);
    }

    /// Header of a `bin` whose `n` payload bytes the caller appends to `buf` itself.
    pub fn bin_header(&mut self, n: usize) {
        self.len_header(n, None, Some(0xc4), 0xc5, 0xc6);
    }

    pub fn array_len(&mut self, n: usize) {
        self.len_header(n, Some((0x90, 15)), None, 0xdc, 0xdd);
    }

    pub fn map_len(&mut self, n: usize) {
        self.len_header(n, Some((0x80, 15)), None, 0xde, 0xdf);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roundtrip_all_forms() {
        let mut w = Writer::new();
        w.array_len(20);
        for i in [0i64, 127, 128, 255, 256, 65535, 65536, -1, -32, -33, -128, -129, -40000, -3_000_000_000] {
            w.int(i);
        }
        w.uint(u64::MAX);
        w.f64(1.5);
        w.str("héllo");
        w.bin(&[1, 2, 3]);
        w.nil();
        w.bool(true);
        let buf = w.into_bytes();
        let v = decode(&buf).unwrap();
        let Value::Array(items) = v else { panic!("not an array") };
        let ints: Vec<i64> = items[..14].iter().map(|v| if let Value::Int(i) = v { *i } else { 0 }).collect();
        assert_eq!(ints, vec![0, 127, 128, 255, 256, 65535, 65536, -1, -32, -33, -128, -129, -40000, -3_000_000_000]);
        assert_eq!(items[14], Value::UInt(u64::MAX));
        assert_eq!(items[15], Value::F64(1.5));
        assert_eq!(items[16], Value::Str("héllo"));
        assert_eq!(items[17], Value::Bin(&[1, 2, 3]));
        assert_eq!(items[18], Value::Nil);
        assert_eq!(items[19], Value::Bool(true));
    }

    #[test]
    fn huge_declared_lengths_are_errors_not_allocations() {
        for buf in
            [&[0xdd, 0xff, 0xff, 0xff, 0xff][..], &[0xdf, 0xff, 0xff, 0xff, 0xff], &[0xc6, 0xff, 0xff, 0xff, 0xff]]
        {
            let e = decode(buf).unwrap_err();
            assert!(e.msg.contains("truncated"), "{e}");
        }
    }

    #[test]
    fn depth_is_limited() {
        let buf = vec![0x91u8; 10_000];
        let e = decode(&buf).unwrap_err();
        assert!(e.msg.contains("nesting"), "{e}");
    }

    #[test]
    fn trailing_bytes_and_reserved_byte_are_errors() {
        assert!(decode(&[0x01, 0x02]).unwrap_err().msg.contains("trailing"));
        assert!(decode(&[0xc1]).unwrap_err().msg.contains("0xc1"));
        assert!(decode(&[0xa2, 0xff, 0xfe]).unwrap_err().msg.contains("UTF-8"));
    }
}
