//! GGUF files (llama.cpp): header, metadata, tensor index, and dequantisation to f32 of the ggml block
//! formats F32, F16, BF16, Q4_0, Q4_1, Q5_0, Q5_1, Q8_0, Q4_K, Q5_K, Q6_K.
//!
//! Written by hand: the only maintained Rust readers live inside whole inference engines (candle, llama.cpp
//! bindings), which we do not want as dependencies of the weight loader.

use crate::error::{LmError, Result};
use std::collections::BTreeMap;
use std::path::{Path as FsPath, PathBuf};
use wog_nn::Tensor;

/// A metadata value.
#[derive(Debug, Clone, PartialEq)]
pub enum GgufValue {
    U64(u64),
    I64(i64),
    F64(f64),
    Bool(bool),
    Str(String),
    Array(Vec<GgufValue>),
}

impl GgufValue {
    pub fn as_u64(&self) -> Option<u64> {
        match self {
            GgufValue::U64(v) => Some(*v),
            GgufValue::I64(v) if *v >= 0 => Some(*v as u64),
            _ => None,
        }
    }
    pub fn as_f64(&self) -> Option<f64> {
        match self {
            GgufValue::F64(v) => Some(*v),
            GgufValue::U64(v) => Some(*v as f64),
            GgufValue::I64(v) => Some(*v as f64),
            _ => None,
        }
    }
    pub fn as_str(&self) -> Option<&str> {
        match self {
            GgufValue::Str(s) => Some(s),
            _ => None,
        }
    }
    pub fn as_array(&self) -> Option<&[GgufValue]> {
        match self {
            GgufValue::Array(v) => Some(v),
            _ => None,
        }
    }
}

/// ggml tensor element/block types that we can dequantise.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GgmlType {
    F32,
    F16,
    BF16,
    Q4_0,
    Q4_1,
    Q5_0,
    Q5_1,
    Q8_0,
    Q4K,
    Q5K,
    Q6K,
}

impl GgmlType {
    fn from_id(id: u32) -> Option<Self> {
        Some(match id {
            0 => Self::F32,
            1 => Self::F16,
            2 => Self::Q4_0,
            3 => Self::Q4_1,
            6 => Self::Q5_0,
            7 => Self::Q5_1,
            8 => Self::Q8_0,
            12 => Self::Q4K,
            13 => Self::Q5K,
            14 => Self::Q6K,
            30 => Self::BF16,
            _ => return None,
        })
    }

    /// (elements per block, bytes per block)
    pub fn block(&self) -> (usize, usize) {
        match self {
            Self::F32 => (1, 4),
            Self::F16 | Self::BF16 => (1, 2),
            Self::Q4_0 => (32, 18),
            Self::Q4_1 => (32, 20),
            Self::Q5_0 => (32, 22),
            Self::Q5_1 => (32, 24),
            Self::Q8_0 => (32, 34),
            Self::Q4K => (256, 144),
            Self::Q5K => (256, 176),
            Self::Q6K => (256, 210),
        }
    }
}

/// One entry of the tensor index.
#[derive(Debug, Clone)]
pub struct GgufTensorInfo {
    pub name: String,
    /// Torch order (outermost first): the reverse of GGUF's `ne`.
    pub shape: Vec<i64>,
    pub dtype: GgmlType,
    /// Byte offset from the start of the file.
    pub offset: usize,
    pub nbytes: usize,
}

/// A memory-mapped GGUF file with its parsed header.
pub struct GgufFile {
    pub path: PathBuf,
    pub version: u32,
    pub metadata: BTreeMap<String, GgufValue>,
    pub tensors: Vec<GgufTensorInfo>,
    mmap: memmap2::Mmap,
}

struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    file: &'a FsPath,
}

impl<'a> Reader<'a> {
    fn err(&self, msg: String) -> LmError {
        LmError::Gguf { file: self.file.display().to_string(), msg }
    }
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8]> {
        if self.pos.checked_add(n).is_none_or(|e| e > self.buf.len()) {
            return Err(
                self.err(format!("truncated header: {what} at byte {} runs past the end of the file", self.pos))
            );
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn u32(&mut self, what: &str) -> Result<u32> {
        Ok(u32::from_le_bytes(self.take(4, what)?.try_into().unwrap()))
    }
    fn u64(&mut self, what: &str) -> Result<u64> {
        Ok(u64::from_le_bytes(self.take(8, what)?.try_into().unwrap()))
    }
    fn string(&mut self, what: &str) -> Result<String> {
        let n = self.u64(what)? as usize;
        let b = self.take(n, what)?;
        String::from_utf8(b.to_vec()).map_err(|_| self.err(format!("{what} is not UTF-8")))
    }
    fn value(&mut self, ty: u32, what: &str) -> Result<GgufValue> {
        let b = |r: &mut Self, n| r.take(n, what).map(|s| s.to_vec());
        Ok(match ty {
            0 => GgufValue::U64(b(self, 1)?[0] as u64),
            1 => GgufValue::I64(b(self, 1)?[0] as i8 as i64),
            2 => GgufValue::U64(u16::from_le_bytes(b(self, 2)?.try_into().unwrap()) as u64),
            3 => GgufValue::I64(i16::from_le_bytes(b(self, 2)?.try_into().unwrap()) as i64),
            4 => GgufValue::U64(self.u32(what)? as u64),
            5 => GgufValue::I64(self.u32(what)? as i32 as i64),
            6 => GgufValue::F64(f32::from_le_bytes(b(self, 4)?.try_into().unwrap()) as f64),
            7 => GgufValue::Bool(b(self, 1)?[0] != 0),
            8 => GgufValue::Str(self.string(what)?),
            9 => {
                let ety = self.u32(what)?;
                let n = self.u64(what)? as usize;
                if n > self.buf.len() {
                    return Err(self.err(format!("{what}: array length {n} exceeds the file size")));
                }
                let mut v = Vec::with_capacity(n);
                for _ in 0..n {
                    v.push(self.value(ety, what)?);
                }
                GgufValue::Array(v)
            }
            10 => GgufValue::U64(self.u64(what)?),
            11 => GgufValue::I64(self.u64(what)? as i64),
            12 => GgufValue::F64(f64::from_le_bytes(b(self, 8)?.try_into().unwrap())),
            t => return Err(self.err(format!("{what}: unknown metadata value type {t}"))),
        })
    }
}

impl GgufFile {
    /// Maps and parses `path`; checks that every tensor's bytes lie inside the file.
    pub fn open(path: impl AsRef<FsPath>) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let gerr = |msg: String| LmError::Gguf { file: path.display().to_string(), msg };
        let file = std::fs::File::open(&path).map_err(|e| gerr(format!("cannot open: {e}")))?;
        // SAFETY: opened read-only; the file is not expected to change while mapped.
        let mmap = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| gerr(format!("cannot map: {e}")))?;
        let mut r = Reader { buf: &mmap, pos: 0, file: &path };
        if r.take(4, "magic")? != b"GGUF" {
            return Err(gerr("not a GGUF file (magic is not `GGUF`)".into()));
        }
        let version = r.u32("version")?;
        if !(2..=3).contains(&version) {
            return Err(gerr(format!("GGUF version {version} is not supported: expected 2 or 3")));
        }
        let n_tensors = r.u64("tensor count")? as usize;
        let n_kv = r.u64("metadata count")? as usize;
        let mut metadata = BTreeMap::new();
        for i in 0..n_kv {
            let key = r.string(&format!("metadata key #{i}"))?;
            let ty = r.u32(&key)?;
            let v = r.value(ty, &key)?;
            metadata.insert(key, v);
        }
        let mut infos = Vec::with_capacity(n_tensors.min(1 << 20));
        for i in 0..n_tensors {
            let name = r.string(&format!("tensor name #{i}"))?;
            let nd = r.u32(&name)? as usize;
            if nd > 8 {
                return Err(gerr(format!("tensor `{name}` has {nd} dims")));
            }
            let mut ne = Vec::with_capacity(nd);
            for _ in 0..nd {
                ne.push(r.u64(&name)? as i64);
            }
            let ty = r.u32(&name)?;
            let dtype = GgmlType::from_id(ty)
                .ok_or_else(|| gerr(format!("tensor `{name}` has ggml type {ty}, which wog cannot dequantise")))?;
            let off = r.u64(&name)? as usize;
            let numel: i64 = ne.iter().product();
            let (be, bb) = dtype.block();
            if ne.first().copied().unwrap_or(1) % be as i64 != 0 {
                return Err(gerr(format!("tensor `{name}`: row length {} is not a multiple of {be}", ne[0])));
            }
            ne.reverse();
            infos.push(GgufTensorInfo { name, shape: ne, dtype, offset: off, nbytes: numel as usize / be * bb });
        }
        let align = metadata.get("general.alignment").and_then(|v| v.as_u64()).unwrap_or(32) as usize;
        let data_start = r.pos.div_ceil(align.max(1)) * align.max(1);
        for t in infos.iter_mut() {
            t.offset += data_start;
            if t.offset + t.nbytes > mmap.len() {
                return Err(gerr(format!(
                    "truncated file: tensor `{}` needs bytes {}..{} but the file has {}",
                    t.name,
                    t.offset,
                    t.offset + t.nbytes,
                    mmap.len()
                )));
            }
        }
        Ok(Self { path, version, metadata, tensors: infos, mmap })
    }

    pub fn meta(&self, key: &str) -> Option<&GgufValue> {
        self.metadata.get(key)
    }

    pub fn info(&self, name: &str) -> Option<&GgufTensorInfo> {
        self.tensors.iter().find(|t| t.name == name)
    }

    /// Dequantises tensor `name` to an f32 CPU tensor of its torch shape.
    pub fn tensor_f32(&self, name: &str) -> Result<Tensor> {
        let info = self
            .info(name)
            .ok_or_else(|| LmError::MissingTensor { file: self.path.display().to_string(), name: name.into() })?;
        let bytes = &self.mmap[info.offset..info.offset + info.nbytes];
        let v = dequantize(info.dtype, bytes);
        Ok(Tensor::from_slice(&v).view(info.shape.as_slice()))
    }
}

fn f16(b: &[u8]) -> f32 {
    half::f16::from_le_bytes([b[0], b[1]]).to_f32()
}

/// Dequantises a whole buffer of blocks of type `ty`.
pub fn dequantize(ty: GgmlType, bytes: &[u8]) -> Vec<f32> {
    let (be, bb) = ty.block();
    let mut out = vec![0f32; bytes.len() / bb * be];
    let blocks = bytes.chunks_exact(bb).zip(out.chunks_exact_mut(be));
    match ty {
        GgmlType::F32 => blocks.for_each(|(b, y)| y[0] = f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
        GgmlType::F16 => blocks.for_each(|(b, y)| y[0] = f16(b)),
        GgmlType::BF16 => blocks.for_each(|(b, y)| y[0] = half::bf16::from_le_bytes([b[0], b[1]]).to_f32()),
        GgmlType::Q4_0 => blocks.for_each(|(b, y)| {
            let d = f16(b);
            for j in 0..16 {
                y[j] = ((b[2 + j] & 0xF) as i32 - 8) as f32 * d;
                y[j + 16] = ((b[2 + j] >> 4) as i32 - 8) as f32 * d;
            }
        }),
        GgmlType::Q4_1 => blocks.for_each(|(b, y)| {
            let (d, m) = (f16(b), f16(&b[2..]));
            for j in 0..16 {
                y[j] = (b[4 + j] & 0xF) as f32 * d + m;
                y[j + 16] = (b[4 + j] >> 4) as f32 * d + m;
            }
        }),
        GgmlType::Q5_0 | GgmlType::Q5_1 => blocks.for_each(|(b, y)| {
            let one = ty == GgmlType::Q5_1;
            let d = f16(b);
            let (m, o) = if one { (f16(&b[2..]), 4) } else { (0.0, 2) };
            let qh = u32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]);
            let qs = &b[o + 4..];
            for j in 0..16 {
                let h0 = (((qh >> j) << 4) & 0x10) as u8;
                let h1 = ((qh >> (j + 12)) & 0x10) as u8;
                let (q0, q1) = ((qs[j] & 0xF) | h0, (qs[j] >> 4) | h1);
                if one {
                    y[j] = q0 as f32 * d + m;
                    y[j + 16] = q1 as f32 * d + m;
                } else {
                    y[j] = (q0 as i32 - 16) as f32 * d;
                    y[j + 16] = (q1 as i32 - 16) as f32 * d;
                }
            }
        }),
        GgmlType::Q8_0 => blocks.for_each(|(b, y)| {
            let d = f16(b);
            for j in 0..32 {
                y[j] = b[2 + j] as i8 as f32 * d;
            }
        }),
        GgmlType::Q4K | GgmlType::Q5K => blocks.for_each(|(b, y)| {
            let (d, dmin) = (f16(b), f16(&b[2..]));
            let sc = &b[4..16];
            let five = ty == GgmlType::Q5K;
            let (qh, mut ql) = if five { (&b[16..48], &b[48..]) } else { (&b[0..0], &b[16..]) };
            let (mut is, mut u1, mut u2) = (0, 1u8, 2u8);
            for j in (0..256).step_by(64) {
                let (s1, m1) = scale_min_k4(is, sc);
                let (s2, m2) = scale_min_k4(is + 1, sc);
                let (d1, m1, d2, m2) = (d * s1 as f32, dmin * m1 as f32, d * s2 as f32, dmin * m2 as f32);
                for l in 0..32 {
                    let (h1, h2) = if five {
                        ((if qh[l] & u1 != 0 { 16 } else { 0 }), (if qh[l] & u2 != 0 { 16 } else { 0 }))
                    } else {
                        (0, 0)
                    };
                    y[j + l] = d1 * ((ql[l] & 0xF) + h1) as f32 - m1;
                    y[j + 32 + l] = d2 * ((ql[l] >> 4) + h2) as f32 - m2;
                }
                ql = &ql[32..];
                is += 2;
                u1 <<= 2;
                u2 <<= 2;
            }
        }),
        GgmlType::Q6K => blocks.for_each(|(b, y)| {
            let d = f16(&b[208..]);
            for n in 0..2 {
                let ql = &b[n * 64..];
                let qh = &b[128 + n * 32..];
                let sc = &b[192 + n * 8..];
                let y = &mut y[n * 128..];
                for l in 0..32 {
                    let is = l / 16;
                    let q1 = ((ql[l] & 0xF) | ((qh[l] & 3) << 4)) as i32 - 32;
                    let q2 = ((ql[l + 32] & 0xF) | (((qh[l] >> 2) & 3) << 4)) as i32 - 32;
                    let q3 = ((ql[l] >> 4) | (((qh[l] >> 4) & 3) << 4)) as i32 - 32;
                    let q4 = ((ql[l + 32] >> 4) | (((qh[l] >> 6) & 3) << 4)) as i32 - 32;
                    y[l] = d * (sc[is] as i8) as f32 * q1 as f32;
                    y[l + 32] = d * (sc[is + 2] as i8) as f32 * q2 as f32;
                    y[l + 64] = d * (sc[is + 4] as i8) as f32 * q3 as f32;
                    y[l + 96] = d * (sc[is + 6] as i8) as f32 * q4 as f32;
                }
            }
        }),
    }
    out
}

/// The 6-bit scale and min of sub-block `j` of a K-quant block (ggml `get_scale_min_k4`).
fn scale_min_k4(j: usize, q: &[u8]) -> (u8, u8) {
    if j < 4 {
        (q[j] & 63, q[j + 4] & 63)
    } else {
        ((q[j + 4] & 0xF) | ((q[j - 4] >> 6) << 4), (q[j + 4] >> 4) | ((q[j] >> 6) << 4))
    }
}
