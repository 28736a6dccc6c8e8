//! ZeRO stage 1: the optimizer state is sharded, parameters and gradients stay replicated.
//!
//! The parameters are viewed as one flat vector of `N` elements, padded to `P = world · S`. Rank `r` owns
//! the contiguous slice `[r·S, (r+1)·S)`: it keeps the optimizer state for that slice only (so AdamW's two
//! moments cost `2·N/world` elements per rank instead of `2·N`). A step is:
//! 1. [`Zero1::reduce_grads`]: gradients averaged across ranks; this rank's slice of them returned;
//! 2. the optimizer updates this rank's parameter slice ([`Zero1::param_shard`]) with its own state;
//! 3. [`Zero1::all_gather_params`]: every rank's updated slice is gathered and written into the
//!    parameters, so all ranks again hold identical weights.
//!
//! [`ShardedAdamW`] is that loop for AdamW (torch's decoupled weight decay), for trainers that do not
//! bring their own sharded optimizer.
use std::ops::Range;

use crate::group::{ProcessGroup, Reduce};
use crate::{DistError, Result};
use wog_nn::{Kind, Tensor};

/// The flat layout of a parameter list and this rank's slice of it.
pub struct Zero1 {
    params: Vec<Tensor>,
    /// Start of each parameter in the flat vector.
    offsets: Vec<usize>,
    numel: usize,
    shard: usize,
    rank: usize,
    world: usize,
    /// [P] averaged gradients after reduce_grads.
    flat_grad: Tensor,
}

impl Zero1 {
    /// Plans the layout for `params` (all of one float dtype and device; frozen ones are skipped).
    pub fn new(pg: &ProcessGroup, params: &[Tensor]) -> Result<Self> {
        let params: Vec<Tensor> = params.iter().filter(|p| p.requires_grad()).map(|p| p.shallow_clone()).collect();
        let Some(first) = params.first() else {
            return Err(DistError::Config("ZeRO-1: no trainable parameters".into()));
        };
        let (kind, dev) = (first.kind(), first.device());
        if let Some((i, p)) = params.iter().enumerate().find(|(_, p)| p.kind() != kind || p.device() != dev) {
            return Err(DistError::Config(format!(
                "ZeRO-1: trainable parameter {i} is {:?} on {:?}, expected {kind:?} on {dev:?} like the first",
                p.kind(),
                p.device()
            )));
        }
        let mut offsets = Vec::with_capacity(params.len());
        let mut numel = 0;
        for p in &params {
            offsets.push(numel);
            numel += p.numel();
        }
        let world = pg.world_size();
        let shard = numel.div_ceil(world);
        let flat_grad = Tensor::zeros([(shard * world) as i64], (kind, dev));
        Ok(Self { params, offsets, numel, shard, rank: pg.rank(), world, flat_grad })
    }

    /// Elements in all trainable parameters (`N`).
    pub fn numel(&self) -> usize {
        self.numel
    }

    /// Elements per rank's slice (`S`, including padding on the last rank).
    pub fn shard_len(&self) -> usize {
        self.shard
    }

    /// The flat element range this rank owns, clipped to `0..N`.
    pub fn owned_range(&self) -> Range<usize> {
        let lo = (self.rank * self.shard).min(self.numel);
        lo..((self.rank + 1) * self.shard).min(self.numel)
    }

    /// (parameter index, range inside that parameter's flat view, range inside the shard) overlapping this
    /// rank's slice.
    fn pieces(&self) -> Vec<(usize, Range<usize>, Range<usize>)> {
        let own = self.owned_range();
        let base = self.rank * self.shard;
        let mut out = Vec::new();
        for (i, p) in self.params.iter().enumerate() {
            let (lo, hi) = (self.offsets[i], self.offsets[i] + p.numel());
            let (a, b) = (lo.max(own.start), hi.min(own.end));
            if a < b {
                out.push((i, a - lo..b - lo, a - base..b - base));
            }
        }
        out
    }

    /// A per-element [S] tensor of this rank's slice: `f(param_index)` for each element (0 in the padding),
    /// e.g. a weight-decay mask or per-group learning-rate multipliers.
    pub fn per_element(&self, f: impl Fn(usize, &Tensor) -> f64) -> Tensor {
        let t = Tensor::zeros([self.shard as i64], (self.flat_grad.kind(), self.flat_grad.device()));
        for (i, _, s) in self.pieces() {
            let _ = t.narrow(0, s.start as i64, s.len() as i64).fill_(f(i, &self.params[i]));
        }
        t
    }

    /// [S] a copy of this rank's slice of the current parameters (zeros in the padding).
    pub fn param_shard(&self) -> Tensor {
        let _g = wog_nn::no_grad_guard();
        let t = Tensor::zeros([self.shard as i64], (self.flat_grad.kind(), self.flat_grad.device()));
        for (i, r, s) in self.pieces() {
            let src = self.params[i].reshape([-1]).narrow(0, r.start as i64, r.len() as i64);
            t.narrow(0, s.start as i64, s.len() as i64).copy_(&src);
        }
        t
    }

    /// Averages every trainable parameter's gradient across the group (missing gradients count as zeros)
    /// and returns this rank's [S] slice of it. Afterwards [`Zero1::grad_norm`] is the global gradient norm.
    pub fn reduce_grads(&mut self, pg: &ProcessGroup) -> Result<Tensor> {
        let _g = wog_nn::no_grad_guard();
        for (i, p) in self.params.iter().enumerate() {
            let mut dst = self.flat_grad.narrow(0, self.offsets[i] as i64, p.numel() as i64);
            let g = p.grad();
            if g.defined() {
                dst.copy_(&g.reshape([-1]));
            } else {
                let _ = dst.zero_();
            }
        }
        pg.all_reduce(&self.flat_grad, Reduce::Avg)?;
        Ok(self.flat_grad.narrow(0, (self.rank * self.shard) as i64, self.shard as i64).copy())
    }

    /// L2 norm of the averaged gradient from the last [`Zero1::reduce_grads`] (the same on every rank).
    pub fn grad_norm(&self) -> f64 {
        self.flat_grad.norm().double_value(&[])
    }

    /// Gathers every rank's updated [S] `shard` and writes the full vector into the parameters.
    pub fn all_gather_params(&mut self, pg: &ProcessGroup, shard: &Tensor) -> Result<()> {
        if shard.size() != [self.shard as i64] {
            return Err(DistError::Config(format!(
                "ZeRO-1: updated shard has shape {:?}, expected [{}]",
                shard.size(),
                self.shard
            )));
        }
        let _g = wog_nn::no_grad_guard();
        let parts = pg.all_gather(&shard.contiguous())?;
        let flat = Tensor::cat(&parts, 0);
        debug_assert_eq!(self.world * self.shard, flat.numel());
        for (i, p) in self.params.iter().enumerate() {
            let src = flat.narrow(0, self.offsets[i] as i64, p.numel() as i64);
            p.shallow_clone().copy_(&src.view_as(p));
        }
        Ok(())
    }
}

/// AdamW hyper-parameters (torch.optim.AdamW's meaning).
#[derive(Debug, Clone, Copy)]
pub struct AdamWConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self { beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.01 }
    }
}

/// AdamW with ZeRO-1 sharded state: each rank stores the two moments of its own slice only.
pub struct ShardedAdamW {
    zero: Zero1,
    cfg: AdamWConfig,
    /// [S] weight decay multiplier per element (1 = decayed, 0 = not).
    decay: Tensor,
    /// [S] first and second moments of this rank's slice.
    exp_avg: Tensor,
    exp_avg_sq: Tensor,
    step: u64,
}

impl ShardedAdamW {
    /// `decay(i, param)` says whether trainable parameter `i` gets weight decay (commonly: `param.dim() >= 2`).
    pub fn new(
        pg: &ProcessGroup,
        params: &[Tensor],
        cfg: AdamWConfig,
        decay: impl Fn(usize, &Tensor) -> bool,
    ) -> Result<Self> {
        let zero = Zero1::new(pg, params)?;
        if !matches!(zero.flat_grad.kind(), Kind::Float | Kind::Double) {
            return Err(DistError::Config(format!(
                "ShardedAdamW keeps f32/f64 state, parameters are {:?}",
                zero.flat_grad.kind()
            )));
        }
        let decay = zero.per_element(|i, p| if decay(i, p) { 1.0 } else { 0.0 });
        let exp_avg = decay.zeros_like();
        let exp_avg_sq = decay.zeros_like();
        Ok(Self { zero, cfg, decay, exp_avg, exp_avg_sq, step: 0 })
    }

    pub fn layout(&self) -> &Zero1 {
        &self.zero
    }

    /// Steps taken so far.
    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// Elements of optimizer state held by this rank (2·S).
    pub fn state_numel(&self) -> usize {
        2 * self.zero.shard
    }

    /// This rank's ([S] exp_avg, [S] exp_avg_sq), for checkpoints (each rank saves its own).
    pub fn state(&self) -> (&Tensor, &Tensor) {
        (&self.exp_avg, &self.exp_avg_sq)
    }

    /// Restores a state saved by [`ShardedAdamW::state`] on the same rank of a same-sized group.
    pub fn load_state(&mut self, step: u64, exp_avg: &Tensor, exp_avg_sq: &Tensor) -> Result<()> {
        let want = [self.zero.shard as i64];
        if exp_avg.size() != want || exp_avg_sq.size() != want {
            return Err(DistError::Config(format!(
                "ZeRO-1 state has shapes {:?}/{:?}, expected {want:?} (same world size and model?)",
                exp_avg.size(),
                exp_avg_sq.size()
            )));
        }
        let _g = wog_nn::no_grad_guard();
        self.exp_avg.copy_(exp_avg);
        self.exp_avg_sq.copy_(exp_avg_sq);
        self.step = step;
        Ok(())
    }

    /// One step at learning rate `lr`: average gradients, optionally clip them to `max_grad_norm` (global
    /// norm), update this rank's slice, gather all slices. Returns the pre-clip global gradient norm.
    pub fn step(&mut self, pg: &ProcessGroup, lr: f64, max_grad_norm: Option<f64>) -> Result<f64> {
        let _g = wog_nn::no_grad_guard();
        let mut grad = self.zero.reduce_grads(pg)?;
        let norm = self.zero.grad_norm();
        if let Some(max) = max_grad_norm {
            let scale = max / (norm + 1e-6);
            if scale < 1.0 {
                let _ = grad.g_mul_scalar_(scale);
            }
        }
        self.step += 1;
        let c = self.cfg;
        let mut p = self.zero.param_shard();
        // Decoupled weight decay, then Adam with bias correction (torch.optim.AdamW).
        let _ = p.g_mul_(&(self.decay.g_mul_scalar(-lr * c.weight_decay) + 1.0));
        let _ = self.exp_avg.g_mul_scalar_(c.beta1).g_add_(&grad.g_mul_scalar(1.0 - c.beta1));
        let _ = self.exp_avg_sq.g_mul_scalar_(c.beta2).g_add_(&(&grad * &grad).g_mul_scalar(1.0 - c.beta2));
        let bc1 = 1.0 - c.beta1.powi(self.step as i32);
        let bc2 = 1.0 - c.beta2.powi(self.step as i32);
        let denom = (self.exp_avg_sq.g_div_scalar(bc2)).sqrt() + c.eps;
        let _ = p.g_sub_(&(self.exp_avg.g_div_scalar(bc1) / denom).g_mul_scalar(lr));
        self.zero.all_gather_params(pg, &p)?;
        Ok(norm)
    }
}
