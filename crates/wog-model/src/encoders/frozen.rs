//! The frozen vision foundation models of the future branch (stage I's targets).
//!
//! They live in their own [`VarStore`] (never trained, never saved with the policy) and are
//! fingerprinted so cached features are keyed by the exact weights.

use super::registry::{build_encoder, load_encoder_weights, Arch};
use crate::config::FutureConfig;
use crate::{PolicyError, Result};
use wog_nn::{Device, Kind, Tensor, VarStore};
use wog_vision::{VisionEncoder, WanVaeEncoder};

/// One frozen encoder and the resolution it sees. `clip`: the encoder takes [current, futures…] as one
/// video clip (the Wan VAE) instead of each future frame alone.
struct Frozen {
    name: String,
    enc: FrozenKind,
    image_size: i64,
    /// What decides its features besides the weights (architecture, resolution, block read): part of the
    /// feature cache's key, so a cache built at another resolution is never read as this one's.
    features: String,
}

enum FrozenKind {
    PerFrame(Box<dyn VisionEncoder>),
    Clip(WanVaeEncoder),
}

impl FrozenKind {
    fn as_encoder(&self) -> &dyn VisionEncoder {
        match self {
            FrozenKind::PerFrame(e) => e.as_ref(),
            FrozenKind::Clip(v) => v,
        }
    }
}

/// The frozen vision foundation models of the future branch.
pub struct FrozenEncoders {
    pub vs: VarStore,
    encs: Vec<Frozen>,
    /// Fingerprint of every frozen weight (keys the feature cache).
    pub fingerprint: String,
}

impl FrozenEncoders {
    /// `default_size`: the resolution frames are resized to when a spec gives none.
    pub fn new(cfg: &FutureConfig, default_size: i64, device: Device) -> Result<Self> {
        let vs = VarStore::new(device);
        let mut encs = Vec::new();
        for spec in &cfg.encoders {
            let path = &vs.root() / "encoders" / &spec.name;
            let enc = match Arch::resolve(spec)? {
                Arch::WanVae(c) => FrozenKind::Clip(WanVaeEncoder::new(path, &c)?),
                _ => FrozenKind::PerFrame(build_encoder(path, spec)?),
            };
            load_encoder_weights(&vs, &format!("encoders.{}.", spec.name), spec)?;
            let image_size = spec.image_size.unwrap_or(default_size);
            let mut features = format!("{} {image_size}px second_to_last={}", spec.arch, spec.second_to_last);
            if let Some(b) = spec.block {
                features += &format!(" block={b}");
            }
            encs.push(Frozen { name: spec.name.clone(), enc, image_size, features });
        }
        let mut vs = vs;
        vs.freeze();
        let fingerprint = wog_nn::params::fingerprint(&vs);
        Ok(Self { vs, encs, fingerprint })
    }

    /// The frozen encoders exactly as [`crate::Policy::new`] builds them for `seed` (random weights
    /// are seeded, so a feature cache built from these matches the policy's).
    pub fn for_policy(cfg: &crate::PolicyConfig, device: Device, seed: u64) -> Result<Self> {
        wog_nn::with_global_rng(|| {
            wog_nn::manual_seed(seed);
            Self::new(&cfg.future, cfg.vlm.image_size, device)
        })
    }

    /// (encoder name, fingerprint of its weights, architecture, resolution and block) when the branch has
    /// exactly one per-frame encoder: the key of its feature cache.
    pub fn cache_key(&self) -> Option<(String, String)> {
        match self.encs.as_slice() {
            [e] if matches!(e.enc, FrozenKind::PerFrame(_)) => {
                Some((e.name.clone(), wog_nn::params::fingerprint_parts(&[&self.fingerprint, &e.features])))
            }
            _ => None,
        }
    }

    /// Encodes frames for the cache: [n, 3, H, W] in [0, 1] -> [n, tokens, dim] (the single per-frame encoder).
    pub fn encode_frames(&self, frames: &Tensor) -> Result<Tensor> {
        let _g = wog_nn::no_grad_guard();
        match self.encs.as_slice() {
            [Frozen { enc: FrozenKind::PerFrame(e), image_size, .. }] => {
                Ok(e.try_encode(&resize(&frames.to_kind(Kind::Float), *image_size))?)
            }
            _ => Err(PolicyError::Config("the feature cache needs exactly one per-frame frozen encoder".into())),
        }
    }

    /// Feature width of each encoder, in config order.
    pub fn dims(&self) -> Vec<i64> {
        self.encs.iter().map(|e| e.enc.as_encoder().dim()).collect()
    }

    /// (name, frames, tokens per frame, dim) of each encoder's output for `num_frames` future frames.
    pub fn shapes(&self, num_frames: usize) -> Vec<(String, i64, i64, i64)> {
        self.encs
            .iter()
            .map(|e| {
                let enc = e.enc.as_encoder();
                let per_frame = enc.num_tokens(e.image_size, e.image_size);
                let frames = match e.enc {
                    FrozenKind::Clip(_) => 1 + num_frames as i64 / 4,
                    FrozenKind::PerFrame(_) => num_frames as i64,
                };
                (e.name.clone(), frames, per_frame, enc.dim())
            })
            .collect()
    }

    /// current [b, 3, H, W], future [b, F, 3, H, W] in [0, 1] -> one [b, F, tokens, dim] per encoder (no grad).
    /// The VAE sees the clip [current, futures…] (T = 1 + F) and yields 1 + F/4 latent frames.
    pub fn features(&self, current: &Tensor, future: &Tensor) -> Result<Vec<Tensor>> {
        let _g = wog_nn::no_grad_guard();
        let (b, f) = (future.size()[0], future.size()[1]);
        let frames = future.flatten(0, 1).to_kind(Kind::Float);
        let mut out = Vec::with_capacity(self.encs.len());
        for e in &self.encs {
            if let FrozenKind::Clip(vae) = &e.enc {
                let clip = Tensor::cat(&[current.to_kind(Kind::Float).unsqueeze(1), future.to_kind(Kind::Float)], 1);
                let s = e.image_size;
                let clip = resize(&clip.flatten(0, 1), s).view([b, f + 1, 3, s, s]);
                let tokens = vae.encode_clip(&clip)?;
                let lat = 1 + f / 4;
                let t = tokens.size();
                out.push(tokens.view([b, lat, t[1] / lat, t[2]]));
                continue;
            }
            let x = resize(&frames, e.image_size);
            let feats = e.enc.as_encoder().try_encode(&x)?;
            let s = feats.size();
            out.push(feats.view([b, f, s[1], s[2]]));
        }
        Ok(out)
    }

    pub fn names(&self) -> Vec<String> {
        self.encs.iter().map(|e| e.name.clone()).collect()
    }
}

/// Bilinear resize of [n, 3, H, W] to size×size (identity when already that size).
pub fn resize(x: &Tensor, size: i64) -> Tensor {
    let s = x.size();
    if s[2] == size && s[3] == size {
        x.shallow_clone()
    } else {
        x.upsample_bilinear2d([size, size], false, None, None)
    }
}
