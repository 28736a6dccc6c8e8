//! Prismatic-style VLM backbone (OpenVLA's layout): vision tower(s) → MLP projector → causal LM.
//!
//! Prompt = `[image tokens][tokenized instruction][cognition token]`. The forward returns **z**, the
//! last hidden state at the learnable cognition token (the last position), and the last `k` hidden
//! states the condition predictor attends. Batches are left-padded, so the cognition token is always
//! the last position; position ids come from the attention mask.
//!
//! Parameter names follow OpenVLA's checkpoint (`vision_backbone.featurizer.*`,
//! `vision_backbone.fused_featurizer.*`, `projector.fc1/fc2/fc3`, `language_model.model.*`), under `vlm.`.

use crate::config::{ProjectorKind, VlmConfig};
use crate::keypoints::KeypointTower;
use crate::{PolicyError, Result};
use wog_lm::{LlamaConfig, LlamaModel};
use wog_nn::layers::{Linear, INIT_STD};
use wog_nn::{Init, Path, Tensor};
use wog_vision::VisionEncoder;

/// The instruction tokenizer (ids without BOS; [`TextTokenizer::bos_id`] is prepended by the prompt).
#[derive(Debug, Clone)]
pub enum TextTokenizer {
    Bytes(wog_lm::tokenizer::ByteTokenizer),
    Words(wog_lm::WordTokenizer),
    /// A real LM tokenizer (HF `tokenizer.json` or the one embedded in a GGUF). `adds_bos`: its encodings
    /// start with BOS, which [`TextTokenizer::encode`] strips and the prompt puts back first.
    Lm {
        tok: wog_lm::Tokenizer,
        adds_bos: bool,
    },
}

impl TextTokenizer {
    /// Wraps a wog-lm tokenizer; whether it adds BOS is read off one probe encoding.
    pub fn from_lm(tok: wog_lm::Tokenizer) -> std::result::Result<Self, String> {
        let probe = tok.encode("a").map_err(|e| e.to_string())?;
        let adds_bos = tok.bos_id().is_some() && probe.first().copied() == tok.bos_id();
        Ok(TextTokenizer::Lm { tok, adds_bos })
    }

    pub fn vocab_size(&self) -> usize {
        match self {
            TextTokenizer::Bytes(_) => wog_lm::tokenizer::ByteTokenizer::VOCAB_SIZE as usize,
            TextTokenizer::Words(t) => t.vocab_size as usize,
            TextTokenizer::Lm { tok, .. } => tok.vocab_size() as usize,
        }
    }

    pub fn encode(&self, text: &str) -> std::result::Result<Vec<i64>, String> {
        match self {
            TextTokenizer::Bytes(t) => Ok(t.encode(text)[1..].to_vec()),
            TextTokenizer::Words(t) => Ok(t.encode(text)[1..].to_vec()),
            TextTokenizer::Lm { tok, adds_bos } => {
                let ids = tok.encode(text).map_err(|e| e.to_string())?;
                let strip = *adds_bos && !ids.is_empty() && ids.first().copied() == tok.bos_id();
                Ok(if strip { ids[1..].to_vec() } else { ids })
            }
        }
    }

    pub fn bos_id(&self) -> Option<i64> {
        match self {
            TextTokenizer::Bytes(_) => Some(wog_lm::tokenizer::ByteTokenizer::BOS),
            TextTokenizer::Words(_) => Some(wog_lm::WordTokenizer::BOS),
            TextTokenizer::Lm { tok, adds_bos } => tok.bos_id().filter(|_| *adds_bos),
        }
    }
}

/// fc1 → GELU → fc2 (→ GELU → fc3 for fused towers).
#[derive(Debug)]
pub struct Projector {
    fc: Vec<Linear>,
}

impl Projector {
    pub fn new(vs: Path, kind: ProjectorKind, vision_dim: i64, lm_dim: i64) -> Self {
        let fc = match kind {
            ProjectorKind::GeluMlp => {
                vec![Linear::new(&vs / "fc1", vision_dim, lm_dim, true), Linear::new(&vs / "fc2", lm_dim, lm_dim, true)]
            }
            ProjectorKind::FusedGeluMlp => vec![
                Linear::new(&vs / "fc1", vision_dim, 4 * vision_dim, true),
                Linear::new(&vs / "fc2", 4 * vision_dim, lm_dim, true),
                Linear::new(&vs / "fc3", lm_dim, lm_dim, true),
            ],
        };
        Self { fc }
    }

    pub fn num_params(kind: ProjectorKind, v: i64, d: i64) -> u64 {
        match kind {
            ProjectorKind::GeluMlp => Linear::num_params(v, d, true) + Linear::num_params(d, d, true),
            ProjectorKind::FusedGeluMlp => {
                Linear::num_params(v, 4 * v, true) + Linear::num_params(4 * v, d, true) + Linear::num_params(d, d, true)
            }
        }
    }

    /// [b, p, vision_dim] -> [b, p, lm_dim]
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let mut y = self.fc[0].forward(x);
        for fc in &self.fc[1..] {
            y = fc.forward(&y.gelu("none"));
        }
        y
    }
}

/// Image tokens the LM sees for a tower grid of `tower_tokens` patches pooled to `pool`² (what
/// [`wog_nn::layers::pool_token_grid`] returns: a grid no larger than `pool` is kept).
pub fn lm_image_tokens(tower_tokens: i64, pool: Option<i64>) -> i64 {
    match pool {
        Some(g) if g * g < tower_tokens => g * g,
        _ => tower_tokens,
    }
}

/// What the VLM gives the rest of the policy.
#[derive(Debug)]
pub struct VlmOutput {
    /// [b, lm_dim]: the cognition token's last hidden state.
    pub z: Tensor,
    /// [b, k, lm_dim]: the last k positions of the last hidden states (k = predictor.last_k).
    pub tail: Tensor,
    /// [b, p, lm_dim]: the last hidden states at the p image positions (what the DiT cross-attends beside z
    /// with `head.image_tokens`).
    pub image: Tensor,
    /// [b, 2·keypoints]: the keypoint tower's coordinates (`vlm.keypoints`), what its token is made from.
    pub keypoints: Option<Tensor>,
}

pub struct Vlm {
    pub cfg: VlmConfig,
    pub vision: Vec<Box<dyn VisionEncoder>>,
    pub projector: Projector,
    pub lm: LlamaModel,
    pub lm_cfg: LlamaConfig,
    /// [1, 1, lm_dim]
    cognition_token: Tensor,
    pub tokenizer: TextTokenizer,
    /// The trainable keypoint tower over the pixels (`vlm.keypoints`), when configured.
    pub keypoints: Option<KeypointTower>,
}

impl std::fmt::Debug for Vlm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Vlm").field("towers", &self.vision.len()).field("lm", &self.lm_cfg).finish()
    }
}

impl Vlm {
    /// `vs` is the policy's `vlm` path; `vision` were built under `vs / "vision_backbone"`.
    pub fn new(
        vs: Path,
        cfg: &VlmConfig,
        vision: Vec<Box<dyn VisionEncoder>>,
        lm_cfg: LlamaConfig,
        tokenizer: TextTokenizer,
    ) -> Result<Self> {
        let vision_dim: i64 = vision.iter().map(|v| v.dim()).sum();
        let d = lm_cfg.hidden_size;
        if tokenizer.vocab_size() as i64 > lm_cfg.vocab_size {
            return Err(PolicyError::Config(format!(
                "vlm: tokenizer has {} tokens but the LM's vocab_size is {}",
                tokenizer.vocab_size(),
                lm_cfg.vocab_size
            )));
        }
        if cfg.cameras < 1 || (cfg.cameras > 1 && cfg.keypoints.is_some()) {
            return Err(PolicyError::Config(format!(
                "vlm.cameras = {}: give 1 or more (and 1 with vlm.keypoints, whose tower reads one camera)",
                cfg.cameras
            )));
        }
        let keypoints = match &cfg.keypoints {
            Some(k) => Some(KeypointTower::new(&vs / "keypoint_tower", k, d)?),
            None => None,
        };
        Ok(Self {
            keypoints,
            cfg: cfg.clone(),
            projector: Projector::new(&vs / "projector", cfg.projector, vision_dim, d),
            lm: LlamaModel::new(&vs / "language_model" / "model", &lm_cfg),
            cognition_token: vs.var("cognition_token", &[1, 1, d], Init::Randn { mean: 0.0, stdev: INIT_STD }),
            vision,
            lm_cfg,
            tokenizer,
        })
    }

    /// Number of patch tokens the towers give for one camera's image (before `vision_pool`).
    pub fn num_image_tokens(&self) -> i64 {
        self.vision[0].num_tokens(self.cfg.image_size, self.cfg.image_size)
    }

    /// Cameras of the current frame (`vlm.cameras`).
    pub fn cameras(&self) -> i64 {
        self.cfg.cameras
    }

    /// Number of image tokens the LM sees, every camera's (after `vision_pool`).
    pub fn num_lm_image_tokens(&self) -> i64 {
        self.cfg.cameras * lm_image_tokens(self.num_image_tokens(), self.cfg.vision_pool)
    }

    /// Width of the fused tower features the projector takes.
    pub fn vision_dim(&self) -> i64 {
        self.vision.iter().map(|v| v.dim()).sum()
    }

    /// Token ids of one instruction in the prompt template (BOS first where the tokenizer has one).
    pub fn prompt_ids(&self, instruction: &str) -> Result<Vec<i64>> {
        let instruction = instruction.trim();
        if instruction.is_empty() {
            return Err(PolicyError::Input("instruction: got an empty string, expected a task description".into()));
        }
        let text = self.cfg.prompt.replace("{instruction}", &instruction.to_lowercase());
        let mut ids = self.tokenizer.encode(&text).map_err(|e| PolicyError::Input(format!("instruction: {e}")))?;
        ids.truncate(self.cfg.max_text_tokens);
        if let Some(bos) = self.tokenizer.bos_id() {
            ids.insert(0, bos);
        }
        Ok(ids)
    }

    /// Patch features of every camera, camera after camera: images [b, 3, H, W] in [0, 1] (one camera) or
    /// [b, c, 3, H, W] (`vlm.cameras` = c) -> [b, c·p, Σ dim].
    pub fn vision_features(&self, images: &Tensor) -> Result<Tensor> {
        let (c, s) = (self.cfg.cameras, images.size());
        match s.len() {
            4 if c == 1 => self.tower_features(images),
            5 if s[1] == c => {
                let f = self.tower_features(&images.flatten(0, 1))?;
                let (p, d) = (f.size()[1], f.size()[2]);
                Ok(f.view([s[0], c * p, d]))
            }
            _ => Err(PolicyError::Input(format!(
                "images: got {s:?}, expected [b, {}3, H, W] (vlm.cameras = {c})",
                if c == 1 { String::new() } else { format!("{c}, ") }
            ))),
        }
    }

    /// Patch features of all towers for single images, fused on channels: [n, 3, H, W] in [0, 1] -> [n, p, Σ dim].
    pub fn tower_features(&self, images: &Tensor) -> Result<Tensor> {
        let feats: Vec<Tensor> = self.vision.iter().map(|v| v.encode(images)).collect();
        let p = feats[0].size()[1];
        if let Some(bad) = feats.iter().find(|f| f.size()[1] != p) {
            return Err(PolicyError::Config(format!(
                "vlm: fused vision towers give different token counts ({p} vs {}); use one patch grid",
                bad.size()[1]
            )));
        }
        Ok(Tensor::cat(&feats, -1))
    }

    /// images [b, 3, H, W] in [0, 1] (with `vlm.cameras` = c > 1: [b, c, 3, H, W]), one instruction per row
    /// -> z and the last-k hidden states.
    pub fn forward(&self, images: &Tensor, instructions: &[String], last_k: i64) -> Result<VlmOutput> {
        // The keypoint tower (one camera only) reads the pixels too.
        let pixels = (self.cfg.cameras == 1).then_some(images);
        self.forward_features(&self.vision_features(images)?, pixels, instructions, last_k)
    }

    /// The same from the towers' patch features (e.g. a frozen tower's, read from the feature cache):
    /// features [b, c·p, Σ dim] (c = `vlm.cameras`, camera after camera) -> z and the last-k hidden states.
    /// `pixels` [b, 3, H, W] in [0, 1]: the frames themselves, which the keypoint tower reads (needed exactly when
    /// `vlm.keypoints` is set).
    pub fn forward_features(
        &self,
        features: &Tensor,
        pixels: Option<&Tensor>,
        instructions: &[String],
        last_k: i64,
    ) -> Result<VlmOutput> {
        let b = features.size()[0];
        if instructions.len() as i64 != b {
            return Err(PolicyError::Input(format!(
                "instructions: got {}, expected one per image ({b})",
                instructions.len()
            )));
        }
        let c = self.cfg.cameras;
        let fs = features.size();
        // Each camera's grid is pooled on its own: [b, c·p, d] -> [b·c, p, d] -> [b·c, p', d] -> [b, c·p', d].
        if fs.len() != 3 || fs[1] % c != 0 {
            return Err(PolicyError::Input(format!(
                "vision features: got {fs:?}, expected [b, {c}·tokens, dim] (vlm.cameras = {c})"
            )));
        }
        let grids = features.reshape([fs[0] * c, fs[1] / c, fs[2]]);
        let features = match self.cfg.vision_pool {
            Some(g) => wog_nn::layers::pool_token_grid(&grids, g)?,
            None => grids,
        };
        let features = features.reshape([b, -1, fs[2]]);
        let img = self.projector.forward(&features);
        let p = img.size()[1];
        // The keypoint tokens follow the image tokens; `image` below stays the towers' positions.
        let keypoints = match (&self.keypoints, pixels) {
            (None, _) => None,
            (Some(k), Some(x)) if x.size().len() == 4 && x.size()[0] == b && x.size()[2] > 0 => {
                Some(k.forward(&x.to_kind(img.kind())))
            }
            (Some(_), _) => {
                return Err(PolicyError::Input(format!(
                    "vlm.keypoints reads the current frames' pixels: expected [{b}, 3, H, W] images beside the features"
                )))
            }
        };
        let (keypoints, coords) = match keypoints {
            Some((t, c)) => (Some(t), Some(c)),
            None => (None, None),
        };
        let img = match &keypoints {
            Some(k) => Tensor::cat(&[&img, k], 1),
            None => img,
        };
        let device = img.device();
        let ids: Vec<Vec<i64>> = instructions.iter().map(|s| self.prompt_ids(s)).collect::<Result<_>>()?;
        let max_len = ids.iter().map(|v| v.len()).max().unwrap_or(0) as i64;
        let total = img.size()[1] + max_len + 1;
        let d = self.lm_cfg.hidden_size;
        let cog = self.cognition_token.to_kind(img.kind());
        let mut seqs = Vec::with_capacity(b as usize);
        let mut mask = vec![0i64; (b * total) as usize];
        // Row i's image tokens sit after its left padding: flat positions i·total + pad_i + j.
        let mut image_rows = Vec::with_capacity((b * p) as usize);
        for (i, row) in ids.iter().enumerate() {
            let pad = max_len - row.len() as i64;
            image_rows.extend((0..p).map(|j| i as i64 * total + pad + j));
            let text = self.lm.embed(&Tensor::from_slice(row).to_device(device).unsqueeze(0)).to_kind(img.kind());
            let mut parts = Vec::with_capacity(4);
            if pad > 0 {
                parts.push(Tensor::zeros([1, pad, d], (img.kind(), device)));
            }
            parts.push(img.narrow(0, i as i64, 1));
            parts.push(text);
            parts.push(cog.shallow_clone());
            seqs.push(Tensor::cat(&parts, 1));
            for j in pad..total {
                mask[i * total as usize + j as usize] = 1;
            }
        }
        let embeds = Tensor::cat(&seqs, 0);
        let mask = Tensor::from_slice(&mask).view([b, total]).to_device(device);
        let out = self.lm.forward_embeds(&embeds, Some(&mask));
        let h = out.last_hidden_state;
        let mut z = h.select(1, total - 1);
        if let (Some(k), true) = (&keypoints, self.cfg.keypoints.as_ref().is_some_and(|c| c.to_z)) {
            z = z + k.mean_dim(1, false, k.kind());
        }
        let tail = h.narrow(1, total - last_k, last_k);
        let rows = Tensor::from_slice(&image_rows).to_device(device);
        let image = h.reshape([b * total, d]).index_select(0, &rows).view([b, p, d]);
        Ok(VlmOutput { z, tail, image, keypoints: coords })
    }
}
