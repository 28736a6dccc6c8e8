//! The DiT's Euler integration on plain f32 buffers, for acting on the CPU.
//!
//! At batch 1 the head integrates 4 tokens of width 128: each libtorch op of [`DitHead::plan_step`] costs ~5 µs
//! of dispatch and allocation for far less arithmetic, and a step is ~90 of them (0.7 ms; BENCHMARKS.md, issue
//! 14). [`NativeHead`] is a copy of a trained head's weights that runs the same arithmetic as the planned
//! sampler with [`wog_nn::cpu`]'s kernels: the τ grid's embedding and (without `adaln_conditions`) every step's
//! adaLN modulations computed once, when the copy is made; per chunk only the conditions' cross-attention.
//! It is a snapshot: a head whose weights change afterwards needs a new one.

use super::DitHead;
use wog_nn::cpu::{self, DenseLinear};
use wog_nn::{Device, Kind, Result, Tensor};

#[derive(Debug)]
struct Block {
    /// h -> 3h: the self-attention's q, k, v.
    qkv: DenseLinear,
    o: DenseLinear,
    /// The cross-attention's projections and its LayerNorm's affine (norm2).
    cross_q: DenseLinear,
    cross_k: DenseLinear,
    cross_v: DenseLinear,
    cross_o: DenseLinear,
    norm2_w: Vec<f32>,
    norm2_b: Vec<f32>,
    fc1: DenseLinear,
    fc2: DenseLinear,
    /// h -> 6h: (shift1, scale1, gate1, shift2, scale2, gate2) from silu(t).
    ada: DenseLinear,
}

/// A trained [`DitHead`]'s sampler at a fixed number of Euler steps, on f32 buffers (CPU).
#[derive(Debug)]
pub struct NativeHead {
    h: usize,
    heads: usize,
    tokens: usize,
    /// action_patch · action_dim: the width of one action token before the embedder.
    patch: usize,
    steps: usize,
    /// The LayerNorms' ε: [0] the affine-free ones (norm1, norm3, the final norm; built with one ε), [1] norm2's.
    eps: [f32; 2],
    x_embedder: DenseLinear,
    /// [tokens, h]
    positions: Vec<f32>,
    blocks: Vec<Block>,
    final_ada: DenseLinear,
    final_linear: DenseLinear,
    /// [steps, h]: the timestep embedding of τ = i / steps.
    t: Vec<f32>,
    /// How many leading condition tokens are summed into the adaLN input (`adaln_conditions`; 0 = none).
    global: usize,
    /// Without global conditions: every step's modulations, laid out as [`NativeHead::modulations`] returns.
    shared: Option<Vec<f32>>,
}

/// The conditions' part of one chunk's integration, per block.
enum Cross {
    /// One condition token: the cross-attention's output, whatever the queries. [b, h]
    Constant(Vec<f32>),
    /// Keys and values [b, m, h] of the m condition tokens.
    KeysValues(Vec<f32>, Vec<f32>),
}

impl NativeHead {
    /// A copy of `head`'s weights for sampling with `steps` Euler steps.
    pub fn new(head: &DitHead, steps: usize) -> Result<Self> {
        let _guard = wog_nn::no_grad_guard();
        let cfg = &head.cfg;
        let steps = steps.max(1);
        let h = cfg.hidden_size as usize;
        let hi = h as i64;
        let part = |w: &Tensor, b: &Option<Tensor>, i: i64| {
            DenseLinear::from_parts(&w.narrow(0, i * hi, hi), b.as_ref().map(|b| b.narrow(0, i * hi, hi)).as_ref())
        };
        let blocks = head
            .blocks
            .iter()
            .map(|b| {
                let (sw, sb) = b.attn.fused_qkv();
                let (cw, cb) = b.cross_attn.fused_qkv();
                Ok(Block {
                    qkv: DenseLinear::from_parts(&sw, sb.as_ref())?,
                    o: DenseLinear::from_linear(&b.attn.o)?,
                    cross_q: part(&cw, &cb, 0)?,
                    cross_k: part(&cw, &cb, 1)?,
                    cross_v: part(&cw, &cb, 2)?,
                    cross_o: DenseLinear::from_linear(&b.cross_attn.o)?,
                    norm2_w: cpu::to_vec(&b.norm2.weight)?,
                    norm2_b: match &b.norm2.bias {
                        Some(t) => cpu::to_vec(t)?,
                        None => vec![0.0; h],
                    },
                    fc1: DenseLinear::from_linear(&b.mlp.fc1)?,
                    fc2: DenseLinear::from_linear(&b.mlp.fc2)?,
                    ada: DenseLinear::from_linear(&b.ada_ln)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let dt = 1.0 / steps as f64;
        let taus: Vec<f32> = (0..steps).map(|i| (i as f64 * dt) as f32).collect();
        let t = head.t_embedder.forward(&Tensor::from_slice(&taus).to_device(head.positional_embedding.device()));
        let global =
            if cfg.adaln_conditions { cfg.condition_on_z as usize + cfg.state_dim.is_some() as usize } else { 0 };
        let mut native = Self {
            h,
            heads: cfg.num_heads as usize,
            tokens: DitHead::tokens(cfg) as usize,
            patch: (cfg.action_dim * cfg.action_patch.max(1)) as usize,
            steps,
            eps: [head.final_norm.eps as f32, head.blocks.first().map_or(1e-6, |b| b.norm2.eps as f32)],
            x_embedder: DenseLinear::from_linear(&head.x_embedder)?,
            positions: cpu::to_vec(&head.positional_embedding)?,
            blocks,
            final_ada: DenseLinear::from_linear(&head.final_ada_ln)?,
            final_linear: DenseLinear::from_linear(&head.final_linear)?,
            t: cpu::to_vec(&t)?,
            global,
            shared: None,
        };
        if global == 0 {
            native.shared = Some(native.modulations(None, 1));
        }
        Ok(native)
    }

    /// Whether this copy can integrate for conditions `cond`: on the CPU, in f32 (not under autocast).
    pub fn applies(&self, cond: &Tensor) -> bool {
        cond.device() == Device::Cpu && cond.kind() == Kind::Float && cond.size().get(2) == Some(&(self.h as i64))
    }

    /// Width of one (step, row) entry of the modulations: every block's six [h] vectors, then the final two.
    fn mod_width(&self) -> usize {
        (6 * self.blocks.len() + 2) * self.h
    }

    /// Every step's adaLN modulations: [steps, rows, blocks · 6h + 2h], scales as scale + 1. `y` [rows, h]: the
    /// summed global condition tokens each row adds to τ's embedding (None: rows = 1, τ alone).
    fn modulations(&self, y: Option<&[f32]>, rows: usize) -> Vec<f32> {
        let (h, w) = (self.h, self.mod_width());
        let mut out = vec![0.0; self.steps * rows * w];
        let mut u = vec![0.0; rows * h];
        for s in 0..self.steps {
            let ts = &self.t[s * h..(s + 1) * h];
            for r in 0..rows {
                let ur = &mut u[r * h..(r + 1) * h];
                ur.copy_from_slice(ts);
                if let Some(y) = y {
                    ur.iter_mut().zip(&y[r * h..(r + 1) * h]).for_each(|(a, b)| *a += b);
                }
            }
            cpu::silu(&mut u);
            let mut parts: Vec<(Vec<f32>, usize)> = self.blocks.iter().map(|b| (b.ada.apply(&u), 6)).collect();
            parts.push((self.final_ada.apply(&u), 2));
            for r in 0..rows {
                let dst = &mut out[(s * rows + r) * w..(s * rows + r + 1) * w];
                let mut at = 0;
                for (m, n) in &parts {
                    let src = &m[r * n * h..(r + 1) * n * h];
                    dst[at..at + n * h].copy_from_slice(src);
                    // The scales: index 1 and 4 of a block's six, index 1 of the final two.
                    let scales: &[usize] = if *n == 6 { &[1, 4] } else { &[1] };
                    for &j in scales {
                        dst[at + j * h..at + (j + 1) * h].iter_mut().for_each(|v| *v += 1.0);
                    }
                    at += n * h;
                }
            }
        }
        out
    }

    /// The Euler integration from `noise` [b, horizon, action_dim] under conditions `cond` [b, m, h] (f32, CPU;
    /// see [`NativeHead::applies`]) -> [b, horizon, action_dim] f32: the chunks of [`DitHead::sample_from`].
    pub fn sample(&self, cond: &Tensor, noise: &Tensor) -> Result<Tensor> {
        let size = noise.size();
        let (b, m) = (cond.size()[0] as usize, cond.size()[1] as usize);
        let (h, tok, heads) = (self.h, self.tokens, self.heads);
        let hd = h / heads;
        let condv = cpu::to_vec(cond)?;
        let per_row;
        let (mods, mod_rows) = match &self.shared {
            Some(s) => (s, 1),
            None => {
                let mut y = vec![0.0; b * h];
                for r in 0..b {
                    for j in 0..self.global {
                        let c = &condv[(r * m + j) * h..(r * m + j + 1) * h];
                        y[r * h..(r + 1) * h].iter_mut().zip(c).for_each(|(a, c)| *a += c);
                    }
                }
                per_row = self.modulations(Some(&y), b);
                (&per_row, b)
            }
        };
        let cross: Vec<Cross> = self
            .blocks
            .iter()
            .map(|blk| {
                let v = blk.cross_v.apply(&condv);
                if m == 1 {
                    Cross::Constant(blk.cross_o.apply(&v))
                } else {
                    Cross::KeysValues(blk.cross_k.apply(&condv), v)
                }
            })
            .collect();

        let mut x = cpu::to_vec(&noise.to_kind(Kind::Float))?;
        let rows = b * tok;
        assert_eq!(x.len(), rows * self.patch, "noise {size:?}: expected [{b}, {tok} x {} values]", self.patch);
        let w = self.mod_width();
        let mut hs = vec![0.0; rows * h];
        let mut y = vec![0.0; rows * h];
        let mut att = vec![0.0; rows * h];
        let mut a = vec![0.0; rows * h];
        let mut qkv = vec![0.0; rows * 3 * h];
        let mut mlp = vec![0.0; rows * self.blocks.first().map_or(0, |b| b.fc1.out_dim)];
        let mut v = vec![0.0; rows * self.patch];
        let dt = 1.0 / self.steps as f32;
        for s in 0..self.steps {
            // The modulation vector j (of block k; k = blocks for the final layer) for token row `ri`.
            let md = |ri: usize, k: usize, j: usize| {
                let r = if mod_rows == 1 { 0 } else { ri / tok };
                let at = (s * mod_rows + r) * w + k * 6 * h + j * h;
                &mods[at..at + h]
            };
            let modulate = |buf: &mut [f32], k: usize, shift: usize, scale: usize| {
                for (ri, row) in buf.chunks_exact_mut(h).enumerate() {
                    let (sh, sc) = (md(ri, k, shift), md(ri, k, scale));
                    for i in 0..h {
                        row[i] = row[i] * sc[i] + sh[i];
                    }
                }
            };
            let gated_add = |hs: &mut [f32], delta: &[f32], k: usize, gate: usize| {
                for (ri, (row, d)) in hs.chunks_exact_mut(h).zip(delta.chunks_exact(h)).enumerate() {
                    let g = md(ri, k, gate);
                    for i in 0..h {
                        row[i] += g[i] * d[i];
                    }
                }
            };
            self.x_embedder.forward(&x, &mut hs);
            for (ri, row) in hs.chunks_exact_mut(h).enumerate() {
                let p = &self.positions[(ri % tok) * h..(ri % tok + 1) * h];
                row.iter_mut().zip(p).for_each(|(a, p)| *a += p);
            }
            for (k, blk) in self.blocks.iter().enumerate() {
                y.copy_from_slice(&hs);
                cpu::layer_norm(&mut y, h, self.eps[0], None, None);
                modulate(&mut y, k, 0, 1);
                blk.qkv.forward(&y, &mut qkv);
                for r in 0..b {
                    let q = &qkv[r * tok * 3 * h..(r + 1) * tok * 3 * h];
                    let out = &mut att[r * tok * h..(r + 1) * tok * h];
                    cpu::attention(q, 3 * h, &q[h..], &q[2 * h..], 3 * h, tok, tok, heads, hd, out);
                }
                blk.o.forward(&att, &mut a);
                gated_add(&mut hs, &a, k, 2);
                match &cross[k] {
                    Cross::Constant(c) => {
                        for (ri, row) in hs.chunks_exact_mut(h).enumerate() {
                            let cr = &c[(ri / tok) * h..(ri / tok + 1) * h];
                            row.iter_mut().zip(cr).for_each(|(a, c)| *a += c);
                        }
                    }
                    Cross::KeysValues(ck, cv) => {
                        y.copy_from_slice(&hs);
                        cpu::layer_norm(&mut y, h, self.eps[1], Some(&blk.norm2_w), Some(&blk.norm2_b));
                        // The queries go into `a`, free until the output projection below overwrites it.
                        blk.cross_q.forward(&y, &mut a);
                        for r in 0..b {
                            let out = &mut att[r * tok * h..(r + 1) * tok * h];
                            let (kr, vr) = (&ck[r * m * h..(r + 1) * m * h], &cv[r * m * h..(r + 1) * m * h]);
                            cpu::attention(&a[r * tok * h..(r + 1) * tok * h], h, kr, vr, h, tok, m, heads, hd, out);
                        }
                        blk.cross_o.forward(&att, &mut a);
                        hs.iter_mut().zip(&a).for_each(|(x, a)| *x += a);
                    }
                }
                y.copy_from_slice(&hs);
                cpu::layer_norm(&mut y, h, self.eps[0], None, None);
                modulate(&mut y, k, 3, 4);
                blk.fc1.forward(&y, &mut mlp);
                cpu::gelu_tanh(&mut mlp);
                blk.fc2.forward(&mlp, &mut a);
                gated_add(&mut hs, &a, k, 5);
            }
            y.copy_from_slice(&hs);
            cpu::layer_norm(&mut y, h, self.eps[0], None, None);
            modulate(&mut y, self.blocks.len(), 0, 1);
            self.final_linear.forward(&y, &mut v);
            x.iter_mut().zip(&v).for_each(|(x, v)| *x += v * dt);
        }
        Ok(Tensor::from_slice(&x).view(size.as_slice()))
    }
}
