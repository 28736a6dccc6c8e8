//! Data-parallel `wog train` over libtorch's c10d (wog-dist: Gloo on CPU, NCCL on CUDA).
//!
//! When the environment describes a group (`WORLD_SIZE > 1`, plus `RANK`, `LOCAL_RANK`, `MASTER_ADDR`,
//! `MASTER_PORT` as torchrun, Slurm or `wog launch` set them) every rank:
//! - builds the same policy, then takes rank 0's parameters ([`DataParallel::sync_parameters`]);
//! - reads its own rows of each global micro-batch: the stream's global micro-batch `j` of step `s`
//!   holds samples `[(s·A·W + j)·B, (s·A·W + j + 1)·B)` (B per-rank batch, A accumulation, W world) and
//!   micro-batch `m` of rank `r` is `j = m·W + r` ([`BatchSource::next_shard`]); the checkpoint's data
//!   position counts global samples, so one number restores every rank;
//! - seeds libtorch's RNG (flow-matching noise and τ) per global micro-batch, from (seed, step, j)
//!   ([`micro_seed`]), so W ranks × A micro-batches draw exactly what 1 rank × (W·A) micro-batches draws;
//! - averages gradients across ranks in buckets after the last backward, before clipping and the step
//!   ([`DataParallel::reduce_gradients`]); the global batch is B × W × A;
//! - with `batch.zero1 = true`, keeps the AdamW moments of its own share of the parameters only
//!   ([`Optimizer::Zero1`]); checkpoints still hold the full state (gathered on rank 0) and restore on any
//!   rank.
//!
//! Only rank 0 writes the resolved config, metrics and checkpoints; the losses it logs are averaged over
//! all ranks. A rank that dies or stalls makes the others fail with an error naming the collective within
//! `WOG_DIST_TIMEOUT_S` (default 300 s; a closed connection fails at once), never hang.
//!
//! [`BatchSource::next_shard`]: crate::data::BatchSource::next_shard
use crate::optim::{AdamW, OptimConfig};
use crate::{Result, TrainError};
use wog_dist::{Backend, DistError, GradBucketer, ProcessGroup};
use wog_nn::{Device, Kind, Tensor};

/// Whether this process is rank 0 by the environment (`RANK` unset or 0): for a CLI that prints the
/// resolved config or the checkpoint path before or after the trainer exists.
pub fn is_main_process() -> bool {
    std::env::var("RANK").map(|r| r.trim() == "0" || r.trim().is_empty()).unwrap_or(true)
}

/// The seed of global micro-batch `j` of a step whose base seed is `step_seed`; `j = 0` keeps the base
/// seed, so a single-rank run without accumulation draws what it always drew.
pub fn micro_seed(step_seed: u64, j: usize) -> u64 {
    if j == 0 {
        return step_seed;
    }
    let mut z = step_seed ^ (j as u64).wrapping_mul(0xD1B5_4A32_D192_ED03);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn derr(what: &str, pg: &ProcessGroup, source: DistError) -> TrainError {
    TrainError::Dist { rank: pg.rank(), world: pg.world_size(), what: what.to_string(), source }
}

/// This process's place in the data-parallel group (a one-rank no-op group when not launched distributed).
pub struct DataParallel {
    pg: ProcessGroup,
    bucketer: Option<GradBucketer>,
    bucket_mb: f64,
}

impl DataParallel {
    /// Joins the group the environment describes (see wog-dist's `DistConfig::from_env`).
    pub fn from_env(bucket_mb: f64) -> Result<Self> {
        let pg = ProcessGroup::from_env().map_err(TrainError::JoinGroup)?;
        if pg.world_size() > 1 {
            tracing::info!(rank = pg.rank(), world = pg.world_size(), backend = ?pg.backend(), "data-parallel group");
        }
        Ok(Self { pg, bucketer: None, bucket_mb })
    }

    /// The one-rank group.
    pub fn single() -> Self {
        Self { pg: ProcessGroup::single(), bucketer: None, bucket_mb: 25.0 }
    }

    pub fn rank(&self) -> usize {
        self.pg.rank()
    }

    pub fn world(&self) -> usize {
        self.pg.world_size()
    }

    /// Rank 0 writes checkpoints, metrics and the resolved config.
    pub fn is_main(&self) -> bool {
        self.pg.is_main()
    }

    pub fn group(&self) -> &ProcessGroup {
        &self.pg
    }

    /// The device this rank trains on, from `run.device`: NCCL ranks use `cuda:LOCAL_RANK`, Gloo ranks the CPU.
    pub fn device(&self, configured: Device) -> Result<Device> {
        if self.world() == 1 {
            return Ok(configured);
        }
        match (self.pg.backend(), configured) {
            (Backend::Nccl, Device::Cuda(_)) => Ok(self.pg.device()),
            (Backend::Gloo, Device::Cpu) => Ok(Device::Cpu),
            (Backend::Nccl, d) => Err(TrainError::Config(format!(
                "run.device = {d:?} but the process group uses NCCL, which carries CUDA tensors: set run.device=cuda \
                 or WOG_DIST_BACKEND=gloo"
            ))),
            (Backend::Gloo, d) => Err(TrainError::Config(format!(
                "run.device = {d:?} but the process group uses Gloo (CPU tensors here): set WOG_DIST_BACKEND=nccl or \
                 run.device=cpu"
            ))),
        }
    }

    /// Index of this rank's micro-batch `m` among the step's `world × accumulation` global micro-batches.
    pub fn micro_index(&self, m: usize) -> usize {
        m * self.world() + self.rank()
    }

    /// Copies rank 0's values of `vars` (every rank: the same names in the same order) into every rank.
    pub fn sync_parameters(&self, vars: &[(String, Tensor)]) -> Result<()> {
        let ts: Vec<Tensor> = vars.iter().map(|(_, t)| t.shallow_clone()).collect();
        wog_dist::broadcast_parameters(&self.pg, &ts).map_err(|e| derr("broadcasting rank 0's parameters", &self.pg, e))
    }

    /// Plans the gradient buckets for the trainable `params` (same order on every rank).
    pub fn prepare(&mut self, params: &[(String, Tensor)]) -> Result<()> {
        if self.world() > 1 {
            let ts: Vec<Tensor> = params.iter().map(|(_, t)| t.shallow_clone()).collect();
            let b = GradBucketer::new(&ts, self.bucket_mb)
                .map_err(|e| TrainError::Config(format!("batch.bucket_mb: {e}")))?;
            tracing::info!(buckets = b.num_buckets(), numel = b.numel(), "gradient buckets");
            self.bucketer = Some(b);
        }
        Ok(())
    }

    /// Replaces every trainable gradient by its average over the ranks (no-op for one rank).
    pub fn reduce_gradients(&mut self, step: u64) -> Result<()> {
        if let Some(b) = &mut self.bucketer {
            b.all_reduce(&self.pg).map_err(|e| derr(&format!("step {step}: gradient all-reduce"), &self.pg, e))?;
        }
        Ok(())
    }

    /// Sums `vals` over the ranks in place (losses and per-dataset counts for the metrics).
    pub fn sum(&self, vals: &mut [f64], step: u64) -> Result<()> {
        if self.world() == 1 || vals.is_empty() {
            return Ok(());
        }
        let t = Tensor::from_slice(vals).to_device(self.pg.device());
        self.pg
            .all_reduce(&t, wog_dist::Reduce::Sum)
            .map_err(|e| derr(&format!("step {step}: loss all-reduce"), &self.pg, e))?;
        let back = Vec::<f64>::try_from(&t.to_device(Device::Cpu)).map_err(wog_nn::NnError::from)?;
        vals.copy_from_slice(&back);
        Ok(())
    }

    /// Waits for every rank (end of the run: rank 0 has written its last checkpoint).
    pub fn barrier(&self, what: &str) -> Result<()> {
        self.pg.barrier().map_err(|e| derr(what, &self.pg, e))
    }
}

/// The trainer's optimizer: AdamW replicated on every rank, or ZeRO-1 (each rank keeps the moments of the
/// parameters it owns, updates those, and broadcasts them).
pub enum Optimizer {
    Replicated(AdamW),
    Zero1(Zero1AdamW),
}

impl Optimizer {
    /// `zero1` with one rank is the replicated optimizer (one rank owns everything).
    pub fn new(cfg: &OptimConfig, params: Vec<(String, Tensor)>, dp: &DataParallel, zero1: bool) -> Self {
        if zero1 && dp.world() > 1 {
            Self::Zero1(Zero1AdamW::new(cfg, params, dp.rank(), dp.world()))
        } else {
            Self::Replicated(AdamW::new(cfg, params))
        }
    }

    /// Updates done so far.
    pub fn step_count(&self) -> u64 {
        match self {
            Self::Replicated(a) => a.step,
            Self::Zero1(z) => z.local.step,
        }
    }

    pub fn zero_grad(&mut self) {
        match self {
            Self::Replicated(a) => a.zero_grad(),
            Self::Zero1(z) => z.zero_grad(),
        }
    }

    /// One update at `lr` on the (already averaged) gradients, clipped by their global norm; returns the
    /// pre-clip norm.
    pub fn step(&mut self, dp: &DataParallel, lr: f64) -> Result<f64> {
        match self {
            Self::Replicated(a) => Ok(a.step(lr)),
            Self::Zero1(z) => z.step(dp, lr),
        }
    }

    /// The full state (`m.<param>`, `v.<param>`) for a checkpoint. Collective under ZeRO-1 (every rank
    /// calls it); there only rank 0 gets the tensors, the others an empty list.
    pub fn state_tensors(&self, dp: &DataParallel) -> Result<Vec<(String, Tensor)>> {
        match self {
            Self::Replicated(a) => Ok(a.state_tensors()),
            Self::Zero1(z) => z.gather_state(dp),
        }
    }

    /// Restores a full state saved by [`Optimizer::state_tensors`] (each ZeRO-1 rank takes its own share).
    pub fn load_state(&mut self, step: u64, get: impl Fn(&str) -> Option<Tensor>) -> Result<()> {
        match self {
            Self::Replicated(a) => a.load_state(step, get),
            Self::Zero1(z) => z.local.load_state(step, get),
        }
    }
}

/// ZeRO stage 1 over the trainer's own AdamW: parameters are dealt to ranks by size (greedy, in name
/// order, the same on every rank); rank r's AdamW holds the groups, moments and update of its own
/// parameters only. Gradients stay replicated (averaged by [`DataParallel::reduce_gradients`]), so the
/// global clipping norm is computed locally and the update is bit-identical to the replicated AdamW's.
pub struct Zero1AdamW {
    local: AdamW,
    /// Every trainable parameter, in order, and the rank that owns it.
    params: Vec<(String, Tensor)>,
    owner: Vec<usize>,
    grad_clip: f64,
    world: usize,
    rank: usize,
}

impl Zero1AdamW {
    pub fn new(cfg: &OptimConfig, params: Vec<(String, Tensor)>, rank: usize, world: usize) -> Self {
        let mut load = vec![0usize; world];
        let owner: Vec<usize> = params
            .iter()
            .map(|(_, t)| {
                let r = (0..world).min_by_key(|&r| (load[r], r)).expect("world >= 1");
                load[r] += t.numel();
                r
            })
            .collect();
        let mine: Vec<(String, Tensor)> = params
            .iter()
            .zip(&owner)
            .filter(|(_, &o)| o == rank)
            .map(|((n, t), _)| (n.clone(), t.shallow_clone()))
            .collect();
        tracing::info!(
            rank,
            owned_tensors = mine.len(),
            owned_numel = load[rank],
            total_numel = load.iter().sum::<usize>(),
            "ZeRO-1: AdamW state for this rank's share only"
        );
        // Clipping happens here with the global norm; the local AdamW must not clip again by its own.
        let local = AdamW::new(&OptimConfig { grad_clip: 0.0, ..cfg.clone() }, mine);
        Self { local, params, owner, grad_clip: cfg.grad_clip, world, rank }
    }

    /// Elements of AdamW state this rank holds (2 × owned parameter elements).
    pub fn state_numel(&self) -> usize {
        2 * self
            .params
            .iter()
            .zip(&self.owner)
            .filter(|(_, &o)| o == self.rank)
            .map(|((_, t), _)| t.numel())
            .sum::<usize>()
    }

    fn zero_grad(&mut self) {
        for (_, p) in &self.params {
            let mut g = p.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
    }

    /// The same global norm, summed in the same order, as `AdamW::grad_norm` over all parameters.
    fn grad_norm(&self) -> f64 {
        let mut sq = 0.0;
        for (_, p) in &self.params {
            let g = p.grad();
            if g.defined() && p.requires_grad() {
                sq += f64::try_from(g.to_kind(Kind::Float).pow_tensor_scalar(2).sum(Kind::Float)).unwrap_or(f64::NAN);
            }
        }
        sq.sqrt()
    }

    fn step(&mut self, dp: &DataParallel, lr: f64) -> Result<f64> {
        let norm = self.grad_norm();
        if self.grad_clip > 0.0 && norm > self.grad_clip {
            let clip = self.grad_clip / (norm + 1e-6);
            let _g = wog_nn::no_grad_guard();
            for ((_, p), &o) in self.params.iter().zip(&self.owner) {
                let mut g = p.grad();
                if o == self.rank && g.defined() {
                    let _ = g.g_mul_scalar_(clip);
                }
            }
        }
        self.local.step(lr);
        // Every owner's updated parameters to every rank: one flat broadcast per owner.
        let _g = wog_nn::no_grad_guard();
        for o in 0..self.world {
            let mine: Vec<&Tensor> =
                self.params.iter().zip(&self.owner).filter(|(_, &w)| w == o).map(|((_, t), _)| t).collect();
            if mine.is_empty() {
                continue;
            }
            let flat = Tensor::cat(&mine.iter().map(|t| t.reshape([-1])).collect::<Vec<_>>(), 0);
            dp.pg
                .broadcast(&flat, o)
                .map_err(|e| derr(&format!("ZeRO-1 parameter broadcast from rank {o}"), &dp.pg, e))?;
            if o != self.rank {
                let mut off = 0;
                for t in mine {
                    let n = t.numel() as i64;
                    t.shallow_clone().copy_(&flat.narrow(0, off, n).view_as(t));
                    off += n;
                }
            }
        }
        Ok(norm)
    }

    /// Gathers every rank's moments on rank 0 (one broadcast per owner, as torch's ZeroRedundancyOptimizer
    /// consolidates its state), in the replicated optimizer's names and order.
    fn gather_state(&self, dp: &DataParallel) -> Result<Vec<(String, Tensor)>> {
        let own: std::collections::HashMap<String, Tensor> = self.local.state_tensors().into_iter().collect();
        let mut got: std::collections::HashMap<String, Tensor> = std::collections::HashMap::new();
        let _g = wog_nn::no_grad_guard();
        for o in 0..self.world {
            let names: Vec<(&String, &Tensor)> =
                self.params.iter().zip(&self.owner).filter(|(_, &w)| w == o).map(|((n, t), _)| (n, t)).collect();
            if names.is_empty() || o == 0 {
                continue; // rank 0's own share needs no transfer
            }
            let numel: i64 = names.iter().map(|(_, t)| 2 * t.numel() as i64).sum();
            let flat = if o == self.rank {
                let parts: Vec<Tensor> = names
                    .iter()
                    .flat_map(|(n, _)| [own[&format!("m.{n}")].reshape([-1]), own[&format!("v.{n}")].reshape([-1])])
                    .collect();
                Tensor::cat(&parts, 0)
            } else {
                Tensor::zeros([numel], (Kind::Float, names[0].1.device()))
            };
            dp.pg.broadcast(&flat, o).map_err(|e| derr(&format!("ZeRO-1 state gather from rank {o}"), &dp.pg, e))?;
            if self.rank == 0 {
                let mut off = 0;
                for (n, t) in names {
                    let k = t.numel() as i64;
                    for key in [format!("m.{n}"), format!("v.{n}")] {
                        got.insert(key, flat.narrow(0, off, k).view(t.size().as_slice()).copy());
                        off += k;
                    }
                }
            }
        }
        if self.rank != 0 {
            return Ok(Vec::new());
        }
        let mut out = Vec::with_capacity(2 * self.params.len());
        for (n, _) in &self.params {
            for key in [format!("m.{n}"), format!("v.{n}")] {
                let t = own
                    .get(&key)
                    .or_else(|| got.get(&key))
                    .ok_or_else(|| TrainError::MissingState { key: key.clone() })?;
                out.push((key, t.shallow_clone()));
            }
        }
        Ok(out)
    }
}
