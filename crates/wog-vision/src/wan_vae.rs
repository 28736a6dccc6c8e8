//! The encoder half of diffusers' `AutoencoderKLWan` (Wan 2.1 VAE) under its stored names:
//! `encoder.conv_in`, `encoder.down_blocks.N.{norm1.gamma, conv1, norm2.gamma, conv2, conv_shortcut}`,
//! `encoder.down_blocks.N.{resample.1, time_conv}`, `encoder.mid_block.{resnets.N, attentions.0.{norm, to_qkv, proj}}`,
//! `encoder.norm_out`, `encoder.conv_out`, `quant_conv`. Causal 3-D convolutions run chunk by chunk (first
//! frame, then 4 at a time) with the same frame cache diffusers keeps, so the output matches it exactly.

use crate::checkpoint::{self, Pretrained};
use crate::{input_err, Result, VisionEncoder, VisionError};
use serde::{Deserialize, Serialize};
use std::path::Path as FsPath;
use wog_nn::conv::{Conv2d, Conv3d};
use wog_nn::{Device, Init, Path, Tensor};

/// Frames of history a causal conv keeps between chunks (diffusers `CACHE_T`).
const CACHE_T: i64 = 2;

/// Mirrors diffusers' `AutoencoderKLWan` config.json; defaults are Wan 2.1's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct WanVaeConfig {
    pub base_dim: i64,
    pub z_dim: i64,
    pub dim_mult: Vec<i64>,
    pub num_res_blocks: i64,
    pub attn_scales: Vec<f64>,
    pub temperal_downsample: Vec<bool>,
    pub in_channels: i64,
    pub is_residual: bool,
    pub patch_size: Option<i64>,
    pub latents_mean: Vec<f64>,
    pub latents_std: Vec<f64>,
}

impl Default for WanVaeConfig {
    fn default() -> Self {
        Self {
            base_dim: 96,
            z_dim: 16,
            dim_mult: vec![1, 2, 4, 4],
            num_res_blocks: 2,
            attn_scales: vec![],
            temperal_downsample: vec![false, true, true],
            in_channels: 3,
            is_residual: false,
            patch_size: None,
            latents_mean: vec![],
            latents_std: vec![],
        }
    }
}

impl WanVaeConfig {
    /// Wan 2.1 VAE (Wan-AI/Wan2.1-T2V-*-Diffusers `vae/`).
    pub fn wan21() -> Self {
        Self::default()
    }
    /// CPU-test size: base width 4, same structure.
    pub fn tiny() -> Self {
        Self { base_dim: 4, ..Self::default() }
    }

    pub fn from_json_file(path: impl AsRef<FsPath>) -> Result<Self> {
        let path = path.as_ref();
        let cfg: Self = checkpoint::read_json(path)?;
        cfg.validate().map_err(|e| checkpoint::file_err(path, e))?;
        Ok(cfg)
    }

    fn validate(&self) -> std::result::Result<(), String> {
        if self.is_residual || self.patch_size.is_some() {
            return Err("Wan 2.2 VAE (is_residual / patch_size) is not supported: expected a Wan 2.1 VAE".into());
        }
        if !self.attn_scales.is_empty() {
            return Err("attn_scales must be empty (diffusers' encoder cannot run down-block attention either)".into());
        }
        if self.dim_mult.is_empty() || self.temperal_downsample.len() + 1 < self.dim_mult.len() || self.base_dim <= 0 {
            return Err(format!(
                "need dim_mult non-empty and temperal_downsample with len(dim_mult) - 1 entries (got {:?}, {:?})",
                self.dim_mult, self.temperal_downsample
            ));
        }
        Ok(())
    }

    fn dims(&self) -> Vec<i64> {
        std::iter::once(1).chain(self.dim_mult.iter().copied()).map(|m| m * self.base_dim).collect()
    }

    /// Spatial downsampling factor (8 for Wan 2.1).
    pub fn spatial_factor(&self) -> i64 {
        1 << (self.dim_mult.len() - 1)
    }

    /// Latent frames for `t` input frames: 1 + (t - 1) / 4 (diffusers drops a trailing partial chunk).
    pub fn latent_frames(&self, t: i64) -> i64 {
        1 + (t - 1) / 4
    }

    /// Parameters of the encoder and `quant_conv` (what this module allocates), from the config alone.
    pub fn num_params(&self) -> u64 {
        let c3 = |i: i64, o: i64, k: i64| Conv3d::num_params(i, o, [k, k, k], true);
        let res =
            |i: i64, o: i64| i as u64 + c3(i, o, 3) + o as u64 + c3(o, o, 3) + if i != o { c3(i, o, 1) } else { 0 };
        let dims = self.dims();
        let mut n = c3(self.in_channels, dims[0], 3);
        let last = self.dim_mult.len() - 1;
        for (i, w) in dims.windows(2).enumerate() {
            let (mut a, b) = (w[0], w[1]);
            for _ in 0..self.num_res_blocks {
                n += res(a, b);
                a = b;
            }
            if i != last {
                n += Conv2d::num_params(b, b, [3, 3], true);
                if self.temperal_downsample[i] {
                    n += Conv3d::num_params(b, b, [3, 1, 1], true);
                }
            }
        }
        let o = *dims.last().expect("non-empty");
        n += 2 * res(o, o)
            + o as u64
            + Conv2d::num_params(o, 3 * o, [1, 1], true)
            + Conv2d::num_params(o, o, [1, 1], true);
        n + o as u64 + c3(o, 2 * self.z_dim, 3) + c3(2 * self.z_dim, 2 * self.z_dim, 1)
    }
}

/// The frame cache of one encode: one slot per cached convolution, in call order.
struct Cache {
    slots: Vec<Option<Tensor>>,
    idx: usize,
}

impl Cache {
    fn slot(&mut self) -> &mut Option<Tensor> {
        if self.idx == self.slots.len() {
            self.slots.push(None);
        }
        self.idx += 1;
        &mut self.slots[self.idx - 1]
    }
}

/// `WanCausalConv3d`: zero padding only in front in time (2·pt frames), symmetric in space.
#[derive(Debug)]
struct CausalConv3d {
    conv: Conv3d,
    /// F.pad order: (w_left, w_right, h_top, h_bottom, t_front, t_back)
    pad: [i64; 6],
}

impl CausalConv3d {
    fn new(vs: Path, i: i64, o: i64, k: [i64; 3], stride: [i64; 3], pad: [i64; 3]) -> Self {
        Self {
            conv: Conv3d::new(vs, i, o, k, stride, [0, 0, 0], true),
            pad: [pad[2], pad[2], pad[1], pad[1], 2 * pad[0], 0],
        }
    }

    /// [b, i, t, h, w] (+ cached frames [b, i, tc, h, w]) -> [b, o, t', h', w']
    fn forward(&self, x: &Tensor, cache: Option<&Tensor>) -> Tensor {
        let mut pad = self.pad;
        let x = match cache {
            Some(c) if pad[4] > 0 => {
                pad[4] -= c.size()[2];
                Tensor::cat(&[c.to_kind(x.kind()), x.shallow_clone()], 2)
            }
            _ => x.shallow_clone(),
        };
        self.conv.forward(&x.constant_pad_nd(pad))
    }

    /// The cached call of diffusers' blocks: keeps the last CACHE_T frames of the input for the next chunk.
    fn forward_cached(&self, x: &Tensor, cache: &mut Cache) -> Tensor {
        let slot = cache.slot();
        let t = x.size()[2];
        let mut keep = x.narrow(2, t - t.min(CACHE_T), t.min(CACHE_T));
        if keep.size()[2] < 2 {
            if let Some(prev) = slot.as_ref() {
                let pt = prev.size()[2];
                keep = Tensor::cat(&[prev.narrow(2, pt - 1, 1), keep], 2);
            }
        }
        let y = self.forward(x, slot.as_ref());
        *slot = Some(keep);
        y
    }
}

/// `WanRMS_norm`: F.normalize over channels · sqrt(C) · gamma. `gamma`: [C, 1, 1(, 1)].
#[derive(Debug)]
struct RmsNorm {
    gamma: Tensor,
    scale: f64,
}

impl RmsNorm {
    fn new(vs: Path, dim: i64, images: bool) -> Self {
        let shape: Vec<i64> = if images { vec![dim, 1, 1] } else { vec![dim, 1, 1, 1] };
        Self { gamma: vs.var("gamma", &shape, Init::Const(1.0)), scale: (dim as f64).sqrt() }
    }

    /// [b, C, ...] -> same
    fn forward(&self, x: &Tensor) -> Tensor {
        let xf = x.to_kind(wog_nn::Kind::Float);
        let norm = xf.norm_scalaropt_dim(2, [1i64].as_slice(), true).clamp_min(1e-12);
        ((xf / norm) * self.scale).to_kind(x.kind()) * self.gamma.to_kind(x.kind())
    }
}

#[derive(Debug)]
struct ResBlock {
    norm1: RmsNorm,
    conv1: CausalConv3d,
    norm2: RmsNorm,
    conv2: CausalConv3d,
    shortcut: Option<CausalConv3d>,
}

impl ResBlock {
    fn new(vs: Path, i: i64, o: i64) -> Self {
        let c3 = |n: &str, a, b| CausalConv3d::new(&vs / n, a, b, [3, 3, 3], [1, 1, 1], [1, 1, 1]);
        Self {
            norm1: RmsNorm::new(&vs / "norm1", i, false),
            conv1: c3("conv1", i, o),
            norm2: RmsNorm::new(&vs / "norm2", o, false),
            conv2: c3("conv2", o, o),
            shortcut: (i != o).then(|| CausalConv3d::new(&vs / "conv_shortcut", i, o, [1, 1, 1], [1, 1, 1], [0, 0, 0])),
        }
    }

    fn forward(&self, x: &Tensor, cache: &mut Cache) -> Tensor {
        let h = match &self.shortcut {
            Some(s) => s.forward(x, None),
            None => x.shallow_clone(),
        };
        let y = self.conv1.forward_cached(&self.norm1.forward(x).silu(), cache);
        let y = self.conv2.forward_cached(&self.norm2.forward(&y).silu(), cache);
        y + h
    }
}

/// `WanAttentionBlock`: single-head attention over the pixels of each frame.
#[derive(Debug)]
struct AttnBlock {
    norm: RmsNorm,
    to_qkv: Conv2d,
    proj: Conv2d,
}

impl AttnBlock {
    fn new(vs: Path, c: i64) -> Self {
        Self {
            norm: RmsNorm::new(&vs / "norm", c, true),
            to_qkv: Conv2d::new(&vs / "to_qkv", c, 3 * c, [1, 1], [1, 1], [0, 0], true),
            proj: Conv2d::new(&vs / "proj", c, c, [1, 1], [1, 1], [0, 0], true),
        }
    }

    /// [b, c, t, h, w] -> same
    fn forward(&self, x: &Tensor) -> Tensor {
        let (b, c, t, h, w) = x.size5().expect("[b, c, t, h, w]");
        let y = x.permute([0, 2, 1, 3, 4]).reshape([b * t, c, h, w]);
        let qkv = self.to_qkv.forward(&self.norm.forward(&y)).reshape([b * t, 1, 3 * c, h * w]).permute([0, 1, 3, 2]);
        let (q, k, v) = (qkv.narrow(3, 0, c), qkv.narrow(3, c, c), qkv.narrow(3, 2 * c, c));
        let a = Tensor::scaled_dot_product_attention(&q, &k, &v, None::<&Tensor>, 0.0, false, None, false);
        let a = a.squeeze_dim(1).permute([0, 2, 1]).reshape([b * t, c, h, w]);
        let a = self.proj.forward(&a).view([b, t, c, h, w]).permute([0, 2, 1, 3, 4]);
        a + x
    }
}

/// `WanResample` in downsample modes: zero pad (right, bottom), 3×3 stride-2 conv per frame; `downsample3d`
/// then halves time with a stride-2 causal conv over [last cached frame, frames] (the first chunk passes through).
#[derive(Debug)]
struct Down {
    resample: Conv2d,
    time_conv: Option<CausalConv3d>,
}

impl Down {
    fn forward(&self, x: &Tensor, cache: &mut Cache) -> Tensor {
        let (b, c, t, h, w) = x.size5().expect("[b, c, t, h, w]");
        let y = x.permute([0, 2, 1, 3, 4]).reshape([b * t, c, h, w]).constant_pad_nd([0, 1, 0, 1]);
        let y = self.resample.forward(&y);
        let (c2, h2, w2) = (y.size()[1], y.size()[2], y.size()[3]);
        let y = y.view([b, t, c2, h2, w2]).permute([0, 2, 1, 3, 4]);
        let Some(tc) = &self.time_conv else { return y };
        let slot = cache.slot();
        match slot.take() {
            None => {
                *slot = Some(y.shallow_clone());
                y
            }
            Some(prev) => {
                let pt = prev.size()[2];
                *slot = Some(y.narrow(2, t - 1, 1));
                tc.forward(&Tensor::cat(&[prev.narrow(2, pt - 1, 1), y], 2), None)
            }
        }
    }
}

#[derive(Debug)]
enum DownLayer {
    Res(ResBlock),
    Down(Down),
}

/// The Wan 2.1 VAE encoder + `quant_conv`: frames -> latent moments.
#[derive(Debug)]
pub struct WanVaeEncoder {
    pub cfg: WanVaeConfig,
    conv_in: CausalConv3d,
    down: Vec<DownLayer>,
    mid_res: [ResBlock; 2],
    mid_attn: AttnBlock,
    norm_out: RmsNorm,
    conv_out: CausalConv3d,
    quant_conv: CausalConv3d,
}

impl WanVaeEncoder {
    /// Allocates `encoder.*` and `quant_conv` under `vs` (the root of a diffusers VAE file).
    pub fn new(vs: Path, cfg: &WanVaeConfig) -> Result<Self> {
        cfg.validate().map_err(VisionError::Config)?;
        let enc = &vs / "encoder";
        let dims = cfg.dims();
        let full = |p: Path, i, o| CausalConv3d::new(p, i, o, [3, 3, 3], [1, 1, 1], [1, 1, 1]);
        let conv_in = full(&enc / "conv_in", cfg.in_channels, dims[0]);
        let mut down = Vec::new();
        let blocks = &enc / "down_blocks";
        let last = cfg.dim_mult.len() - 1;
        for (i, w) in dims.windows(2).enumerate() {
            let (mut a, b) = (w[0], w[1]);
            for _ in 0..cfg.num_res_blocks {
                down.push(DownLayer::Res(ResBlock::new(&blocks / down.len(), a, b)));
                a = b;
            }
            if i != last {
                let p = &blocks / down.len();
                let resample = Conv2d::new(&p / "resample" / "1", b, b, [3, 3], [2, 2], [0, 0], true);
                let time_conv = cfg.temperal_downsample[i]
                    .then(|| CausalConv3d::new(&p / "time_conv", b, b, [3, 1, 1], [2, 1, 1], [0, 0, 0]));
                down.push(DownLayer::Down(Down { resample, time_conv }));
            }
        }
        let o = *dims.last().expect("non-empty");
        let mid = &enc / "mid_block";
        let mid_res = [ResBlock::new(&mid / "resnets" / 0, o, o), ResBlock::new(&mid / "resnets" / 1, o, o)];
        let mid_attn = AttnBlock::new(&mid / "attentions" / 0, o);
        let norm_out = RmsNorm::new(&enc / "norm_out", o, false);
        let conv_out = full(&enc / "conv_out", o, 2 * cfg.z_dim);
        let z2 = 2 * cfg.z_dim;
        let quant_conv = CausalConv3d::new(&vs / "quant_conv", z2, z2, [1, 1, 1], [1, 1, 1], [0, 0, 0]);
        Ok(Self { cfg: cfg.clone(), conv_in, down, mid_res, mid_attn, norm_out, conv_out, quant_conv })
    }

    /// Loads a diffusers VAE folder (config.json + diffusion_pytorch_model.safetensors) or its safetensors file.
    pub fn from_pretrained(dir_or_file: impl AsRef<FsPath>, device: Device) -> Result<Pretrained<Self>> {
        let p = dir_or_file.as_ref();
        let weights = if p.is_dir() { p.join("diffusion_pytorch_model.safetensors") } else { p.to_path_buf() };
        let paths =
            if p.is_dir() && weights.is_file() { checkpoint::resolve(&weights)? } else { checkpoint::resolve(p)? };
        let cfg = WanVaeConfig::from_json_file(&paths.config)?;
        let files = checkpoint::open_all(&paths.weights)?;
        checkpoint::build_and_load(device, &files, "", |vs| Self::new(vs, &cfg))
    }

    /// One chunk through the encoder with the running cache. [b, 3, t, h, w] -> [b, 2z, t', h/8, w/8]
    fn encode_chunk(&self, x: &Tensor, cache: &mut Cache) -> Tensor {
        cache.idx = 0;
        let mut x = self.conv_in.forward_cached(x, cache);
        for l in &self.down {
            x = match l {
                DownLayer::Res(r) => r.forward(&x, cache),
                DownLayer::Down(d) => d.forward(&x, cache),
            };
        }
        x = self.mid_res[0].forward(&x, cache);
        x = self.mid_attn.forward(&x);
        x = self.mid_res[1].forward(&x, cache);
        let x = self.norm_out.forward(&x).silu();
        self.conv_out.forward_cached(&x, cache)
    }

    /// diffusers `AutoencoderKLWan._encode`: `frames` [b, 3, T, H, W] in [-1, 1] -> moments [b, 2z, 1 + (T-1)/4, H/8, W/8]
    /// (mean then log-variance). Frames after the last full chunk of 4 are dropped, as diffusers does.
    pub fn moments(&self, frames: &Tensor) -> Result<Tensor> {
        let s = frames.size();
        let f = self.cfg.spatial_factor();
        if s.len() != 5 || s[1] != self.cfg.in_channels || s[2] < 1 || s[3] < f || s[4] < f {
            return Err(input_err(
                "frames",
                format!("got shape {s:?}, expected [batch, {}, T ≥ 1, H ≥ {f}, W ≥ {f}]", self.cfg.in_channels),
            ));
        }
        let x = frames.to_kind(self.quant_conv.conv.weight.kind());
        let mut cache = Cache { slots: Vec::new(), idx: 0 };
        let mut outs = vec![self.encode_chunk(&x.narrow(2, 0, 1), &mut cache)];
        for i in 1..self.cfg.latent_frames(s[2]) {
            outs.push(self.encode_chunk(&x.narrow(2, 1 + 4 * (i - 1), 4), &mut cache));
        }
        Ok(self.quant_conv.forward(&Tensor::cat(&outs, 2), None))
    }

    /// Latent mean (diffusers `encode(x).latent_dist.mean`). [b, 3, T, H, W] in [-1, 1] -> [b, z, 1 + (T-1)/4, H/8, W/8]
    pub fn forward(&self, frames: &Tensor) -> Result<Tensor> {
        Ok(self.moments(frames)?.narrow(1, 0, self.cfg.z_dim))
    }

    /// WoG's future-frame clip: `frames01` [batch, T, 3, H, W] in [0, 1], current frame first, T = 1 + 4k,
    /// H and W multiples of 8 -> tokens [batch, (1 + (T-1)/4)·(H/8)·(W/8), z], latent positions flattened (t, y, x).
    pub fn encode_clip(&self, frames01: &Tensor) -> Result<Tensor> {
        let s = frames01.size();
        let f = self.cfg.spatial_factor();
        if s.len() != 5
            || s[2] != 3
            || s[1] < 1
            || (s[1] - 1) % 4 != 0
            || s[3] % f != 0
            || s[4] % f != 0
            || s[3] < f
            || s[4] < f
        {
            return Err(input_err(
                "frames01",
                format!("got shape {s:?}, expected [batch, T = 1 + 4k, 3, H, W] with H, W positive multiples of {f}"),
            ));
        }
        let x = frames01.permute([0, 2, 1, 3, 4]) * 2.0 - 1.0;
        let m = self.forward(&x)?;
        let (b, z) = (s[0], self.cfg.z_dim);
        Ok(m.permute([0, 2, 3, 4, 1]).reshape([b, -1, z]))
    }

    /// Tokens of [`WanVaeEncoder::encode_clip`] for a T×H×W clip.
    pub fn num_clip_tokens(&self, t: i64, h: i64, w: i64) -> i64 {
        let f = self.cfg.spatial_factor();
        self.cfg.latent_frames(t) * (h / f) * (w / f)
    }
}

impl VisionEncoder for WanVaeEncoder {
    /// A single frame as a 1-frame clip: [batch, 3, H, W] in [0, 1] -> [batch, (H/8)·(W/8), z]
    fn encode(&self, pixels01: &Tensor) -> Tensor {
        match self.encode_clip(&pixels01.unsqueeze(1)) {
            Ok(t) => t,
            Err(e) => panic!("{e}"),
        }
    }
    fn dim(&self) -> i64 {
        self.cfg.z_dim
    }
    fn num_tokens(&self, h: i64, w: i64) -> i64 {
        self.num_clip_tokens(1, h, w)
    }
    fn name(&self) -> &str {
        "wan_vae"
    }
    fn validate(&self, pixels01: &Tensor) -> Result<()> {
        let f = self.cfg.spatial_factor();
        crate::common::check_image("pixels01", pixels01, 3, f)?;
        let s = pixels01.size();
        if s[2] % f != 0 || s[3] % f != 0 {
            return Err(input_err("pixels01", format!("got {}x{}, expected H, W multiples of {f}", s[2], s[3])));
        }
        Ok(())
    }
}
