//! The one training loop. Stages, ablations and fine-tuning differ only in their config
//! (objective, data, init), never in code.

use crate::config::TrainConfig;
use crate::data::{check_fits, open_source, BatchSource};
use crate::dist::{micro_seed, DataParallel, Optimizer};
use crate::metrics::Metrics;
use crate::{Result, TrainError};
use serde_json::json;
use std::path::PathBuf;
use std::time::Instant;
use wog_model::{Policy, PolicyConfig};
use wog_nn::{Kind, Tensor};
use wog_policy::checkpoint::{self, Checkpoint, CheckpointData, RunState};
use wog_policy::load_weights;

/// What a finished (or deliberately stopped) run reports.
#[derive(Debug, Clone)]
pub struct RunSummary {
    pub steps_done: u64,
    pub checkpoint: PathBuf,
    pub metrics: PathBuf,
    /// Total loss of every step of this process, in order.
    pub losses: Vec<f64>,
}

pub struct Trainer {
    pub cfg: TrainConfig,
    pub model_cfg: PolicyConfig,
    pub policy: Policy,
    optim: Optimizer,
    /// This rank's place in the data-parallel group (one no-op rank when not launched distributed).
    pub dp: DataParallel,
    source: Box<dyn BatchSource>,
    ema: Option<Vec<(String, Tensor)>>,
    step: u64,
    resumed_from: Option<u64>,
}

fn step_seed(seed: u64, step: u64) -> u64 {
    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ step.wrapping_mul(0xBF58_476D_1CE4_E5B9) ^ 0x94D0_49BB_1331_11EB
}

/// The compute dtype of `run.dtype`: f32, or bf16 by autocast (f32 master weights either way).
pub fn compute_kind(dtype: &str) -> Result<Kind> {
    wog_nn::autocast::compute_kind(dtype)
        .ok_or_else(|| TrainError::Config(format!("run.dtype: got `{dtype}`, expected f32 or bf16")))
}

impl Trainer {
    /// Everything that can be wrong with a run is found here, before the first step.
    pub fn new(cfg: TrainConfig, resume: bool) -> Result<Self> {
        let model_cfg = cfg.policy_config()?;
        compute_kind(&cfg.run.dtype)?;
        let dp = DataParallel::from_env(cfg.batch.bucket_mb)?;
        let device = dp.device(wog_nn::parse_device(&cfg.run.device)?)?;
        if cfg.run.threads > 0 {
            wog_nn::set_num_threads(cfg.run.threads);
        }
        if cfg.batch.size == 0 || cfg.batch.accumulation == 0 {
            return Err(TrainError::Config("batch.size and batch.accumulation must be ≥ 1".into()));
        }
        let init = match &cfg.run.init_from {
            Some(p) => Some(Checkpoint::open(p).map_err(|e| {
                TrainError::Config(format!("run.init_from: {e} (train the previous stage first, or fix the path)"))
            })?),
            None if cfg.run.require_init => {
                return Err(TrainError::Config(
                    "run.init_from is required by this preset (stage II starts from a stage-I checkpoint): set --set run.init_from=runs/<stage1>".into(),
                ))
            }
            None => None,
        };
        let policy = Policy::new(&model_cfg, device, cfg.run.seed)?;
        if let Some(ck) = &init {
            let n = load_weights(&policy, ck, false)?;
            tracing::info!("initialised {n} tensors from {}", ck.dir.display());
        }
        let trainable = policy.apply_objective(&cfg.objective);
        let params: Vec<(String, Tensor)> =
            wog_nn::io::named_variables(&policy.vs).into_iter().filter(|(_, t)| t.requires_grad()).collect();
        tracing::info!("{} parameters, {trainable} trainable tensors", policy.num_params());
        let mut dp = dp;
        dp.prepare(&params)?;
        let trained: std::collections::HashSet<String> = params.iter().map(|(n, _)| n.clone()).collect();
        let optim = Optimizer::new(&cfg.optim, params, &dp, cfg.batch.zero1);
        let key = policy.frozen.cache_key();
        // A source's batch is the global micro-batch; each rank takes its shard of it (`next_shard`).
        let global = cfg.batch.size * dp.world();
        let mut data = cfg.data.clone();
        if let crate::data::DataConfig::Lerobot(c) = &mut data {
            c.current_pixels = model_cfg.vlm.keypoints.is_some();
        }
        let mut source = open_source(&data, cfg.run.seed, global, key.as_ref().map(|(a, b)| (a.as_str(), b.as_str())))?;
        let probe = source.next_shard(cfg.batch.size, dp.rank(), dp.world())?;
        check_fits(&probe, &model_cfg)?;
        if probe.image_features.is_some() {
            policy
                .check_cached_vision(&cfg.objective)
                .map_err(|e| TrainError::Config(format!("data.cache_current_frame: {e}")))?;
        }
        if cfg.objective.needs_future() && probe.future_frames.is_none() && probe.future_features.is_none() {
            return Err(TrainError::Config(
                "this objective needs future frames or cached features, but the data provides neither".into(),
            ));
        }
        source.seek(0)?;
        // The EMA shadows every parameter this objective trains (frozen ones equal their EMA anyway).
        let ema = cfg
            .ema
            .as_ref()
            .map(|_| wog_nn::params::snapshot(&policy.vs).into_iter().filter(|(n, _)| trained.contains(n)).collect());
        let mut t = Self { cfg, model_cfg, policy, optim, dp, source, ema, step: 0, resumed_from: None };
        if resume {
            t.resume()?;
        }
        t.dp.sync_parameters(&wog_nn::io::named_variables(&t.policy.vs))?;
        Ok(t)
    }

    fn ckpt_root(&self) -> PathBuf {
        self.cfg.run.out_dir.join("checkpoints")
    }

    fn resume(&mut self) -> Result<()> {
        let root = self.ckpt_root();
        if !root.join("latest").exists() {
            return Err(TrainError::Config(format!("--resume: no checkpoint under {}", root.display())));
        }
        let ck = Checkpoint::open(&root).map_err(|e| {
            let prev = checkpoint::list(&root);
            let hint =
                prev.iter().rev().nth(1).map(|p| format!(" (an earlier one: {})", p.display())).unwrap_or_default();
            TrainError::Resume { source: e, hint }
        })?;
        load_weights(&self.policy, &ck, true)?;
        let opt = ck.optimizer()?;
        self.optim
            .load_state(ck.state.optimizer_step, |n| opt.get(n).ok())
            .map_err(|e| TrainError::InCheckpoint { dir: ck.dir.clone(), source: Box::new(e) })?;
        if let Some(ema) = &mut self.ema {
            for (n, t) in ema.iter_mut() {
                *t = opt.get(&format!("ema.{n}"))?.to_device(t.device());
            }
        }
        self.source.seek(ck.state.data_position)?;
        self.step = ck.state.step;
        self.resumed_from = Some(ck.state.step);
        tracing::info!("resumed at step {} from {}", self.step, ck.dir.display());
        Ok(())
    }

    /// Runs to `run.steps` (or `run.stop_after` steps of this process), checkpointing as configured.
    pub fn run(&mut self) -> Result<RunSummary> {
        let total = self.cfg.run.steps as u64;
        let main = self.dp.is_main();
        if main {
            std::fs::create_dir_all(&self.cfg.run.out_dir).map_err(TrainError::io(&self.cfg.run.out_dir))?;
            wog_nn::io::write_atomic(
                &self.cfg.run.out_dir.join("config.resolved.toml"),
                self.cfg.resolved_toml()?.as_bytes(),
            )?;
        }
        // Rank 0 alone writes metrics (the others' Metrics is None).
        let mut metrics =
            if main { Some(Metrics::open(&self.cfg.run.out_dir, total, self.step, self.resumed_from)?) } else { None };
        if let Some(m) = &metrics {
            m.bar.set_prefix(self.cfg.name.clone());
        }
        let metrics_path = self.cfg.run.out_dir.join("metrics.jsonl");
        let names = self.source.dataset_names();
        let mut losses = Vec::new();
        let mut sps_smooth = 0.0f64;
        let stop_at = self.cfg.run.stop_after.map(|n| (self.step + n as u64).min(total)).unwrap_or(total);
        let mut last_ckpt = None;
        let kind = compute_kind(&self.cfg.run.dtype)?;
        while self.step < stop_at {
            let t0 = Instant::now();
            let base_seed = step_seed(self.cfg.run.seed, self.step);
            let accum = self.cfg.batch.accumulation;
            let (mut l_tot, mut l_flow, mut l_cond, mut l_state) = (0.0, 0.0, None::<f64>, None::<f64>);
            let (mut data_s, mut fwd_s, mut bwd_s) = (0.0, 0.0, 0.0);
            let mut share = vec![0usize; names.len().max(1)];
            for m in 0..accum {
                // The RNG of global micro-batch j (flow noise, τ) is the same whichever rank draws it.
                wog_nn::manual_seed(micro_seed(base_seed, self.dp.micro_index(m)));
                let td = Instant::now();
                let hb = self.source.next_shard(self.cfg.batch.size, self.dp.rank(), self.dp.world())?;
                for &d in &hb.dataset {
                    if d < share.len() {
                        share[d] += 1;
                    }
                }
                let batch = hb.to_policy_batch(self.policy.device());
                data_s += td.elapsed().as_secs_f64();
                let tf = Instant::now();
                // bf16: autocast computes the matmul-type ops in bf16 from the f32 master weights (the
                // optimizer, its state and the gradients stay f32); losses and norms stay f32.
                let device = self.policy.device();
                let out =
                    wog_nn::autocast::with_autocast(device, kind, || self.policy.loss(&batch, &self.cfg.objective))??;
                fwd_s += tf.elapsed().as_secs_f64();
                let tb = Instant::now();
                (&out.total / accum as f64).backward();
                bwd_s += tb.elapsed().as_secs_f64();
                l_tot += f64::try_from(&out.total).unwrap_or(f64::NAN) / accum as f64;
                l_flow += f64::try_from(&out.flow).unwrap_or(f64::NAN) / accum as f64;
                if let Some(c) = &out.condition {
                    *l_cond.get_or_insert(0.0) += f64::try_from(c).unwrap_or(f64::NAN) / accum as f64;
                }
                if let Some(c) = &out.state {
                    *l_state.get_or_insert(0.0) += f64::try_from(c).unwrap_or(f64::NAN) / accum as f64;
                }
            }
            let tr = Instant::now();
            self.dp.reduce_gradients(self.step)?;
            let reduce_s = tr.elapsed().as_secs_f64();
            if self.dp.world() > 1 {
                // Logged losses are averages over the ranks, dataset shares counts over the global batch.
                let w = self.dp.world() as f64;
                let mut v = vec![l_tot / w, l_flow / w, l_cond.unwrap_or(0.0) / w, l_state.unwrap_or(0.0) / w];
                v.extend(share.iter().map(|&c| c as f64));
                self.dp.sum(&mut v, self.step)?;
                (l_tot, l_flow) = (v[0], v[1]);
                l_cond = l_cond.map(|_| v[2]);
                l_state = l_state.map(|_| v[3]);
                share.iter_mut().zip(&v[4..]).for_each(|(c, x)| *c = x.round() as usize);
            }
            if !l_tot.is_finite() {
                return Err(TrainError::Diverged { step: self.step, loss: l_tot });
            }
            let to = Instant::now();
            let lr = self.cfg.optim.lr_at(self.step as usize, total as usize);
            let gnorm = self.optim.step(&self.dp, lr)?;
            self.optim.zero_grad();
            self.update_ema();
            let opt_s = to.elapsed().as_secs_f64();
            self.step += 1;
            losses.push(l_tot);
            let dt = t0.elapsed().as_secs_f64();
            let samples = (self.cfg.batch.size * accum * self.dp.world()) as f64;
            let log_now = self.step % self.cfg.run.log_every.max(1) as u64 == 0 || self.step == stop_at;
            if let (true, Some(metrics)) = (log_now, metrics.as_mut()) {
                let shares: serde_json::Map<String, serde_json::Value> =
                    names.iter().zip(&share).map(|(n, &c)| (n.clone(), json!(c as f64 / samples))).collect();
                metrics.log(&json!({
                    "step": self.step, "loss": l_tot, "flow": l_flow, "condition": l_cond, "state": l_state, "lr": lr,
                    "grad_norm": gnorm, "samples_per_s": samples / dt, "step_s": dt,
                    "data_s": data_s, "forward_s": fwd_s, "backward_s": bwd_s, "optim_s": opt_s, "dataset_share": shares,
                    "all_reduce_s": reduce_s, "world_size": self.dp.world(),
                }))?;
            }
            if let Some(metrics) = metrics.as_mut() {
                // Smoothed over ~20 steps so the bar's number is readable.
                sps_smooth = if sps_smooth > 0.0 { 0.95 * sps_smooth + 0.05 * samples / dt } else { samples / dt };
                metrics.bar.set_position(self.step);
                let cond = l_cond.map(|c| format!(" condition {c:.4}")).unwrap_or_default();
                let state = l_state.map(|c| format!(" state {c:.4}")).unwrap_or_default();
                metrics
                    .bar
                    .set_message(format!("flow {l_flow:.4}{cond}{state} | {sps_smooth:.0} samples/s | lr {lr:.2e}"));
            }
            if self.cfg.run.eval_every > 0 && self.step % self.cfg.run.eval_every as u64 == 0 {
                // Every rank evaluates its shard of the held-out batches (averaged over ranks); rank 0 logs.
                let ev = self.evaluate()?;
                if let Some(metrics) = metrics.as_mut() {
                    metrics.log(&json!({ "step": self.step, "eval": ev }))?;
                }
            }
            if self.cfg.run.save_every > 0 && self.step % self.cfg.run.save_every as u64 == 0 {
                last_ckpt = Some(self.save()?);
            }
        }
        if let Some(m) = &metrics {
            m.bar.finish_and_clear();
        }
        let ckpt = match last_ckpt {
            Some(p) if self.step % self.cfg.run.save_every.max(1) as u64 == 0 => p,
            _ => self.save()?,
        };
        self.dp.barrier("end of run")?;
        Ok(RunSummary { steps_done: self.step, checkpoint: ckpt, metrics: metrics_path, losses })
    }

    fn update_ema(&mut self) {
        let (Some(ema), Some(cfg)) = (&mut self.ema, &self.cfg.ema) else { return };
        let vars = self.policy.vs.variables();
        let _g = wog_nn::no_grad_guard();
        for (n, e) in ema.iter_mut() {
            let _ = e.g_mul_scalar_(cfg.decay).g_add_(&(&vars[n.as_str()] * (1.0 - cfg.decay)));
        }
    }

    /// Held-out losses and the per-query cosine between predicted and target O^c. Data-parallel: every
    /// rank must call it; each evaluates its shard of the held-out batches and the results are averaged.
    pub fn evaluate(&mut self) -> Result<serde_json::Value> {
        let Some(mut held) = self.source.held_out() else { return Ok(json!(null)) };
        let _g = wog_nn::no_grad_guard();
        let (mut flow, mut flow_future, mut cos, mut n) = (0.0, 0.0, None::<Tensor>, 0.0);
        // Per target group: (Σ t, Σ t/|t|) [queries, dim] over the held-out samples, for the constant predictor's cosine.
        let (mut sums, mut samples) = (None::<Vec<(Tensor, Tensor)>>, 0.0);
        for i in 0..self.cfg.run.eval_batches.max(1) {
            let hb = held.next_shard(self.cfg.batch.size, self.dp.rank(), self.dp.world())?;
            let batch = hb.to_policy_batch(self.policy.device());
            // The same τ and noise for both losses of a batch, so their difference is the conditions'.
            let batch_seed = step_seed(self.cfg.run.seed, u64::MAX - 1 - i as u64);
            wog_nn::manual_seed(batch_seed);
            let out = self.policy.loss(&batch, &wog_model::Objective::vanilla())?;
            flow += f64::try_from(&out.flow).unwrap_or(f64::NAN);
            if batch.future.is_some() {
                // Stage I's loss with the true O^c of the future frames: the upper bound that stage II's
                // predictor is trained to approach.
                wog_nn::manual_seed(batch_seed);
                let up = self.policy.loss(&batch, &wog_model::Objective::stage1())?;
                flow_future += f64::try_from(&up.flow).unwrap_or(f64::NAN);
                let (c, s) = self.policy.condition_cosine(&batch)?;
                sums = Some(match sums {
                    Some(acc) => acc.iter().zip(&s).map(|((sum, unit), (ds, du))| (sum + ds, unit + du)).collect(),
                    None => s,
                });
                samples += batch.actions.size()[0] as f64;
                cos = Some(match cos {
                    Some(a) => a + c,
                    None => c,
                });
            }
            n += 1.0;
        }
        if self.dp.world() > 1 {
            let w = self.dp.world() as f64;
            let mut v = vec![flow / w, flow_future / w, samples];
            if let Some(c) = &cos {
                v.extend(Vec::<f64>::try_from(&(c.to_kind(Kind::Double) / w)).map_err(wog_nn::NnError::from)?);
            }
            let n_cos = v.len() - 3;
            // The sums are sums: they add over the ranks, unscaled.
            for (a, b) in sums.iter().flatten() {
                for t in [a, b] {
                    v.extend(Vec::<f64>::try_from(&t.flatten(0, -1)).map_err(wog_nn::NnError::from)?);
                }
            }
            self.dp.sum(&mut v, self.step)?;
            flow = v[0];
            flow_future = v[1];
            samples = v[2];
            cos = cos.map(|_| Tensor::from_slice(&v[3..3 + n_cos]));
            let mut at = 3 + n_cos;
            for (a, b) in sums.iter_mut().flatten() {
                for t in [a, b] {
                    let k = t.numel();
                    *t = Tensor::from_slice(&v[at..at + k]).view_as(t);
                    at += k;
                }
            }
        }
        let per_query: Option<Vec<f64>> =
            cos.map(|c| Vec::<f64>::try_from(&(c.to_kind(Kind::Double) / n)).unwrap_or_default());
        let mean = per_query.as_ref().map(|v| v.iter().sum::<f64>() / v.len().max(1) as f64);
        let flow_with_future = per_query.as_ref().map(|_| flow_future / n);
        // mean over samples and queries of cos(t, mean t) = (Σ t/|t|)·unit(Σ t) / N, per query, then over the queries.
        let cos_of_mean = sums.map(|groups| {
            let per_query: Vec<Tensor> = groups
                .iter()
                .map(|(sum, unit_sum)| {
                    let mean_dir = sum / sum.norm_scalaropt_dim(2.0, [-1], true).clamp_min(1e-12);
                    (unit_sum * mean_dir).sum_dim_intlist(-1, false, Kind::Double) / samples.max(1.0)
                })
                .collect();
            Tensor::cat(&per_query, 0).mean(Kind::Double).double_value(&[])
        });
        Ok(json!({
            "flow_from_z": flow / n,
            "flow_with_future": flow_with_future,
            "condition_cos_mean": mean,
            "condition_cos_per_query": per_query,
            // What a constant predictor (the held-out set's mean target) scores: the floor to read the cosine against.
            "condition_cos_of_mean": cos_of_mean
        }))
    }

    /// Writes a checkpoint of the current state (rank 0 writes; under ZeRO-1 every rank must call it, as
    /// the optimizer state is gathered). Returns the checkpoint's folder on every rank.
    pub fn save(&self) -> Result<PathBuf> {
        let optimizer = self.optim.state_tensors(&self.dp)?;
        if !self.dp.is_main() {
            return Ok(self.ckpt_root().join(format!("step-{:08}", self.step)));
        }
        let resolved = self.cfg.resolved_toml()?;
        let policy_toml = toml::to_string_pretty(&self.model_cfg).map_err(|e| TrainError::Config(e.to_string()))?;
        let stats = self.source.norm_stats_json();
        let data = CheckpointData {
            model: wog_nn::io::named_variables(&self.policy.vs),
            optimizer,
            ema: self.ema.as_deref(),
            resolved_config: &resolved,
            policy_config: &policy_toml,
            norm_stats: stats.as_deref(),
            state: RunState {
                step: self.step,
                data_position: self.source.position(),
                seed: self.cfg.run.seed,
                optimizer_step: self.optim.step_count(),
            },
        };
        Ok(checkpoint::save(&self.ckpt_root(), &data, self.cfg.run.keep_last)?)
    }
}
