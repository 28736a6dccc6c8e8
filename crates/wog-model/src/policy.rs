//! The policy: composes the VLM, the frozen encoders, the future encoder, the DiT head and the
//! condition predictor; one `loss` for every objective and `act` from the current frame only.

use crate::config::{ConditionTarget, PolicyConfig};
use crate::encoders::{self, FrozenEncoders};
use crate::future::FutureEncoder;
use crate::head::{DitHead, NativeHead};
use crate::losses::{LossOutput, Objective};
use crate::predictor::{cosine_loss, ConditionPredictor, TargetGroup};
use crate::state_decoder::StateDecoder;
use crate::vlm::Vlm;
use crate::{PolicyError, Result};
use wog_nn::{Device, Kind, Tensor, VarStore};

/// The future observations of a batch (training only; inference never sees them).
#[derive(Debug)]
pub enum FutureInput {
    /// [b, F, 3, H, W] in [0, 1]: the frames at t+stride, …, t+F·stride. The VAE also gets the current frame first.
    Frames(Tensor),
    /// Precomputed frozen features (the feature cache), one [b, frames, tokens, dim] per encoder.
    Features(Vec<Tensor>),
}

/// One training batch, already on the policy's device.
#[derive(Debug)]
pub struct PolicyBatch {
    /// [b, 3, H, W] float in [0, 1]: the current frames (may be [b, 3, 0, 0] when `vision_features` is given);
    /// [b, cameras, 3, H, W] for a VLM of several cameras (`vlm.cameras`).
    pub images: Tensor,
    /// [b, cameras · tokens, dim]: the VLM tower's features of the current frames, precomputed by its frozen
    /// encoder (the feature cache); used instead of `images` (see [`Policy::check_cached_vision`]).
    pub vision_features: Option<Tensor>,
    /// [b, head.state_dim]: the normalised state input, for a head configured with `state_dim`.
    pub state: Option<Tensor>,
    /// [b, state_decoder.dim]: the normalised state the decoder regresses from z (training only; a model with
    /// `state_decoder`, data with `state_target_key`).
    pub state_target: Option<Tensor>,
    pub instructions: Vec<String>,
    /// [b, horizon, action_dim], normalised.
    pub actions: Tensor,
    /// [b, horizon]: 1 inside the episode, 0 for padding past its end.
    pub action_mask: Tensor,
    /// [b]: 0 for samples without actions (human videos): their action loss is masked.
    pub has_actions: Tensor,
    pub future: Option<FutureInput>,
}

pub struct Policy {
    pub cfg: PolicyConfig,
    /// Every trainable parameter: `vlm.*`, `future.*`, `head.*`, `predictor.*`, `state_decoder.*`.
    pub vs: VarStore,
    pub vlm: Vlm,
    pub future: FutureEncoder,
    pub head: DitHead,
    pub predictor: ConditionPredictor,
    /// The training-only state decoder (`state_decoder.*`), when the config has one.
    pub state_decoder: Option<StateDecoder>,
    /// Frozen foundation encoders, in a store of their own (never checkpointed with the policy).
    pub frozen: FrozenEncoders,
    /// A snapshot of the head's weights that integrates chunks on f32 buffers ([`Policy::compile_native_head`]),
    /// used by the acting methods where it applies (CPU, f32). None until asked for: training changes the
    /// weights it copies.
    native_head: Option<NativeHead>,
}

impl Policy {
    /// Builds the policy; parameters are random (seeded) unless the config names weights.
    /// Holds libtorch's global generator throughout ([`wog_nn::with_global_rng`]), so policies built from one
    /// seed on concurrent threads are equal.
    pub fn new(cfg: &PolicyConfig, device: Device, seed: u64) -> Result<Self> {
        wog_nn::with_global_rng(|| Self::new_seeded(cfg, device, seed))
    }

    fn new_seeded(cfg: &PolicyConfig, device: Device, seed: u64) -> Result<Self> {
        let frozen = FrozenEncoders::for_policy(cfg, device, seed)?;
        wog_nn::manual_seed(seed.wrapping_add(1));
        let vs = VarStore::new(device);
        let root = vs.root();
        let (vlm, lm_weights) = encoders::build_vlm(&root / "vlm", &cfg.vlm)?;
        let z_dim = vlm.lm_cfg.hidden_size;
        let future = FutureEncoder::new(&root / "future", &cfg.future, &frozen.dims());
        let oc_tokens = cfg.future.qformer.num_queries;
        let image_tokens = vlm.num_lm_image_tokens();
        let head = DitHead::new(&root / "head", &cfg.head, z_dim, cfg.future.qformer.out_dim, oc_tokens, image_tokens);
        let groups = Self::target_groups(cfg, &frozen);
        let predictor = ConditionPredictor::new(&root / "predictor", &cfg.predictor, z_dim, &groups);
        let kp = cfg.vlm.keypoints.as_ref().map(|k| k.keypoints);
        let state_decoder =
            cfg.state_decoder.as_ref().map(|c| StateDecoder::new(&root / "state_decoder", c, z_dim, kp)).transpose()?;
        let policy =
            Self { cfg: cfg.clone(), vs, vlm, future, head, predictor, state_decoder, frozen, native_head: None };
        encoders::load_vlm_weights(&policy.vs, &cfg.vlm, lm_weights)?;
        Ok(policy)
    }

    /// The predictor's output groups for this config's target.
    pub fn target_groups(cfg: &PolicyConfig, frozen: &FrozenEncoders) -> Vec<TargetGroup> {
        match cfg.predictor.target {
            ConditionTarget::Compressed => {
                vec![TargetGroup {
                    name: "oc".into(),
                    tokens: cfg.future.qformer.num_queries,
                    dim: cfg.future.qformer.out_dim,
                }]
            }
            ConditionTarget::FullFeatures => frozen
                .shapes(cfg.future.num_frames)
                .into_iter()
                .map(|(name, frames, tokens, dim)| TargetGroup { name, tokens: frames * tokens, dim })
                .collect(),
        }
    }

    pub fn device(&self) -> Device {
        self.vs.device()
    }

    /// Sets `requires_grad` from the objective (the one rule in [`Objective::trainable`]); returns the trainable count.
    pub fn apply_objective(&self, obj: &Objective) -> usize {
        wog_nn::params::set_trainable(&self.vs, |n| obj.trainable(n))
    }

    /// Checks a batch: shapes against the config, instructions, finite values. Names the bad input.
    pub fn validate(&self, batch: &PolicyBatch) -> Result<()> {
        let s = self.cfg.vlm.image_size;
        let b = batch.actions.size().first().copied().unwrap_or(0);
        let h = &self.cfg.head;
        let c = self.vlm.cameras();
        match &batch.vision_features {
            None if c == 1 => wog_nn::check_shape("batch.images", &batch.images, &[b, 3, s, s]).map_err(input)?,
            None => wog_nn::check_shape("batch.images", &batch.images, &[b, c, 3, s, s]).map_err(input)?,
            Some(f) => {
                let (p, d) = (self.vlm.num_image_tokens(), self.vlm.vision_dim());
                wog_nn::check_shape("batch.vision_features", f, &[b, c * p, d]).map_err(input)?;
                if self.vlm.keypoints.is_some() {
                    wog_nn::check_shape("batch.images (vlm.keypoints reads them)", &batch.images, &[b, 3, s, s])
                        .map_err(input)?;
                }
                check_finite("batch.vision_features", f)?;
            }
        }
        wog_nn::check_shape("batch.actions", &batch.actions, &[b, h.horizon, h.action_dim]).map_err(input)?;
        wog_nn::check_shape("batch.action_mask", &batch.action_mask, &[b, h.horizon]).map_err(input)?;
        wog_nn::check_shape("batch.has_actions", &batch.has_actions, &[b]).map_err(input)?;
        self.check_state(batch.state.as_ref(), b)?;
        match (&self.state_decoder, &batch.state_target) {
            (Some(d), Some(t)) => wog_nn::check_shape("batch.state_target", t, &[b, d.dim]).map_err(input)?,
            (Some(d), None) => {
                return Err(PolicyError::Input(format!(
                    "batch.state_target: the model's state_decoder regresses a {}-D state; name it in data.sample.state_target_key",
                    d.dim
                )))
            }
            (None, _) => {}
        }
        if batch.instructions.len() as i64 != b {
            return Err(PolicyError::Input(format!(
                "batch.instructions: got {}, expected {b}",
                batch.instructions.len()
            )));
        }
        if let Some(i) = batch.instructions.iter().position(|s| s.trim().is_empty()) {
            return Err(PolicyError::Input(format!("batch.instructions[{i}]: empty, expected a task description")));
        }
        let finite = [
            ("batch.images", Some(&batch.images)),
            ("batch.actions", Some(&batch.actions)),
            ("batch.state_target", batch.state_target.as_ref()),
        ];
        for (name, t) in finite {
            if let Some(t) = t {
                check_finite(name, t)?;
            }
        }
        if let Some(FutureInput::Frames(f)) = &batch.future {
            let nf = self.cfg.future.num_frames as i64;
            wog_nn::check_shape("batch.future", f, &[b, nf, 3, -1, -1]).map_err(input)?;
            check_finite("batch.future", f)?;
        }
        Ok(())
    }

    /// A state input is given exactly when the head takes one, as [b, state_dim] of finite values.
    fn check_state(&self, state: Option<&Tensor>, b: i64) -> Result<()> {
        match (self.cfg.head.state_dim, state) {
            (None, None) => Ok(()),
            (Some(d), Some(s)) => {
                wog_nn::check_shape("state", s, &[b, d]).map_err(input)?;
                check_finite("state", s)
            }
            (Some(d), None) => Err(PolicyError::Input(format!(
                "state: this policy takes a {d}-D state input (head.state_dim); none was given"
            ))),
            (None, Some(_)) => Err(PolicyError::Input("state: this policy takes no state input (RGB only)".into())),
        }
    }

    /// The frozen features of the future frames (no gradient), one [b, frames, tokens, dim] per encoder.
    pub fn future_features(&self, batch: &PolicyBatch) -> Result<Vec<Tensor>> {
        match &batch.future {
            Some(FutureInput::Features(f)) => Ok(f.iter().map(|t| t.to_device(self.device())).collect()),
            // The future frames are the main camera's; so is the current frame a VAE encoder gets first.
            Some(FutureInput::Frames(frames)) if self.vlm.cameras() > 1 => {
                self.frozen.features(&batch.images.select(1, 0), frames)
            }
            Some(FutureInput::Frames(frames)) => self.frozen.features(&batch.images, frames),
            None => Err(PolicyError::Input(
                "batch.future: this objective needs the future frames or their cached features".into(),
            )),
        }
    }

    /// The loss of one batch under `obj` (L_I, L_II, vanilla or an ablation). Its draws from libtorch's global
    /// generator (τ, the flow's noise, dropout) hold it ([`wog_nn::with_global_rng`]), so a loss on one thread
    /// never lands inside a seeded build of a policy on another.
    pub fn loss(&self, batch: &PolicyBatch, obj: &Objective) -> Result<LossOutput> {
        wog_nn::with_global_rng(|| self.loss_holding_rng(batch, obj))
    }

    fn loss_holding_rng(&self, batch: &PolicyBatch, obj: &Objective) -> Result<LossOutput> {
        self.validate(batch)?;
        let out = self.vlm_forward(batch)?;
        let features = if obj.needs_future() { Some(self.future_features(batch)?) } else { None };
        let oc = match (&features, obj.future_in_head) {
            (Some(f), true) => Some(self.future.forward(f)?),
            _ => None,
        };
        let cond = self.conditions(&out, batch.state.as_ref(), oc.as_ref());
        let weight = batch.action_mask.to_kind(Kind::Float) * batch.has_actions.to_kind(Kind::Float).unsqueeze(-1);
        let flow = self.head.flow_loss(&batch.actions, &cond, &weight);
        let mut total = &flow * obj.flow_weight;
        let (mut condition, mut per_token) = (None, None);
        if obj.condition_loss {
            let f = features.as_ref().expect("needs_future");
            let targets = self.condition_targets(f)?;
            let preds = self.predictor.forward(&out.tail);
            let ones = Tensor::ones([batch.actions.size()[0]], (Kind::Float, self.device()));
            let mut loss_sum = Tensor::zeros([], (Kind::Float, self.device()));
            let mut cos_all = Vec::new();
            for (p, t) in preds.iter().zip(&targets) {
                let (l, c) = cosine_loss(p, t, &ones);
                loss_sum = loss_sum + l;
                cos_all.push(c);
            }
            let l = loss_sum / targets.len() as f64;
            total = total + &l * obj.condition_weight;
            condition = Some(l);
            per_token = Some(Tensor::cat(&cos_all, 0));
        }
        let state = match (&self.state_decoder, &batch.state_target) {
            // At weight 0 the decoder does not train (`Objective::trainable`): its forward would be wasted work.
            (Some(d), Some(t)) if obj.state_weight > 0.0 => {
                Some(d.loss(&out, &t.to_device(self.device()).to_kind(Kind::Float)))
            }
            _ => None,
        };
        if let Some(l) = &state {
            total = total + l * obj.state_weight;
        }
        Ok(LossOutput { total, flow, condition, state, condition_cos_per_token: per_token })
    }

    /// The VLM on a batch: from its precomputed tower features when given, else from its images.
    fn vlm_forward(&self, batch: &PolicyBatch) -> Result<crate::vlm::VlmOutput> {
        let k = self.cfg.predictor.last_k;
        match &batch.vision_features {
            Some(f) => {
                let pixels = self.vlm.keypoints.as_ref().map(|_| batch.images.to_device(self.device()));
                self.vlm.forward_features(&f.to_device(self.device()), pixels.as_ref(), &batch.instructions, k)
            }
            None => self.vlm.forward(&batch.images, &batch.instructions, k),
        }
    }

    /// Whether training may feed the VLM cached features of the current frame: its single tower must be
    /// the future branch's single per-frame encoder (same arch, weights, block, resolution) and frozen by
    /// `obj`, so that the cache holds exactly what the tower computes at inference.
    pub fn check_cached_vision(&self, obj: &Objective) -> Result<()> {
        let (v, f) = (&self.cfg.vlm.vision, &self.cfg.future.encoders);
        let same = match (v.as_slice(), f.as_slice()) {
            ([a], [b]) => {
                a.arch == b.arch
                    && a.weights == b.weights
                    && a.second_to_last == b.second_to_last
                    && a.block == b.block
                    && b.image_size.unwrap_or(self.cfg.vlm.image_size) == self.cfg.vlm.image_size
                    && a.image_size.unwrap_or(self.cfg.vlm.image_size) == self.cfg.vlm.image_size
            }
            _ => false,
        };
        if !same {
            return Err(PolicyError::Config(
                "cached current-frame features need one VLM tower equal to the one future encoder (arch, weights, second_to_last, block, image_size)".into(),
            ));
        }
        if v[0].weights.is_none() {
            return Err(PolicyError::Config(
                "cached current-frame features need pretrained tower weights (random towers differ between the VLM and the future branch)".into(),
            ));
        }
        if !obj.freeze_vision {
            return Err(PolicyError::Config(
                "cached current-frame features need a frozen VLM tower: set objective.freeze_vision = true".into(),
            ));
        }
        Ok(())
    }

    /// Targets of the condition predictor, detached: O^c from the frozen future encoder, or the full features.
    pub fn condition_targets(&self, features: &[Tensor]) -> Result<Vec<Tensor>> {
        let _guard = wog_nn::no_grad_guard();
        match self.cfg.predictor.target {
            ConditionTarget::Compressed => Ok(vec![self.future.forward(features)?.detach()]),
            ConditionTarget::FullFeatures => Ok(features
                .iter()
                .map(|f| {
                    let s = f.size();
                    f.reshape([s[0], s[1] * s[2], s[3]]).to_kind(Kind::Float).detach()
                })
                .collect()),
        }
    }

    /// Predicted and target conditions for diagnostics, from one pass over the batch's future frames:
    /// - the per-token cosine of prediction and target, averaged over the batch, [tokens] (concatenated over target
    ///   groups);
    /// - per target group, the batch sums of the target and of its unit vectors, (Σ_b t, Σ_b t/|t|), each
    ///   [tokens, dim]. Accumulated over a held-out set (and over ranks), they give the cosine that a constant
    ///   predictor — the set's mean target — scores: mean over samples of cos(t, mean t) = (Σ t/|t|)·unit(Σ t) / N.
    pub fn condition_cosine(&self, batch: &PolicyBatch) -> Result<(Tensor, Vec<(Tensor, Tensor)>)> {
        let _guard = wog_nn::no_grad_guard();
        let out = self.vlm_forward(batch)?;
        let targets = self.condition_targets(&self.future_features(batch)?)?;
        let preds = self.predictor.forward(&out.tail);
        let ones = Tensor::ones([batch.actions.size()[0]], (Kind::Float, self.device()));
        let cos =
            Tensor::cat(&preds.iter().zip(&targets).map(|(p, t)| cosine_loss(p, t, &ones).1).collect::<Vec<_>>(), 0);
        let sums = targets
            .iter()
            .map(|t| {
                let t = t.to_kind(Kind::Double);
                let unit = &t / t.norm_scalaropt_dim(2.0, [-1], true).clamp_min(1e-12);
                (t.sum_dim_intlist(0, false, Kind::Double), unit.sum_dim_intlist(0, false, Kind::Double))
            })
            .collect();
        Ok((cos, sums))
    }

    /// Converts uint8 images [b, H, W, 3] (or one [H, W, 3]) to [b, 3, H, W] in [0, 1], checking the size; for a
    /// VLM of c > 1 cameras, [b, c, H, W, 3] (or one [c, H, W, 3]) to [b, c, 3, H, W].
    pub fn prepare_images(&self, images: &Tensor) -> Result<Tensor> {
        let c = self.vlm.cameras();
        if c == 1 {
            return self.prepare_frames(images);
        }
        let images = if images.dim() == 4 { images.unsqueeze(0) } else { images.shallow_clone() };
        let s = images.size();
        if s.len() != 5 || s[1] != c {
            return Err(PolicyError::Input(format!(
                "image: got {s:?}, expected [b, {c}, H, W, 3] (vlm.cameras = {c})"
            )));
        }
        let frames = self.prepare_frames(&images.flatten(0, 1))?;
        Ok(frames.view([s[0], c, 3, s[2], s[3]]))
    }

    /// Converts single uint8 frames [n, H, W, 3] (or one [H, W, 3]), whatever camera they come from, to [n, 3, H, W]
    /// in [0, 1], checking the size: what the towers take ([`crate::vlm::Vlm::tower_features`]).
    pub fn prepare_frames(&self, images: &Tensor) -> Result<Tensor> {
        let images = if images.dim() == 3 { images.unsqueeze(0) } else { images.shallow_clone() };
        let s = self.cfg.vlm.image_size;
        wog_nn::check_shape("image", &images, &[-1, s, s, 3]).map_err(input)?;
        if images.kind() != Kind::Uint8 {
            return Err(PolicyError::Input(format!("image: got dtype {:?}, expected uint8", images.kind())));
        }
        Ok(images.to_device(self.device()).permute([0, 3, 1, 2]).to_kind(Kind::Float) / 255.0)
    }

    /// Acts from the current frame only: uint8 [H, W, 3] image ([c, H, W, 3] with `vlm.cameras` = c) + instruction -> [horizon, action_dim]
    /// normalised actions (un-normalise with the checkpoint's stats). Nothing about the future can be passed.
    pub fn act(&self, image: &Tensor, instruction: &str) -> Result<Tensor> {
        Ok(self.act_batch(image, None, &[instruction.to_string()])?.squeeze_dim(0))
    }

    /// Batched [`Policy::act`]: images [b, H, W, 3] uint8 -> [b, horizon, action_dim]. The initial noise comes
    /// from libtorch's process-wide RNG, so a row's answer depends on what ran before it; for answers independent
    /// of the batch and the thread use [`Policy::act_batch_seeded`].
    /// `state` [b, state_dim] (normalised) for a head with a state input, else None.
    pub fn act_batch(&self, images: &Tensor, state: Option<&Tensor>, instructions: &[String]) -> Result<Tensor> {
        let _guard = wog_nn::no_grad_guard();
        let cond = self.act_conditions(images, state, instructions)?;
        let b = cond.size()[0];
        let noise = Tensor::randn([b, self.cfg.head.horizon, self.cfg.head.action_dim], (Kind::Float, cond.device()))
            * self.cfg.head.sample_noise;
        self.sample(&cond, &noise)
    }

    /// Copies the head's weights for the acting methods' sampler on f32 buffers ([`NativeHead`]: the same chunks
    /// as [`DitHead::sample_from`] without libtorch's per-op cost). For a policy whose weights no longer change
    /// (a loaded checkpoint): what changes the weights afterwards (training, [`Policy::perturb_head`]) is not
    /// seen by the copy until this is called again.
    pub fn compile_native_head(&mut self) -> Result<()> {
        self.native_head = Some(NativeHead::new(&self.head, self.cfg.head.sample_steps)?);
        Ok(())
    }

    /// Whether the acting methods integrate with the native head (after [`Policy::compile_native_head`]).
    pub fn has_native_head(&self) -> bool {
        self.native_head.is_some()
    }

    /// The chunks from initial noise [b, horizon, action_dim] under conditions cond [b, m, hidden]: the native
    /// head where it applies (CPU, f32), else the planned libtorch sampler.
    pub fn sample(&self, cond: &Tensor, noise: &Tensor) -> Result<Tensor> {
        match &self.native_head {
            Some(n) if n.applies(cond) => Ok(n.sample(cond, noise)?),
            _ => Ok(self.head.sample_from(cond, noise, self.cfg.head.sample_steps)),
        }
    }

    /// [`Policy::act`] with the initial noise drawn from `seed` (see [`Policy::action_noise`]): the same image,
    /// instruction and seed give the same chunk. uint8 [H, W, 3] -> [horizon, action_dim].
    pub fn act_seeded(&self, image: &Tensor, instruction: &str, seed: u64) -> Result<Tensor> {
        Ok(self.act_batch_seeded(image, None, &[instruction.to_string()], &[seed])?.squeeze_dim(0))
    }

    /// Batched acting where row i's initial noise is drawn from `seeds[i]` alone (a Rust ChaCha8 stream, not
    /// libtorch's RNG), so each row's answer does not depend on the other rows, the batch size or the thread
    /// (up to float reassociation in batched kernels). images [b, H, W, 3] uint8, `b` instructions and seeds
    /// -> [b, horizon, action_dim] normalised.
    /// `state` [b, state_dim] normalised, for a head with a state input (else None).
    pub fn act_batch_seeded(
        &self,
        images: &Tensor,
        state: Option<&Tensor>,
        instructions: &[String],
        seeds: &[u64],
    ) -> Result<Tensor> {
        let _guard = wog_nn::no_grad_guard();
        let cond = self.act_conditions(images, state, instructions)?;
        let b = cond.size()[0];
        if seeds.len() as i64 != b {
            return Err(PolicyError::Input(format!("seeds: got {}, expected one per image ({b})", seeds.len())));
        }
        self.sample(&cond, &self.chunk_noise(seeds))
    }

    /// Adds seeded noise (N(0, `scale`²)) to every weight of the head. A freshly built head answers every input
    /// with the same chunk (its adaLN-Zero modulations and final layer start at zero); tests and smoke runs that
    /// need the chunk to depend on image, prompt and state call this on an untrained policy.
    pub fn perturb_head(&self, seed: u64, scale: f64) {
        wog_nn::with_global_rng(|| {
            wog_nn::manual_seed(seed);
            wog_nn::no_grad(|| {
                for (name, mut t) in wog_nn::io::named_variables(&self.vs) {
                    if name.starts_with("head.") {
                        let _ = t.g_add_(&(t.randn_like() * scale));
                    }
                }
            });
        });
    }

    /// The initial noise the sampler starts from for one chunk per seed: [`Policy::action_noise`] of each seed,
    /// scaled by `head.sample_noise`. -> [seeds, horizon, action_dim] f32 on the CPU.
    pub fn chunk_noise(&self, seeds: &[u64]) -> Tensor {
        Tensor::stack(&seeds.iter().map(|&s| self.action_noise(s)).collect::<Vec<_>>(), 0) * self.cfg.head.sample_noise
    }

    /// The initial noise of a seeded chunk: [horizon, action_dim] f32 standard normals (Box–Muller over a
    /// ChaCha8 stream seeded with `seed`), on the CPU. Documented so other implementations can reproduce it.
    pub fn action_noise(&self, seed: u64) -> Tensor {
        use rand_chacha::rand_core::{RngCore, SeedableRng};
        let (h, d) = (self.cfg.head.horizon, self.cfg.head.action_dim);
        let n = (h * d).max(0) as usize;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut unit = || (rng.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64);
        let mut v = Vec::with_capacity(n + 1);
        while v.len() < n {
            let (u1, u2) = (1.0 - unit(), unit());
            let r = (-2.0 * u1.ln()).sqrt();
            let a = std::f64::consts::TAU * u2;
            v.push((r * a.cos()) as f32);
            v.push((r * a.sin()) as f32);
        }
        v.truncate(n);
        Tensor::from_slice(&v).view([h, d])
    }

    /// The DiT's conditions for acting: images [b, H, W, 3] uint8 + b instructions (+ state) -> [b, m, hidden].
    fn act_conditions(&self, images: &Tensor, state: Option<&Tensor>, instructions: &[String]) -> Result<Tensor> {
        let images = self.prepare_images(images)?;
        let b = images.size()[0];
        self.check_state(state, b)?;
        let out = self.vlm.forward(&images, instructions, self.cfg.predictor.last_k)?;
        let state = state.map(|s| s.to_device(self.device()).to_kind(Kind::Float));
        Ok(self.conditions(&out, state.as_ref(), None))
    }

    /// The DiT's condition tokens from the VLM's output (z, and its image positions with `head.image_tokens`),
    /// the state (a head with `state_dim`) and O^c (stage I): [b, m, hidden].
    pub fn conditions(&self, out: &crate::vlm::VlmOutput, state: Option<&Tensor>, oc: Option<&Tensor>) -> Tensor {
        self.head.embed_conditions(&out.z, Some(&out.image), state, oc)
    }

    /// Parameter count of the trainable store (allocated).
    pub fn num_params(&self) -> u64 {
        wog_nn::params::count(&self.vs)
    }
}

/// An input error naming `name` unless every value of `t` is finite.
fn check_finite(name: &str, t: &Tensor) -> Result<()> {
    if bool::try_from(t.isfinite().all()).unwrap_or(false) {
        Ok(())
    } else {
        Err(PolicyError::Input(format!("{name}: contains NaN or infinite values")))
    }
}

fn input(e: wog_nn::NnError) -> PolicyError {
    match e {
        wog_nn::NnError::Shape(s) => PolicyError::Input(s),
        e => PolicyError::Nn(e),
    }
}
