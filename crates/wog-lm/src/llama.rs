//! Llama-family causal LM (Llama, SmolLM2, Qwen2): RMSNorm, RoPE (HF rotate_half), grouped-query
//! attention, SwiGLU. Parameter names are HF's: `model.embed_tokens`, `model.layers.N.{input_layernorm,
//! self_attn.{q,k,v,o}_proj, post_attention_layernorm, mlp.{gate,up,down}_proj}`, `model.norm`, `lm_head`.

use crate::config::{LlamaConfig, RopeScaling};
use crate::error::{input_err, Result};
use wog_nn::attention::{Attention, AttnConfig, AttnNames, Rope};
use wog_nn::layers::{Embedding, Linear, RmsNorm};
use wog_nn::{Device, Kind, Path, Tensor};

/// Rotary inverse frequencies as transformers computes them (f32), with the configured scaling.
#[derive(Debug)]
pub struct LmRope {
    /// [head_dim / 2]
    inv_freq: Tensor,
}

impl LmRope {
    pub fn new(cfg: &LlamaConfig, device: Device) -> Self {
        let d = cfg.head_dim;
        let base = cfg.rope_theta as f32;
        let mut inv: Vec<f32> = (0..d).step_by(2).map(|i| 1.0 / base.powf(i as f32 / d as f32)).collect();
        match &cfg.rope_scaling {
            RopeScaling::Default => {}
            RopeScaling::Linear { factor } => inv.iter_mut().for_each(|f| *f /= *factor as f32),
            RopeScaling::Llama3 { factor, low_freq_factor, high_freq_factor, original_max_position_embeddings } => {
                let (factor, lo, hi, old) = (
                    *factor as f32,
                    *low_freq_factor as f32,
                    *high_freq_factor as f32,
                    *original_max_position_embeddings as f32,
                );
                let (lo_wl, hi_wl) = (old / lo, old / hi);
                for f in inv.iter_mut() {
                    let wl = 2.0 * std::f32::consts::PI / *f;
                    let scaled = if wl > lo_wl { *f / factor } else { *f };
                    let medium = !(wl < hi_wl) && !(wl > lo_wl);
                    *f = if medium {
                        let s = (old / wl - lo) / (hi - lo);
                        (1.0 - s) * scaled / factor + s * scaled
                    } else {
                        scaled
                    };
                }
            }
        }
        Self { inv_freq: Tensor::from_slice(&inv).to_device(device) }
    }

    /// `positions`: [b, n] (i64) -> (cos, sin) each [b, 1, n, head_dim], f32.
    pub fn tables(&self, positions: &Tensor) -> (Tensor, Tensor) {
        let freqs = positions.to_kind(Kind::Float).unsqueeze(-1) * self.inv_freq.to_device(positions.device());
        let emb = Tensor::cat(&[&freqs, &freqs], -1).unsqueeze(1);
        (emb.cos(), emb.sin())
    }
}

/// One decoder layer: pre-norm attention and pre-norm SwiGLU MLP, both residual.
#[derive(Debug)]
pub struct DecoderLayer {
    pub input_layernorm: RmsNorm,
    pub self_attn: Attention,
    pub post_attention_layernorm: RmsNorm,
    pub gate_proj: Linear,
    pub up_proj: Linear,
    pub down_proj: Linear,
}

impl DecoderLayer {
    pub fn new(vs: Path, cfg: &LlamaConfig) -> Self {
        let h = cfg.hidden_size;
        let attn_cfg = AttnConfig {
            dim: h,
            kv_dim: h,
            num_heads: cfg.num_attention_heads,
            num_kv_heads: cfg.num_key_value_heads,
            head_dim: cfg.head_dim,
            qkv_bias: cfg.qkv_bias(),
            out_bias: cfg.o_bias(),
        };
        let mlp = &vs / "mlp";
        Self {
            input_layernorm: RmsNorm::new(&vs / "input_layernorm", h, cfg.rms_norm_eps),
            self_attn: Attention::new(&vs / "self_attn", attn_cfg, AttnNames::LLAMA),
            post_attention_layernorm: RmsNorm::new(&vs / "post_attention_layernorm", h, cfg.rms_norm_eps),
            gate_proj: Linear::new(&mlp / "gate_proj", h, cfg.intermediate_size, cfg.mlp_bias),
            up_proj: Linear::new(&mlp / "up_proj", h, cfg.intermediate_size, cfg.mlp_bias),
            down_proj: Linear::new(&mlp / "down_proj", cfg.intermediate_size, h, cfg.mlp_bias),
        }
    }

    /// `x`: [b, n, h]; `cos`/`sin`: [b, 1, n, head_dim]; `mask`: bool [b, 1, n, past + n] or None for plain causal.
    /// `cache`: this layer's keys/values so far, [b, kv_heads, past, head_dim] each, extended in place.
    fn forward(
        &self,
        x: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
        mask: Option<&Tensor>,
        cache: Option<&mut Option<(Tensor, Tensor)>>,
    ) -> Tensor {
        let h = self.input_layernorm.forward(x);
        let (q, k, v) = self.self_attn.project(&h, &h);
        let q = Rope::apply(&q, cos, sin);
        let k = Rope::apply(&k, cos, sin);
        let (k, v) = match cache {
            Some(slot) => {
                let (k, v) = match slot.take() {
                    Some((pk, pv)) => (Tensor::cat(&[pk, k], 2), Tensor::cat(&[pv, v], 2)),
                    None => (k, v),
                };
                *slot = Some((k.shallow_clone(), v.shallow_clone()));
                (k, v)
            }
            None => (k, v),
        };
        let x = x + self.self_attn.attend(&q, &k, &v, mask, true);
        let h = self.post_attention_layernorm.forward(&x);
        let y = self.down_proj.forward(&(self.gate_proj.forward(&h).silu() * self.up_proj.forward(&h)));
        x + y
    }
}

/// What the decoder returns, as HF's `output_hidden_states=True`.
#[derive(Debug)]
pub struct LmOutput {
    /// [batch, seq, hidden], after the final norm.
    pub last_hidden_state: Tensor,
    /// num_layers + 1 tensors [batch, seq, hidden]: the input embeddings, the outputs of layers 0..L-2,
    /// and the final normed state (= `last_hidden_state`).
    pub hidden_states: Vec<Tensor>,
}

/// Keys and values of every layer for incremental decoding, and the attention mask seen so far.
#[derive(Debug, Default)]
pub struct KvCache {
    layers: Vec<Option<(Tensor, Tensor)>>,
    /// [batch, past] i64, 1 = real token.
    mask: Option<Tensor>,
}

impl KvCache {
    /// Number of positions already cached.
    pub fn len(&self) -> i64 {
        self.mask.as_ref().map(|m| m.size()[1]).unwrap_or(0)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The `model.*` part of a Llama-family causal LM.
#[derive(Debug)]
pub struct LlamaModel {
    pub embed_tokens: Embedding,
    pub layers: Vec<DecoderLayer>,
    pub norm: RmsNorm,
    pub rope: LmRope,
    pub cfg: LlamaConfig,
}

impl LlamaModel {
    /// `vs` is already at `model` (e.g. `root / "model"` or `root / "language_model" / "model"`).
    pub fn new(vs: Path, cfg: &LlamaConfig) -> Self {
        let layers_vs = &vs / "layers";
        Self {
            embed_tokens: Embedding::new(&vs / "embed_tokens", cfg.vocab_size, cfg.hidden_size),
            layers: (0..cfg.num_hidden_layers).map(|i| DecoderLayer::new(&layers_vs / i, cfg)).collect(),
            norm: RmsNorm::new(&vs / "norm", cfg.hidden_size, cfg.rms_norm_eps),
            rope: LmRope::new(cfg, vs.device()),
            cfg: cfg.clone(),
        }
    }

    /// ids [batch, seq] (i64) -> [batch, seq, hidden]
    pub fn embed(&self, ids: &Tensor) -> Tensor {
        self.embed_tokens.forward(ids)
    }

    /// Checks ids before [`Self::embed`]: 2-D integer, every id in [0, vocab).
    pub fn try_embed(&self, ids: &Tensor) -> Result<Tensor> {
        if ids.dim() != 2 || !matches!(ids.kind(), Kind::Int64 | Kind::Int) {
            return Err(input_err(
                "token ids",
                format!("got {:?} {:?}, expected [batch, seq] i64", ids.size(), ids.kind()),
            ));
        }
        if ids.numel() > 0 {
            let (lo, hi) = (ids.min().int64_value(&[]), ids.max().int64_value(&[]));
            if lo < 0 || hi >= self.cfg.vocab_size {
                return Err(input_err(
                    "token ids",
                    format!("ids in [{lo}, {hi}], expected [0, {})", self.cfg.vocab_size),
                ));
            }
        }
        Ok(self.embed(&ids.to_kind(Kind::Int64)))
    }

    /// embeds [batch, seq, hidden]; attention_mask [batch, seq] (1 = real token, 0 = left padding) or None.
    /// Position ids come from the mask (cumsum − 1, padding at 1, as HF `generate`). Causal.
    /// Panics on inconsistent shapes; see [`Self::try_forward_embeds`] for checked input.
    pub fn forward_embeds(&self, embeds: &Tensor, attention_mask: Option<&Tensor>) -> LmOutput {
        self.try_forward_embeds(embeds, attention_mask).unwrap_or_else(|e| panic!("{e}"))
    }

    /// [`Self::forward_embeds`] with its input checked: an error names the input and the expected shape.
    pub fn try_forward_embeds(&self, embeds: &Tensor, attention_mask: Option<&Tensor>) -> Result<LmOutput> {
        self.forward_cached(embeds, attention_mask, None)
    }

    /// Forward over new positions `embeds` [batch, n, hidden] with their mask [batch, n], continuing `cache`
    /// (which then holds them too) when given. Returns hidden states of the new positions only.
    pub fn forward_cached(
        &self,
        embeds: &Tensor,
        attention_mask: Option<&Tensor>,
        mut cache: Option<&mut KvCache>,
    ) -> Result<LmOutput> {
        let size = embeds.size();
        if size.len() != 3 || size[2] != self.cfg.hidden_size {
            return Err(input_err("embeds", format!("got {size:?}, expected [batch, seq, {}]", self.cfg.hidden_size)));
        }
        let (b, n) = (size[0], size[1]);
        let dev = embeds.device();
        if let Some(m) = attention_mask {
            if m.size() != [b, n] {
                return Err(input_err("attention_mask", format!("got {:?}, expected [{b}, {n}]", m.size())));
            }
        }
        let past = cache.as_ref().map(|c| c.len()).unwrap_or(0);
        if let Some(c) = cache.as_ref() {
            if let Some(m) = &c.mask {
                if m.size()[0] != b {
                    return Err(input_err("embeds", format!("batch {b} differs from the cache's {}", m.size()[0])));
                }
            }
        }
        let new_mask = match attention_mask {
            Some(m) => m.to_device(dev).ne(0).to_kind(Kind::Int64),
            None => Tensor::ones([b, n], (Kind::Int64, dev)),
        };
        let total = match cache.as_ref().and_then(|c| c.mask.as_ref()) {
            Some(pm) => Tensor::cat(&[pm, &new_mask], 1),
            None => new_mask.shallow_clone(),
        };
        let m = past + n;
        let padded = attention_mask.is_some() || past > 0;
        let positions = if padded {
            let pos = total.cumsum(1, Kind::Int64) - 1;
            pos.masked_fill(&total.eq(0), 1).narrow(1, past, n)
        } else {
            Tensor::arange(n, (Kind::Int64, dev)).unsqueeze(0).expand([b, n], false)
        };
        // Explicit boolean mask [b, 1, n, m] whenever there is padding or a cache; plain causal otherwise.
        let mask = padded.then(|| {
            let qi = (Tensor::arange(n, (Kind::Int64, dev)) + past).unsqueeze(1);
            let kj = Tensor::arange(m, (Kind::Int64, dev)).unsqueeze(0);
            let causal = kj.le_tensor(&qi); // [n, m]
            let real = total.ne(0).unsqueeze(1).unsqueeze(1); // [b, 1, 1, m]
                                                              // A padding query sees itself, so no softmax row is empty (its output is never used).
            causal.logical_and(&real).logical_or(&kj.eq_tensor(&qi))
        });
        let (cos, sin) = self.rope.tables(&positions);
        if let Some(c) = cache.as_deref_mut() {
            if c.layers.len() != self.layers.len() {
                c.layers = (0..self.layers.len()).map(|_| None).collect();
            }
            c.mask = Some(total.shallow_clone());
        }
        let mut hidden_states = Vec::with_capacity(self.layers.len() + 1);
        let mut x = embeds.shallow_clone();
        for (i, layer) in self.layers.iter().enumerate() {
            hidden_states.push(x.shallow_clone());
            let slot = cache.as_deref_mut().map(|c| &mut c.layers[i]);
            x = layer.forward(&x, &cos, &sin, mask.as_ref(), slot);
        }
        let last = self.norm.forward(&x);
        hidden_states.push(last.shallow_clone());
        Ok(LmOutput { last_hidden_state: last, hidden_states })
    }
}

/// A Llama-family causal LM: [`LlamaModel`] + `lm_head` (tied to the embeddings or not).
#[derive(Debug)]
pub struct LlamaForCausalLM {
    pub model: LlamaModel,
    /// `None` when `tie_word_embeddings`: logits use `model.embed_tokens.weight`.
    pub lm_head: Option<Linear>,
}

impl LlamaForCausalLM {
    /// `vs` is the checkpoint root (holding `model.*` and `lm_head`).
    pub fn new(vs: Path, cfg: &LlamaConfig) -> Self {
        let model = LlamaModel::new(&vs / "model", cfg);
        let lm_head =
            (!cfg.tie_word_embeddings).then(|| Linear::new(&vs / "lm_head", cfg.hidden_size, cfg.vocab_size, false));
        Self { model, lm_head }
    }

    pub fn config(&self) -> &LlamaConfig {
        &self.model.cfg
    }

    /// hidden [batch, seq, hidden] -> logits [batch, seq, vocab]
    pub fn logits(&self, hidden: &Tensor) -> Tensor {
        match &self.lm_head {
            Some(l) => l.forward(hidden),
            None => hidden.linear::<Tensor>(&self.model.embed_tokens.weight, None),
        }
    }

    /// ids [batch, seq], mask [batch, seq] or None -> (hidden states, logits [batch, seq, vocab]).
    pub fn forward(&self, ids: &Tensor, attention_mask: Option<&Tensor>) -> Result<(LmOutput, Tensor)> {
        let embeds = self.model.try_embed(ids)?;
        let out = self.model.try_forward_embeds(&embeds, attention_mask)?;
        let logits = self.logits(&out.last_hidden_state);
        Ok((out, logits))
    }

    /// Greedy decoding with a KV cache. `ids` [batch, seq] (left-padded where `attention_mask` says so).
    /// Returns each row's new tokens, up to `max_new_tokens`, ending with the first token of `eos` if hit.
    pub fn generate_greedy(
        &self,
        ids: &Tensor,
        attention_mask: Option<&Tensor>,
        max_new_tokens: usize,
        eos: &[i64],
    ) -> Result<Vec<Vec<i64>>> {
        let _guard = wog_nn::no_grad_guard();
        let b = ids.size().first().copied().unwrap_or(0);
        let mut cache = KvCache::default();
        let mut out: Vec<Vec<i64>> = vec![vec![]; b as usize];
        let mut done = vec![false; b as usize];
        let mut embeds = self.model.try_embed(ids)?;
        let mut mask = attention_mask.map(|m| m.shallow_clone());
        for _ in 0..max_new_tokens {
            let h = self.model.forward_cached(&embeds, mask.as_ref(), Some(&mut cache))?;
            let n = h.last_hidden_state.size()[1];
            let logits = self.logits(&h.last_hidden_state.narrow(1, n - 1, 1)).squeeze_dim(1);
            let next: Vec<i64> = Vec::<i64>::try_from(logits.argmax(-1, false).to_device(Device::Cpu))
                .map_err(|e| input_err("logits", e.to_string()))?;
            for (i, &t) in next.iter().enumerate() {
                if !done[i] {
                    out[i].push(t);
                    done[i] = eos.contains(&t);
                }
            }
            if done.iter().all(|&d| d) {
                break;
            }
            let next_ids = Tensor::from_slice(&next).to_device(ids.device()).unsqueeze(1);
            embeds = self.model.embed(&next_ids);
            mask = Some(Tensor::ones([b, 1], (Kind::Int64, ids.device())));
        }
        Ok(out)
    }
}
