//! The openpi request/reply messages: decoding observations, encoding replies and metadata (and the reverse
//! directions, for Rust clients, `wog act` and tests).

use crate::config::ServeConfig;
use crate::error::ProtocolError;
use crate::msgpack::{self, Value, Writer};
use crate::ndarray::{decode_value, write_array, write_f32_array, ArrayRef, Decoded, Dtype};

pub const KEY_IMAGE: &str = "observation/image";
pub const KEY_WRIST: &str = "observation/wrist_image";
pub const KEY_STATE: &str = "observation/state";
pub const KEY_PROMPT: &str = "prompt";
/// Optional request key (a wog extension; openpi's clients never send it): a non-negative integer (msgpack int or
/// numpy integer scalar) seeding the policy's initial noise for this request, for reproducible answers.
pub const KEY_NOISE_SEED: &str = "noise_seed";

/// An RGB image, row-major `[height, width, 3]` uint8.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ImageU8 {
    pub height: usize,
    pub width: usize,
    /// `[height, width, 3]`
    pub data: Vec<u8>,
}

impl ImageU8 {
    /// Checks that `data` holds `height * width * 3` bytes.
    pub fn new(height: usize, width: usize, data: Vec<u8>) -> Result<Self, String> {
        if data.len() != height * width * 3 {
            return Err(format!("image {height}x{width}x3 needs {} bytes, got {}", height * width * 3, data.len()));
        }
        Ok(Self { height, width, data })
    }

    /// Loads a PNG/JPEG file as RGB (for `wog act --image x.png`).
    pub fn load(path: &std::path::Path) -> Result<Self, String> {
        let img = image::open(path).map_err(|e| format!("{}: cannot read image ({e})", path.display()))?;
        let rgb = img.to_rgb8();
        let (w, h) = rgb.dimensions();
        Ok(Self { height: h as usize, width: w as usize, data: rgb.into_raw() })
    }

    /// openpi's `image_tools.resize_with_pad`: bilinear resize keeping the aspect ratio, centred on zeros.
    pub fn resize_with_pad(&self, height: usize, width: usize) -> ImageU8 {
        if self.height == height && self.width == width {
            return self.clone();
        }
        let ratio = f64::max(self.width as f64 / width as f64, self.height as f64 / height as f64);
        let rh = ((self.height as f64 / ratio) as usize).clamp(1, height);
        let rw = ((self.width as f64 / ratio) as usize).clamp(1, width);
        let src = image::RgbImage::from_raw(self.width as u32, self.height as u32, self.data.clone())
            .expect("ImageU8 invariant: data is height*width*3");
        let resized = image::imageops::resize(&src, rw as u32, rh as u32, image::imageops::FilterType::Triangle);
        let (ph, pw) = ((height - rh) / 2, (width - rw) / 2);
        let mut out = vec![0u8; height * width * 3];
        let rdata = resized.as_raw();
        for y in 0..rh {
            let dst = ((y + ph) * width + pw) * 3;
            out[dst..dst + rw * 3].copy_from_slice(&rdata[y * rw * 3..(y + 1) * rw * 3]);
        }
        ImageU8 { height, width, data: out }
    }
}

/// One decoded request.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// `observation/image`, `[H, W, 3]` uint8.
    pub image: ImageU8,
    /// `observation/wrist_image`, `[H, W, 3]` uint8.
    pub wrist_image: Option<ImageU8>,
    /// `observation/state`, `[state_dim]` (any numeric dtype on the wire, converted to f32).
    pub state: Option<Vec<f32>>,
    pub prompt: String,
    /// `noise_seed`: seeds the initial noise of this request's chunk. The server fills it in when the client
    /// leaves it out (see [`crate::request_seed`]), so every observation reaching a backend has one.
    pub noise_seed: Option<u64>,
}

impl Observation {
    /// An observation of one camera image and an instruction (no wrist image, no state, the server's seed).
    pub fn new(image: ImageU8, prompt: impl Into<String>) -> Self {
        Self { image, wrist_image: None, state: None, prompt: prompt.into(), noise_seed: None }
    }
}

/// An un-normalised action chunk, row-major `[horizon, action_dim]`.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionChunk {
    pub horizon: usize,
    pub action_dim: usize,
    /// `[horizon, action_dim]`
    pub data: Vec<f32>,
}

impl ActionChunk {
    pub fn new(horizon: usize, action_dim: usize, data: Vec<f32>) -> Result<Self, String> {
        if data.len() != horizon * action_dim {
            return Err(format!(
                "action chunk [{horizon}, {action_dim}] needs {} values, got {}",
                horizon * action_dim,
                data.len()
            ));
        }
        Ok(Self { horizon, action_dim, data })
    }

    /// Row `t`: `[action_dim]`.
    pub fn row(&self, t: usize) -> &[f32] {
        &self.data[t * self.action_dim..(t + 1) * self.action_dim]
    }
}

/// A free-form metadata value (encoded as the matching msgpack type).
#[derive(Debug, Clone, PartialEq)]
pub enum MetaValue {
    Nil,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    List(Vec<MetaValue>),
    Map(Vec<(String, MetaValue)>),
}

/// What the server announces in its first frame (a msgpack map with str keys).
#[derive(Debug, Clone, PartialEq)]
pub struct ServerMetadata {
    /// Model / checkpoint name (`model`).
    pub model: String,
    /// `action_dim`
    pub action_dim: usize,
    /// Chunk length (`action_horizon`).
    pub action_horizon: usize,
    /// Which normalisation statistics un-normalise the actions (`norm_key`).
    pub norm_key: Option<String>,
    /// Expected `(height, width)` of the images (`image_size`, as `[H, W]`).
    pub image_size: Option<(usize, usize)>,
    /// Expected `observation/state` length (`state_dim`).
    pub state_dim: Option<usize>,
    /// Further entries, appended to the map in order.
    pub extras: Vec<(String, MetaValue)>,
}

fn write_meta(w: &mut Writer, v: &MetaValue) {
    match v {
        MetaValue::Nil => w.nil(),
        MetaValue::Bool(b) => w.bool(*b),
        MetaValue::Int(i) => w.int(*i),
        MetaValue::Float(f) => w.f64(*f),
        MetaValue::Str(s) => w.str(s),
        MetaValue::List(l) => {
            w.array_len(l.len());
            l.iter().for_each(|x| write_meta(w, x));
        }
        MetaValue::Map(m) => {
            w.map_len(m.len());
            for (k, x) in m {
                w.str(k);
                write_meta(w, x);
            }
        }
    }
}

/// Encodes the metadata frame.
pub fn encode_metadata(m: &ServerMetadata) -> Vec<u8> {
    let mut entries: Vec<(String, MetaValue)> = vec![
        ("model".into(), MetaValue::Str(m.model.clone())),
        ("action_dim".into(), MetaValue::Int(m.action_dim as i64)),
        ("action_horizon".into(), MetaValue::Int(m.action_horizon as i64)),
    ];
    if let Some(k) = &m.norm_key {
        entries.push(("norm_key".into(), MetaValue::Str(k.clone())));
    }
    if let Some((h, w)) = m.image_size {
        entries.push(("image_size".into(), MetaValue::List(vec![MetaValue::Int(h as i64), MetaValue::Int(w as i64)])));
    }
    if let Some(d) = m.state_dim {
        entries.push(("state_dim".into(), MetaValue::Int(d as i64)));
    }
    entries.extend(m.extras.iter().cloned());
    let mut w = Writer::new();
    write_meta(&mut w, &MetaValue::Map(entries));
    w.into_bytes()
}

/// Timings reported beside the actions.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ReplyTiming {
    /// `server_timing.infer_ms`: from handing the observation to the inference worker to getting its chunk.
    pub infer_ms: f64,
    /// `server_timing.prev_total_ms`: the previous request's receive-to-sent time (absent on a connection's
    /// first reply, as in openpi's server).
    pub prev_total_ms: Option<f64>,
    /// `policy_timing.infer_ms`: the backend's forward pass alone (shared by a batch).
    pub policy_infer_ms: Option<f64>,
}

/// Encodes a reply: `{"actions": <f32 [horizon, action_dim]>, "server_timing": {...}[, "policy_timing": {...}]}`.
pub fn encode_reply(chunk: &ActionChunk, t: &ReplyTiming) -> Vec<u8> {
    let mut w = Writer::with_capacity(chunk.data.len() * 4 + 160);
    w.map_len(if t.policy_infer_ms.is_some() { 3 } else { 2 });
    w.str("actions");
    write_f32_array(&mut w, &[chunk.horizon, chunk.action_dim], &chunk.data);
    w.str("server_timing");
    w.map_len(if t.prev_total_ms.is_some() { 2 } else { 1 });
    w.str("infer_ms");
    w.f64(t.infer_ms);
    if let Some(p) = t.prev_total_ms {
        w.str("prev_total_ms");
        w.f64(p);
    }
    if let Some(p) = t.policy_infer_ms {
        w.str("policy_timing");
        w.map_len(1);
        w.str("infer_ms");
        w.f64(p);
    }
    w.into_bytes()
}

/// Encodes an observation as openpi_client's `msgpack_numpy.Packer().pack(obs)` would (state as `<f4`).
pub fn encode_observation(obs: &Observation) -> Vec<u8> {
    let n = 2 + obs.wrist_image.is_some() as usize + obs.state.is_some() as usize + obs.noise_seed.is_some() as usize;
    let mut w = Writer::with_capacity(obs.image.data.len() * 2 + 256);
    w.map_len(n);
    w.str(KEY_IMAGE);
    write_array(&mut w, "|u1", &[obs.image.height, obs.image.width, 3], &obs.image.data);
    if let Some(img) = &obs.wrist_image {
        w.str(KEY_WRIST);
        write_array(&mut w, "|u1", &[img.height, img.width, 3], &img.data);
    }
    if let Some(s) = &obs.state {
        w.str(KEY_STATE);
        write_f32_array(&mut w, &[s.len()], s);
    }
    w.str(KEY_PROMPT);
    w.str(&obs.prompt);
    if let Some(seed) = obs.noise_seed {
        w.str(KEY_NOISE_SEED);
        w.uint(seed);
    }
    w.into_bytes()
}

fn bad(key: &str, msg: impl std::fmt::Display) -> ProtocolError {
    ProtocolError::BadValue { key: key.to_string(), msg: crate::error::one_line(&msg.to_string(), 300) }
}

fn as_array<'a>(key: &str, v: &Value<'a>) -> Result<ArrayRef<'a>, ProtocolError> {
    match decode_value(v).map_err(|m| bad(key, m))? {
        Decoded::Array(a) => Ok(a),
        Decoded::Scalar(_) => Err(bad(key, "expected an ndarray, got a numpy scalar")),
        Decoded::Other => Err(bad(key, format!("expected an ndarray (openpi msgpack_numpy map), got {}", v.kind()))),
    }
}

fn image_from(key: &str, v: &Value<'_>, cfg: &ServeConfig) -> Result<ImageU8, ProtocolError> {
    let a = as_array(key, v)?;
    if a.dtype != Dtype::U8 {
        return Err(bad(key, format!("expected dtype |u1 (uint8), got {}", a.dtype_str)));
    }
    let (h, w) = match a.shape[..] {
        [h, w, 3] => (h, w),
        [3, _, w] if w != 3 => {
            return Err(bad(key, format!("expected shape [H, W, 3] (HWC), got {:?}: looks like CHW", a.shape)))
        }
        _ => return Err(bad(key, format!("expected shape [H, W, 3], got {:?}", a.shape))),
    };
    if h == 0 || w == 0 {
        return Err(bad(key, format!("image is empty: shape {:?}", a.shape)));
    }
    let img = ImageU8 { height: h, width: w, data: a.data.to_vec() };
    match cfg.expected_image {
        Some((eh, ew)) if (eh, ew) != (h, w) => {
            if cfg.resize_images {
                Ok(img.resize_with_pad(eh, ew))
            } else {
                Err(bad(key, format!("expected image size {eh}x{ew} (HxW), got {h}x{w}; the server does not resize")))
            }
        }
        _ => Ok(img),
    }
}

/// Decodes and validates one observation frame (a msgpack map with str keys under openpi's numpy encoding).
/// Unknown keys are ignored. The error is one line naming the key and what was expected.
pub fn decode_observation(bytes: &[u8], cfg: &ServeConfig) -> Result<Observation, ProtocolError> {
    let root = msgpack::decode(bytes).map_err(ProtocolError::Msgpack)?;
    let Value::Map(pairs) = &root else {
        return Err(ProtocolError::NotAMap(root.kind().to_string()));
    };
    let get = |key: &str| {
        pairs.iter().find_map(|(k, v)| match k {
            Value::Str(s) if *s == key => Some(v),
            _ => None,
        })
    };
    let Some(img) = get(KEY_IMAGE) else {
        if pairs.iter().any(|(k, _)| matches!(k, Value::Bin(b) if *b == KEY_IMAGE.as_bytes())) {
            return Err(bad(KEY_IMAGE, "the key is binary; observation keys must be msgpack str"));
        }
        return Err(ProtocolError::MissingKey(KEY_IMAGE.into()));
    };
    let image = image_from(KEY_IMAGE, img, cfg)?;
    let wrist_image = match get(KEY_WRIST) {
        None | Some(Value::Nil) => None,
        Some(v) => Some(image_from(KEY_WRIST, v, cfg)?),
    };
    let state = match get(KEY_STATE) {
        None | Some(Value::Nil) => None,
        Some(v) => {
            let a = as_array(KEY_STATE, v)?;
            if a.shape.len() != 1 {
                return Err(bad(KEY_STATE, format!("expected a 1-D array [state_dim], got shape {:?}", a.shape)));
            }
            if let Some(d) = cfg.expected_state_dim {
                if a.shape[0] != d {
                    return Err(bad(KEY_STATE, format!("expected shape [{d}], got {:?}", a.shape)));
                }
            }
            let s = a.to_f32();
            if let Some(i) = s.iter().position(|x| !x.is_finite()) {
                return Err(bad(KEY_STATE, format!("element {i} is not finite ({})", s[i])));
            }
            Some(s)
        }
    };
    let prompt = match get(KEY_PROMPT) {
        Some(Value::Str(s)) => s.to_string(),
        Some(Value::Bin(b)) => {
            String::from_utf8(b.to_vec()).map_err(|_| bad(KEY_PROMPT, "bytes prompt is not valid UTF-8"))?
        }
        Some(v) => return Err(bad(KEY_PROMPT, format!("expected str, got {}", v.kind()))),
        None => match &cfg.default_prompt {
            Some(p) => p.clone(),
            None => return Err(ProtocolError::MissingKey(KEY_PROMPT.into())),
        },
    };
    let noise_seed = match get(KEY_NOISE_SEED) {
        None | Some(Value::Nil) => None,
        Some(v) => Some(seed_from(v)?),
    };
    Ok(Observation { image, wrist_image, state, prompt, noise_seed })
}

/// `noise_seed`: a msgpack int >= 0, or openpi's numpy scalar map with an integer `b'data'`.
fn seed_from(v: &Value<'_>) -> Result<u64, ProtocolError> {
    let int = |v: &Value<'_>| match v {
        Value::Int(i) if *i >= 0 => Some(*i as u64),
        Value::UInt(u) => Some(*u),
        _ => None,
    };
    let found = match v {
        Value::Map(pairs) if pairs.iter().any(|(k, _)| matches!(k, Value::Bin(b) if *b == b"__npgeneric__")) => {
            pairs.iter().find_map(|(k, x)| match k {
                Value::Bin(b) if *b == b"data" => int(x),
                _ => None,
            })
        }
        v => int(v),
    };
    found.ok_or_else(|| {
        let got = if let Value::Int(i) = v { i.to_string() } else { v.kind().to_string() };
        bad(KEY_NOISE_SEED, format!("expected a non-negative integer, got {got}"))
    })
}

/// A decoded reply (what a Rust client sees).
#[derive(Debug, Clone, PartialEq)]
pub struct Reply {
    pub actions: ActionChunk,
    pub timing: ReplyTiming,
}

fn f64_of(v: Option<&Value<'_>>) -> Option<f64> {
    match v? {
        Value::F64(f) => Some(*f),
        Value::F32(f) => Some(*f as f64),
        Value::Int(i) => Some(*i as f64),
        _ => None,
    }
}

/// Decodes a reply frame (`actions` must be a 2-D float32 array).
pub fn decode_reply(bytes: &[u8]) -> Result<Reply, ProtocolError> {
    let root = msgpack::decode(bytes).map_err(ProtocolError::Msgpack)?;
    let act = root.get_any("actions").ok_or_else(|| ProtocolError::MissingKey("actions".into()))?;
    let a = as_array("actions", act)?;
    if a.dtype != Dtype::F32 || a.shape.len() != 2 {
        return Err(bad("actions", format!("expected <f4 [horizon, action_dim], got {} {:?}", a.dtype_str, a.shape)));
    }
    let actions = ActionChunk { horizon: a.shape[0], action_dim: a.shape[1], data: a.to_f32() };
    let st = root.get_any("server_timing");
    let timing = ReplyTiming {
        infer_ms: f64_of(st.and_then(|s| s.get_any("infer_ms"))).unwrap_or(f64::NAN),
        prev_total_ms: f64_of(st.and_then(|s| s.get_any("prev_total_ms"))),
        policy_infer_ms: f64_of(root.get_any("policy_timing").and_then(|s| s.get_any("infer_ms"))),
    };
    Ok(Reply { actions, timing })
}
