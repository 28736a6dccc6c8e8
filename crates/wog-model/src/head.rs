//! DiT action head with rectified flow.
//!
//! **Time convention (rectified flow).** τ ∈ [0, 1]; **τ = 0 is pure noise, τ = 1 is the data**:
//! `x_τ = τ·A + (1 − τ)·ε`, ε ~ N(0, I). The network predicts the velocity `v = dx_τ/dτ = A − ε`.
//! Sampling integrates from τ = 0 (noise) to τ = 1 (actions) with `steps` Euler steps.
//!
//! Architecture: action tokens (one per step of the chunk) + learned positions; every block applies
//! adaLN-Zero-modulated self-attention over the action tokens (modulated by the timestep embedding),
//! **cross-attention to the condition tokens** (`[z; O^c]` in stage I, `[z]` in stage II and at
//! inference) and a modulated MLP. Names follow CogACT's DiT (`x_embedder`, `t_embedder`,
//! `z_embedder`, `positional_embedding`, `blocks.N`, `final_layer`).

use crate::config::HeadConfig;
use wog_nn::attention::{Attention, AttnConfig, AttnNames};
use wog_nn::layers::{sinusoidal_embedding, Activation, LayerNorm, Linear, Mlp};
use wog_nn::{Init, Kind, Path, Tensor};

mod native;
pub use native::NativeHead;

const FREQ_DIM: i64 = 256;

/// Timestep embedder: sinusoidal(256) → Linear → SiLU → Linear.
#[derive(Debug)]
struct TimestepEmbedder {
    fc1: Linear,
    fc2: Linear,
}

impl TimestepEmbedder {
    fn new(vs: Path, hidden: i64) -> Self {
        Self {
            fc1: Linear::new(&vs / "mlp" / "0", FREQ_DIM, hidden, true),
            fc2: Linear::new(&vs / "mlp" / "2", hidden, hidden, true),
        }
    }

    /// τ [batch] in [0, 1] -> [batch, hidden]. τ is scaled by 1000 so the sinusoid sees DiT's usual range.
    fn forward(&self, tau: &Tensor) -> Tensor {
        let emb = sinusoidal_embedding(&(tau * 1000.0), FREQ_DIM, 10_000.0);
        self.fc2.forward(&self.fc1.forward(&emb).silu())
    }

    fn num_params(hidden: i64) -> u64 {
        Linear::num_params(FREQ_DIM, hidden, true) + Linear::num_params(hidden, hidden, true)
    }
}

/// One DiT block: modulated self-attention, cross-attention to the conditions, modulated MLP.
#[derive(Debug)]
struct DitBlock {
    norm1: LayerNorm,
    attn: Attention,
    norm2: LayerNorm,
    cross_attn: Attention,
    norm3: LayerNorm,
    mlp: Mlp,
    ada_ln: Linear,
}

fn modulate(x: &Tensor, shift: &Tensor, scale: &Tensor) -> Tensor {
    x * (scale.unsqueeze(1) + 1.0) + shift.unsqueeze(1)
}

impl DitBlock {
    fn new(vs: Path, h: i64, heads: i64, mlp_ratio: f64) -> Self {
        let dev = vs.device();
        let mlp_hidden = (h as f64 * mlp_ratio) as i64;
        Self {
            norm1: LayerNorm::no_affine(h, 1e-6, dev),
            attn: Attention::new(&vs / "attn", AttnConfig::self_attn(h, heads), AttnNames::PROJ),
            norm2: LayerNorm::new(&vs / "norm2", h, 1e-6),
            cross_attn: Attention::new(&vs / "cross_attn", AttnConfig::self_attn(h, heads), AttnNames::PROJ),
            norm3: LayerNorm::no_affine(h, 1e-6, dev),
            mlp: Mlp::new(&vs / "mlp", h, mlp_hidden, Activation::GeluTanh),
            ada_ln: Linear::zeros(&vs / "adaLN_modulation" / "1", h, 6 * h, true),
        }
    }

    fn num_params(h: i64, mlp_ratio: f64) -> u64 {
        let mlp_hidden = (h as f64 * mlp_ratio) as i64;
        2 * AttnConfig::self_attn(h, 1).num_params()
            + LayerNorm::num_params(h)
            + Mlp::num_params(h, mlp_hidden, h)
            + Linear::num_params(h, 6 * h, true)
    }

    /// The block's adaLN modulations per step, (shift1, scale1 + 1, gate1, shift2, scale2 + 1, gate2): for
    /// timestep embeddings t [s, h] (row i = step i) [h] vectors that apply to the whole batch (τ is the same for
    /// every row of a chunk); for t [s, b, h] (τ plus each row's global conditions) [b, 1, h] per row.
    fn step_modulations(&self, t: &Tensor) -> Vec<[Tensor; 6]> {
        step_rows(&self.ada_ln.forward(&t.silu()).chunk(6, -1), t.size()[0], |m| {
            [m(0), m(1) + 1.0, m(2), m(3), m(4) + 1.0, m(5)]
        })
    }

    /// What cross-attention to fixed conditions gives at every step: with one condition token its output does
    /// not depend on the queries (softmax over one key is 1); otherwise the keys and values, projected once.
    fn cross_cache(&self, cond: &Tensor) -> CrossCache {
        let (k, v) = self.cross_attn.project_kv(cond);
        if cond.size()[1] == 1 {
            CrossCache::Constant(self.cross_attn.single_token_output(&v))
        } else {
            CrossCache::KeysValues(k, v)
        }
    }

    /// [`DitBlock::forward`] with the modulations of one step, the self-attention's fused projections and the
    /// conditions' cache precomputed: each modulation rides in its LayerNorm's affine, each gated residual is one
    /// `addcmul`. x [b, n, h] -> [b, n, h]
    fn forward_planned(
        &self,
        x: &Tensor,
        m: &[Tensor; 6],
        qkv: &(Tensor, Option<Tensor>),
        cross: &CrossCache,
    ) -> Tensor {
        let y = norm_modulated(x, &self.norm1, &m[0], &m[1]);
        let x = x.addcmul(&m[2], &self.attn.forward_self_fused(&y, qkv));
        let x = match cross {
            CrossCache::Constant(c) => x + c,
            CrossCache::KeysValues(k, v) => &x + self.cross_attn.forward_cross_kv(&self.norm2.forward(&x), k, v, None),
        };
        let y = norm_modulated(&x, &self.norm3, &m[3], &m[4]);
        x.addcmul(&m[5], &self.mlp.forward(&y))
    }

    /// x [b, n, h], cond [b, m, h], t [b, h] -> [b, n, h]
    fn forward(&self, x: &Tensor, cond: &Tensor, t: &Tensor) -> Tensor {
        let m = self.ada_ln.forward(&t.silu()).chunk(6, -1);
        let (sh1, sc1, g1, sh2, sc2, g2) = (&m[0], &m[1], &m[2], &m[3], &m[4], &m[5]);
        let x = x + g1.unsqueeze(1) * self.attn.forward_self(&modulate(&self.norm1.forward(x), sh1, sc1), None);
        let x = &x + self.cross_attn.forward_cross(&self.norm2.forward(&x), cond, None);
        &x + g2.unsqueeze(1) * self.mlp.forward(&modulate(&self.norm3.forward(&x), sh2, sc2))
    }
}

/// Per-step rows of chunked modulations: each chunk is [s, h] (→ [h] a step) or [s, b, h] (→ [b, 1, h]).
fn step_rows<const N: usize>(
    chunks: &[Tensor],
    steps: i64,
    f: impl Fn(&dyn Fn(usize) -> Tensor) -> [Tensor; N],
) -> Vec<[Tensor; N]> {
    (0..steps)
        .map(|i| {
            f(&|j: usize| {
                let r = chunks[j].get(i);
                if r.dim() == 1 {
                    r
                } else {
                    r.unsqueeze(1)
                }
            })
        })
        .collect()
}

/// An affine-free LayerNorm of x [b, n, h] modulated by (shift, scale + 1): [h] each rides in the LayerNorm's
/// affine; [b, 1, h] (per-row modulations) is applied after it.
fn norm_modulated(x: &Tensor, norm: &LayerNorm, shift: &Tensor, scale1: &Tensor) -> Tensor {
    if scale1.dim() == 1 {
        x.layer_norm([norm.dim], Some(scale1), Some(shift), norm.eps, true)
    } else {
        x.layer_norm([norm.dim], None::<&Tensor>, None::<&Tensor>, norm.eps, true) * scale1 + shift
    }
}

/// A block's cross-attention to the fixed conditions of one chunk.
#[derive(Debug)]
enum CrossCache {
    /// [b, 1, h]: the output itself (one condition token).
    Constant(Tensor),
    /// k/v [b, heads, m, hd].
    KeysValues(Tensor, Tensor),
}

/// Everything of one chunk's Euler integration that does not depend on the sample being integrated: the
/// timestep embedding and adaLN modulations of every step (the τ grid is the same for every chunk), each
/// block's cross-attention to the conditions, and the positional embedding in the compute dtype. Built by
/// [`DitHead::plan`]; [`DitHead::plan_step`] then runs one Euler step. The same arithmetic as
/// [`DitHead::velocity`] per step, computed once per chunk instead of once per step.
#[derive(Debug)]
pub struct SamplePlan {
    steps: usize,
    /// The compute dtype (the conditions').
    kind: Kind,
    /// [step][block] modulations, each [h] (or [b, 1, h] with `adaln_conditions`: they depend on the row).
    mods: Vec<Vec<[Tensor; 6]>>,
    /// [step]: the final layer's (shift, scale + 1), each [h] (or [b, 1, h]).
    final_mods: Vec<[Tensor; 2]>,
    /// [block]: the self-attention's q, k, v projections as one weight (and bias).
    qkv: Vec<(Tensor, Option<Tensor>)>,
    cross: Vec<CrossCache>,
    /// [1, tokens, h]
    positions: Tensor,
}

/// The DiT action head: predicts the rectified-flow velocity of a whole action chunk.
#[derive(Debug)]
pub struct DitHead {
    pub cfg: HeadConfig,
    x_embedder: Linear,
    t_embedder: TimestepEmbedder,
    z_embedder: Linear,
    /// state_dim -> hidden, when the head takes a state input.
    state_embedder: Option<Linear>,
    /// z_dim -> hidden, for the LM's image-position hidden states (`image_tokens`).
    image_embedder: Option<Linear>,
    /// How many image tokens the conditions hold (0 without `image_tokens`).
    image_slots: i64,
    c_embedder: Linear,
    /// [horizon / action_patch, hidden]
    positional_embedding: Tensor,
    /// [1 (+1 with a state input) (+ image tokens) + max condition tokens, hidden]: position/type of each
    /// condition token (z first, then the state, then the image tokens, then O^c).
    cond_embedding: Tensor,
    blocks: Vec<DitBlock>,
    final_norm: LayerNorm,
    final_ada_ln: Linear,
    final_linear: Linear,
}

impl DitHead {
    /// `z_dim`: width of the VLM's cognition feature; `c_dim`: width of one condition token (32);
    /// `image_tokens`: how many image positions the VLM's LM has (used with `cfg.image_tokens` only).
    pub fn new(vs: Path, cfg: &HeadConfig, z_dim: i64, c_dim: i64, max_cond_tokens: i64, image_tokens: i64) -> Self {
        let h = cfg.hidden_size;
        let init = Init::Randn { mean: 0.0, stdev: 0.02 };
        let image_slots = if cfg.image_tokens { image_tokens } else { 0 };
        Self {
            cfg: cfg.clone(),
            x_embedder: Linear::new(&vs / "x_embedder", cfg.action_dim * cfg.action_patch, h, true),
            t_embedder: TimestepEmbedder::new(&vs / "t_embedder", h),
            z_embedder: Linear::new(&vs / "z_embedder", z_dim, h, true),
            state_embedder: cfg.state_dim.map(|d| Linear::new(&vs / "state_embedder", d, h, true)),
            image_embedder: cfg.image_tokens.then(|| Linear::new(&vs / "image_embedder", z_dim, h, true)),
            image_slots,
            c_embedder: Linear::new(&vs / "c_embedder", c_dim, h, true),
            positional_embedding: vs.var("positional_embedding", &[Self::tokens(cfg), h], init),
            cond_embedding: vs.var(
                "cond_embedding",
                &[Self::fixed_tokens(cfg, image_slots) + max_cond_tokens, h],
                init,
            ),
            blocks: (0..cfg.depth)
                .map(|i| DitBlock::new(&vs / "blocks" / i, h, cfg.num_heads, cfg.mlp_ratio))
                .collect(),
            final_norm: LayerNorm::no_affine(h, 1e-6, vs.device()),
            final_ada_ln: Linear::zeros(&vs / "final_layer" / "adaLN_modulation" / "1", h, 2 * h, true),
            final_linear: Linear::zeros(&vs / "final_layer" / "linear", h, cfg.action_dim * cfg.action_patch, true),
        }
    }

    /// Analytic parameter count (checked against the allocated count in tests).
    pub fn num_params(cfg: &HeadConfig, z_dim: i64, c_dim: i64, max_cond_tokens: i64, image_tokens: i64) -> u64 {
        let h = cfg.hidden_size;
        let step = cfg.action_dim * cfg.action_patch;
        let image_slots = if cfg.image_tokens { image_tokens } else { 0 };
        Linear::num_params(step, h, true)
            + TimestepEmbedder::num_params(h)
            + Linear::num_params(z_dim, h, true)
            + cfg.state_dim.map_or(0, |d| Linear::num_params(d, h, true))
            + if cfg.image_tokens { Linear::num_params(z_dim, h, true) } else { 0 }
            + Linear::num_params(c_dim, h, true)
            + (Self::tokens(cfg) * h + (Self::fixed_tokens(cfg, image_slots) + max_cond_tokens) * h) as u64
            + cfg.depth as u64 * DitBlock::num_params(h, cfg.mlp_ratio)
            + Linear::num_params(h, 2 * h, true)
            + Linear::num_params(h, step, true)
    }

    /// Action tokens of the DiT: one per `action_patch` steps of the chunk.
    fn tokens(cfg: &HeadConfig) -> i64 {
        cfg.horizon / cfg.action_patch.max(1)
    }

    /// Condition slots before O^c: z, the state token and the image tokens (the embedding table keeps a slot
    /// for z even when `condition_on_z` is off, so the oracle's checkpoint has the same names and shapes).
    fn fixed_tokens(cfg: &HeadConfig, image_slots: i64) -> i64 {
        1 + cfg.state_dim.is_some() as i64 + image_slots
    }

    /// Embeds the condition tokens. z [b, z_dim], image [b, p, z_dim] (the LM's image positions; used by a head
    /// with `image_tokens`, which requires it), state [b, state_dim] (a head with `state_dim`), oc [b, n, c_dim]
    /// (stage I) -> [b, m, hidden]: [z][state][image…][O^c…], z left out when `condition_on_z` is off.
    pub fn embed_conditions(
        &self,
        z: &Tensor,
        image: Option<&Tensor>,
        state: Option<&Tensor>,
        oc: Option<&Tensor>,
    ) -> Tensor {
        let table = self.cond_embedding.unsqueeze(0);
        let mut parts = Vec::with_capacity(4);
        if self.cfg.condition_on_z {
            let t = self.z_embedder.forward(z).unsqueeze(1);
            parts.push(&t + table.narrow(1, 0, 1).to_kind(t.kind()));
        }
        if let (Some(emb), Some(s)) = (&self.state_embedder, state) {
            let t = emb.forward(&s.to_kind(emb.weight.kind())).unsqueeze(1);
            parts.push(&t + table.narrow(1, 1, 1).to_kind(t.kind()));
        }
        if let Some(emb) = &self.image_embedder {
            let image = image.expect("a head with image_tokens embeds the VLM's image positions: pass them");
            assert_eq!(image.size()[1], self.image_slots, "image tokens: the head was built for {}", self.image_slots);
            let start = Self::fixed_tokens(&self.cfg, 0);
            let t = emb.forward(image);
            parts.push(&t + table.narrow(1, start, self.image_slots).to_kind(t.kind()));
        }
        if let Some(oc) = oc {
            let n = oc.size()[1];
            let start = Self::fixed_tokens(&self.cfg, self.image_slots);
            let t = self.c_embedder.forward(oc);
            parts.push(&t + table.narrow(1, start, n).to_kind(t.kind()));
        }
        Tensor::cat(&parts, 1)
    }

    /// With `adaln_conditions`, what the adaLN of every block sees beside τ: the sum of the embedded global
    /// condition tokens (z and the state, the leading slots of cond [b, m, hidden]) -> [b, hidden].
    fn global_conditions(&self, cond: &Tensor) -> Option<Tensor> {
        let k = self.cfg.condition_on_z as i64 + self.cfg.state_dim.is_some() as i64;
        (self.cfg.adaln_conditions && k > 0).then(|| cond.narrow(1, 0, k).sum_dim_intlist(1, false, cond.kind()))
    }

    /// Velocity prediction. x_tau [b, horizon, action_dim], tau [b], cond [b, m, hidden] -> [b, horizon, action_dim]
    pub fn velocity(&self, x_tau: &Tensor, tau: &Tensor, cond: &Tensor) -> Tensor {
        let mut t = self.t_embedder.forward(tau).to_kind(x_tau.kind());
        if let Some(y) = self.global_conditions(cond) {
            t = t + y.to_kind(x_tau.kind());
        }
        let (b, n, d) = x_tau.size3().expect("x_tau [b, horizon, action_dim]");
        let p = self.cfg.action_patch.max(1);
        // [b, horizon, d] -> [b, horizon / p, p·d]: p consecutive steps per token.
        let patches = x_tau.reshape([b, n / p, p * d]);
        let mut x = self.x_embedder.forward(&patches) + self.positional_embedding.unsqueeze(0).to_kind(x_tau.kind());
        for b in &self.blocks {
            x = b.forward(&x, cond, &t);
        }
        let m = self.final_ada_ln.forward(&t.silu()).chunk(2, -1);
        self.final_linear.forward(&modulate(&self.final_norm.forward(&x), &m[0], &m[1])).reshape([b, n, d])
    }

    /// Rectified-flow loss. actions [b, horizon, action_dim] (normalised), cond [b, m, hidden],
    /// weight [b, horizon] (1 = supervised step: inside the episode and the sample has actions).
    /// Returns the mean squared velocity error over supervised entries (0 when none are).
    /// With `train_repeats` r > 1 every row is noised at r independent (τ, ε) draws (the batch is tiled r times).
    pub fn flow_loss(&self, actions: &Tensor, cond: &Tensor, weight: &Tensor) -> Tensor {
        let r = self.cfg.train_repeats.max(1);
        let (actions, cond, weight) = if r > 1 {
            (actions.repeat([r, 1, 1]), cond.repeat([r, 1, 1]), weight.repeat([r, 1]))
        } else {
            (actions.shallow_clone(), cond.shallow_clone(), weight.shallow_clone())
        };
        let (actions, cond, weight) = (&actions, &cond, &weight);
        let b = actions.size()[0];
        let tau = self.sample_tau(b, actions.device());
        let noise = actions.randn_like();
        let t3 = tau.view([b, 1, 1]);
        let x_tau = &t3 * actions + (1.0 - &t3) * &noise;
        let target = actions - &noise;
        let v = self.velocity(&x_tau, &tau, cond).to_kind(Kind::Float);
        let err = (v - target).pow_tensor_scalar(2).mean_dim(-1, false, Kind::Float);
        let w = weight.to_kind(Kind::Float);
        (err * &w).sum(Kind::Float) / w.sum(Kind::Float).clamp_min(1.0)
    }

    /// τ ~ the configured training distribution, [b].
    fn sample_tau(&self, b: i64, device: wog_nn::Device) -> Tensor {
        match self.cfg.tau_sampling {
            crate::config::TauSampling::Uniform => Tensor::rand([b], (Kind::Float, device)),
            crate::config::TauSampling::LogitNormal => Tensor::randn([b], (Kind::Float, device)).sigmoid(),
        }
    }

    /// Euler sampler from noise (τ = 0) to actions (τ = 1), the initial noise drawn from libtorch's global RNG.
    /// cond [b, m, hidden] -> [b, horizon, action_dim]. For answers that do not depend on the rest of the batch,
    /// use [`DitHead::sample_from`] with per-row noise.
    pub fn sample(&self, cond: &Tensor, steps: usize) -> Tensor {
        let b = cond.size()[0];
        let noise = Tensor::randn([b, self.cfg.horizon, self.cfg.action_dim], (Kind::Float, cond.device()));
        self.sample_from(cond, &noise, steps)
    }

    /// Euler sampler from the given initial noise (τ = 0) to actions (τ = 1); deterministic: row i of the result
    /// depends only on row i of `cond` and of `noise`. cond [b, m, hidden], noise [b, horizon, action_dim] (any
    /// float kind, moved to cond's device) -> [b, horizon, action_dim] f32.
    ///
    /// Integrates with a [`SamplePlan`]: the velocity of [`DitHead::velocity`] at τ = i / steps, with what does
    /// not depend on x computed once.
    pub fn sample_from(&self, cond: &Tensor, noise: &Tensor, steps: usize) -> Tensor {
        let plan = self.plan(cond, steps);
        let mut x = noise.to_device(cond.device()).to_kind(Kind::Float);
        for i in 0..plan.steps {
            x = self.plan_step(&plan, &x, i);
        }
        x
    }

    /// The chunk-constant part of [`DitHead::sample_from`] for conditions cond [b, m, hidden] and `steps`
    /// Euler steps (at least 1).
    pub fn plan(&self, cond: &Tensor, steps: usize) -> SamplePlan {
        let steps = steps.max(1);
        let kind = cond.kind();
        let dt = 1.0 / steps as f64;
        let taus: Vec<f32> = (0..steps).map(|i| (i as f64 * dt) as f32).collect();
        let mut t = self.t_embedder.forward(&Tensor::from_slice(&taus).to_device(cond.device())).to_kind(kind);
        if let Some(y) = self.global_conditions(cond) {
            // [steps, 1, h] + [1, b, h]: every row's modulations of every step.
            t = t.unsqueeze(1) + y.unsqueeze(0);
        }
        let per_block: Vec<Vec<[Tensor; 6]>> = self.blocks.iter().map(|b| b.step_modulations(&t)).collect();
        let mods = (0..steps)
            .map(|i| per_block.iter().map(|b| std::array::from_fn(|j| b[i][j].shallow_clone())).collect())
            .collect();
        let fm = self.final_ada_ln.forward(&t.silu()).chunk(2, -1);
        let final_mods = step_rows(&fm, steps as i64, |m| [m(0), m(1) + 1.0]);
        SamplePlan {
            steps,
            kind,
            mods,
            final_mods,
            qkv: self
                .blocks
                .iter()
                .map(|b| {
                    let (w, bias) = b.attn.fused_qkv();
                    (w.to_kind(kind), bias.map(|t| t.to_kind(kind)))
                })
                .collect(),
            cross: self.blocks.iter().map(|b| b.cross_cache(cond)).collect(),
            positions: self.positional_embedding.unsqueeze(0).to_kind(kind),
        }
    }

    /// Euler step `i` of a plan: x [b, horizon, action_dim] f32 at τ = i / steps -> x at τ = (i + 1) / steps.
    pub fn plan_step(&self, plan: &SamplePlan, x: &Tensor, i: usize) -> Tensor {
        let (b, n, d) = x.size3().expect("x [b, horizon, action_dim]");
        let p = self.cfg.action_patch.max(1);
        let patches = x.to_kind(plan.kind).reshape([b, n / p, p * d]);
        let mut h = self.x_embedder.forward(&patches) + &plan.positions;
        for (k, block) in self.blocks.iter().enumerate() {
            h = block.forward_planned(&h, &plan.mods[i][k], &plan.qkv[k], &plan.cross[k]);
        }
        let [shift, scale] = &plan.final_mods[i];
        let normed = norm_modulated(&h, &self.final_norm, shift, scale);
        let v = self.final_linear.forward(&normed).reshape([b, n, d]);
        x + v.to_kind(Kind::Float) * (1.0 / plan.steps as f64)
    }
}
