//! Diagnostics of a trained policy on held-out demonstrations (`wog probe`):
//!
//! - **Does z carry the scene?** Ridge regression from an input (the cognition feature z, the frozen tower's
//!   cached features pooled, the keypoint tower's coordinates and the state decoder's predictions where the
//!   policy has them, or nothing) to parts of `observation.environment_state` (hand, object, goal
//!   positions), fitted on half of the episodes and scored as R² on the other half.
//! - **Open-loop action error**: seeded chunks sampled from the policy against the expert's chunk at the same
//!   frames, in the robot's action units, beside the dataset-mean chunk.
//!
//! Both read the current frame's features from the dataset's feature cache (`wog cache build`), exactly what
//! the VLM's frozen tower computes at inference.

use crate::{Result, TrainError};
use serde::Serialize;
use std::path::Path;
use wog_data::{FeatureCache, LeRobotDataset};
use wog_model::Policy;
use wog_nn::{Kind, Tensor};
use wog_policy::ActionNorm;

/// A slice of the environment-state vector to regress, e.g. Meta-World's hand xyz = [0, 3).
#[derive(Debug, Clone)]
pub struct Target {
    pub name: String,
    pub from: usize,
    pub to: usize,
}

/// Meta-World's 39-D observation: hand xyz, first object xyz, goal xyz (zeros where a task hides it).
pub fn metaworld_targets() -> Vec<Target> {
    [("hand", 0, 3), ("object", 4, 7), ("goal", 36, 39)]
        .into_iter()
        .map(|(n, a, b)| Target { name: n.into(), from: a, to: b })
        .collect()
}

#[derive(Debug, Clone, Serialize)]
pub struct ProbeRow {
    /// What was regressed from: "constant", the cached tower features ("dino-mean", pooled to 3x3 / 5x5, "dino-all"
    /// tokens; with several cameras each camera's grid pooled on its own, and "dino-3x3 KEY" per camera), or "z".
    pub input: String,
    pub dim: usize,
    /// R² per target on the held-out half (1 = perfect, 0 = the fit half's mean, < 0 worse).
    pub r2: Vec<(String, f64)>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ActionError {
    /// Mean squared error per action entry, robot units, over the frames' in-episode steps.
    pub policy_mse: f64,
    /// The same for the mean expert chunk of the probed frames (the "follow the average action" policy).
    pub mean_chunk_mse: f64,
    /// Error of the first 8 steps only (what is executed before re-planning).
    pub policy_mse_first8: f64,
    pub mean_chunk_mse_first8: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct ProbeReport {
    pub dataset: String,
    pub episodes: usize,
    pub frames: usize,
    pub rows: Vec<ProbeRow>,
    pub actions: Option<ActionError>,
}

/// What the probe gathers per probed frame.
struct Frames {
    episode: Vec<usize>,
    features: Vec<f32>,
    instructions: Vec<String>,
    env: Vec<f32>,
    /// [n, horizon, dim] expert actions (raw units), padded by repetition, with the in-episode mask.
    chunks: Vec<f32>,
    mask: Vec<f32>,
    /// [n, state_dim] normalised state inputs (a policy with `head.state_dim`).
    state: Vec<f32>,
    /// [n, H, W, 3] the frames themselves (a policy with a keypoint tower, which reads pixels).
    pixels: Vec<u8>,
    frame_hw: (usize, usize),
}

/// Runs both diagnostics. `norm`: the checkpoint's action normalisation (needed for the action error);
/// `every`: probe every n-th frame of each episode; `extra_image_keys`: the further cameras of a policy of several
/// (`vlm.cameras`, as it was trained: `data.sample.extra_image_keys`), read from their feature caches.
#[allow(clippy::too_many_arguments)]
pub fn run(
    policy: &Policy,
    norm: Option<&ActionNorm>,
    dataset: &Path,
    extra_image_keys: &[String],
    targets: &[Target],
    every: usize,
    seed: u64,
) -> Result<ProbeReport> {
    let cameras = policy.vlm.cameras();
    if cameras != 1 + extra_image_keys.len() as i64 {
        return Err(TrainError::Config(format!(
            "probe: the policy reads {cameras} cameras; name the {} beside observation.image (--extra-image-key)",
            cameras - 1
        )));
    }
    let ds = LeRobotDataset::open(dataset)?;
    let (enc, hash) = policy.frozen.cache_key().ok_or_else(|| {
        TrainError::Config("probe: the model's future branch has no single per-frame frozen encoder to cache".into())
    })?;
    let cache = FeatureCache::open(&FeatureCache::default_dir(&ds, &enc, &hash), &ds, &enc, &hash, None)
        .map_err(|e| TrainError::Config(format!("{e} — build it: wog cache build --dataset {}", dataset.display())))?;
    let extra = extra_image_keys
        .iter()
        .map(|k| {
            let dir = FeatureCache::camera_dir(&FeatureCache::default_dir(&ds, &enc, &hash), k);
            FeatureCache::open(&dir, &ds, &enc, &hash, None).map_err(|e| {
                TrainError::Config(format!(
                    "{e} — build it: wog cache build --dataset {} --extra-image-key {k}",
                    dataset.display()
                ))
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let env_key = "observation.environment_state";
    let action_key = norm.map(|n| n.action_key.clone()).unwrap_or_else(|| "action".into());
    let horizon = policy.cfg.head.horizon as usize;
    let mut fr = Frames {
        episode: vec![],
        features: vec![],
        instructions: vec![],
        env: vec![],
        chunks: vec![],
        mask: vec![],
        state: vec![],
        pixels: vec![],
        frame_hw: (0, 0),
    };
    let image_key = policy.vlm.keypoints.as_ref().map(|_| wog_data::SampleSpec::default().image_key);
    let state_key = match (policy.cfg.head.state_dim, norm.and_then(|n| n.state.as_ref())) {
        (None, _) => None,
        (Some(_), Some(s)) => Some(s.key.clone()),
        (Some(_), None) => {
            return Err(TrainError::Config(
                "probe: the policy takes a state input but its norm_stats.json names none".into(),
            ))
        }
    };
    let mut env_dim = 0;
    let mut adim = 0;
    for ep in 0..ds.num_episodes() {
        let meta = ds.episode(ep).clone();
        let env = ds.episode_values(ep, env_key)?;
        env_dim = env.len() / meta.length.max(1);
        let acts = ds.episode_values(ep, &action_key)?;
        adim = acts.len() / meta.length.max(1);
        for t in (0..meta.length).step_by(every.max(1)) {
            fr.episode.push(ep);
            cache.extend_frame(meta.from + t, &mut fr.features);
            for c in &extra {
                c.extend_frame(meta.from + t, &mut fr.features);
            }
            if let Some(k) = &image_key {
                let im = ds.frame(ep, t, k)?;
                fr.frame_hw = (im.height, im.width);
                fr.pixels.extend_from_slice(&im.data);
            }
            fr.instructions.push(ds.instruction(ep, t)?.to_string());
            fr.env.extend_from_slice(&env[t * env_dim..(t + 1) * env_dim]);
            let (c, m) = wog_data::sample::action_chunk(acts, adim, t, horizon);
            fr.chunks.extend(c);
            fr.mask.extend(m.iter().map(|&b| b as u8 as f32));
            if let Some(k) = &state_key {
                let mut row = wog_data::sample::feature_row(&ds, "probe", ep, t, k)?;
                norm.expect("checked above").normalise_state(&mut row)?;
                fr.state.extend(row);
            }
        }
    }
    let n = fr.episode.len();
    if n < 8 || ds.num_episodes() < 2 {
        return Err(TrainError::Probe(format!("{} has too few episodes/frames ({n})", dataset.display())));
    }
    if let Some(bad) = targets.iter().find(|t| t.to > env_dim) {
        return Err(TrainError::Probe(format!(
            "target {} [{}, {}) is past {env_key}'s {env_dim} dims",
            bad.name, bad.from, bad.to
        )));
    }
    let _guard = wog_nn::no_grad_guard();
    let device = policy.device();
    let (p, d) = (policy.vlm.num_image_tokens(), policy.vlm.vision_dim());
    let feats = Tensor::from_slice(&fr.features).view([n as i64, cameras * p, d]);
    let env = Tensor::from_slice(&fr.env).view([n as i64, env_dim as i64]).to_kind(Kind::Double);
    // z and sampled chunks, in batches.
    let mut zs = Vec::new();
    // The keypoint tower's coordinates and the state decoder's predictions, when the policy has them.
    let (mut kps, mut decoded) = (Vec::new(), Vec::new());
    let mut samples = Vec::new();
    for start in (0..n).step_by(64) {
        let len = 64.min(n - start);
        let f = feats.narrow(0, start as i64, len as i64).to_device(device);
        let instr = &fr.instructions[start..start + len];
        let pixels = match image_key {
            Some(_) => {
                let (h, w) = (fr.frame_hw.0 as i64, fr.frame_hw.1 as i64);
                let px = &fr.pixels[start * (h * w * 3) as usize..(start + len) * (h * w * 3) as usize];
                Some(policy.prepare_images(&Tensor::from_slice(px).view([len as i64, h, w, 3]))?)
            }
            None => None,
        };
        let out = policy.vlm.forward_features(&f, pixels.as_ref(), instr, policy.cfg.predictor.last_k)?;
        if norm.is_some() {
            let state = policy.cfg.head.state_dim.map(|d| {
                Tensor::from_slice(&fr.state[start * d as usize..(start + len) * d as usize])
                    .view([len as i64, d])
                    .to_device(device)
            });
            let cond = policy.conditions(&out, state.as_ref(), None);
            let seeds: Vec<u64> = (start..start + len).map(|i| seed.wrapping_add(i as u64)).collect();
            let noise = policy.chunk_noise(&seeds);
            samples.push(
                policy.head.sample_from(&cond, &noise, policy.cfg.head.sample_steps).to_device(wog_nn::Device::Cpu),
            );
        }
        let cpu = |t: &Tensor| t.to_kind(Kind::Double).to_device(wog_nn::Device::Cpu);
        if let Some(k) = &out.keypoints {
            kps.push(cpu(k));
        }
        if let Some(d) = &policy.state_decoder {
            decoded.push(cpu(&d.forward(&out)));
        }
        zs.push(cpu(&out.z));
    }
    let z = Tensor::cat(&zs, 0);
    let fit: Vec<bool> = fr.episode.iter().map(|&e| e % 2 == 0).collect();
    // Each camera's grid pooled on its own, cameras side by side: [n, c·p, d] -> [n, c·g²·d].
    let pooled = |f: &Tensor, g: i64| -> Result<Tensor> {
        let c = f.size()[1] / p;
        let grids = wog_nn::layers::pool_token_grid(&f.reshape([n as i64 * c, p, d]), g)?;
        Ok(grids.reshape([n as i64, -1]).to_kind(Kind::Double))
    };
    let mut inputs: Vec<(String, Tensor)> = vec![
        ("constant".into(), Tensor::zeros([n as i64, 0], (Kind::Double, wog_nn::Device::Cpu))),
        ("dino-mean".into(), feats.view([n as i64, cameras, p, d]).mean_dim([1, 2].as_slice(), false, Kind::Double)),
        ("dino-3x3".into(), pooled(&feats, 3)?),
        ("dino-5x5".into(), pooled(&feats, 5)?),
        ("dino-all".into(), feats.reshape([n as i64, -1]).to_kind(Kind::Double)),
    ];
    if cameras > 1 {
        // What each camera alone carries (camera 0 is observation.image, then the extra keys in order).
        let main_key = wog_data::SampleSpec::default().image_key;
        let names = std::iter::once(main_key.as_str()).chain(extra_image_keys.iter().map(String::as_str));
        for (k, name) in names.enumerate() {
            inputs.push((format!("dino-3x3 {name}"), pooled(&feats.narrow(1, k as i64 * p, p), 3)?));
        }
    }
    inputs.push(("z".into(), z));
    let inputs = inputs
        .into_iter()
        .chain((!kps.is_empty()).then(|| ("keypoints".to_string(), Tensor::cat(&kps, 0))))
        .chain((!decoded.is_empty()).then(|| ("state decoder".to_string(), Tensor::cat(&decoded, 0))));
    let mut rows = Vec::new();
    for (name, x) in inputs {
        let mut r2 = Vec::new();
        for t in targets {
            let y = env.narrow(1, t.from as i64, (t.to - t.from) as i64);
            r2.push((t.name.clone(), ridge_r2(&x, &y, &fit)?));
        }
        // The same within each task: over several tasks a target that sits in task-specific places (the goal)
        // is scored high by any input that knows the task, found or not.
        for t in targets {
            let y = env.narrow(1, t.from as i64, (t.to - t.from) as i64);
            r2.push((format!("{}, per task", t.name), ridge_r2_within(&x, &y, &fit, &fr.instructions, &fr.episode)?));
        }
        rows.push(ProbeRow { input: name, dim: x.size()[1] as usize, r2 });
    }
    let actions = match norm {
        Some(norm) => {
            let mut pred: Vec<f32> = Vec::with_capacity(n * horizon * adim);
            for s in &samples {
                pred.extend(
                    Vec::<f32>::try_from(s.to_kind(Kind::Float).flatten(0, -1)).map_err(wog_nn::NnError::from)?,
                );
            }
            norm.unnormalise(&mut pred)?;
            Some(action_error(&pred, &fr.chunks, &fr.mask, horizon, adim))
        }
        None => None,
    };
    Ok(ProbeReport { dataset: dataset.display().to_string(), episodes: ds.num_episodes(), frames: n, rows, actions })
}

/// Open-loop error of `pred` against `expert` ([n, horizon, dim], robot units; predictions clipped to the
/// action bounds [-1, 1] as the environment clips them), beside the per-step mean expert chunk.
fn action_error(pred: &[f32], expert: &[f32], mask: &[f32], horizon: usize, dim: usize) -> ActionError {
    let n = mask.len() / horizon;
    let mut mean = vec![0f64; horizon * dim];
    let mut cnt = vec![0f64; horizon];
    for i in 0..n {
        for k in 0..horizon {
            let m = mask[i * horizon + k] as f64;
            cnt[k] += m;
            for j in 0..dim {
                mean[k * dim + j] += m * expert[(i * horizon + k) * dim + j] as f64;
            }
        }
    }
    for k in 0..horizon {
        for j in 0..dim {
            mean[k * dim + j] /= cnt[k].max(1.0);
        }
    }
    let mse = |steps: usize, guess: &dyn Fn(usize, usize, usize) -> f64| {
        let (mut s, mut w) = (0.0, 0.0);
        for i in 0..n {
            for k in 0..steps {
                let m = mask[i * horizon + k] as f64;
                for j in 0..dim {
                    let e = guess(i, k, j) - expert[(i * horizon + k) * dim + j] as f64;
                    s += m * e * e;
                    w += m;
                }
            }
        }
        s / w.max(1.0)
    };
    let policy = |i: usize, k: usize, j: usize| (pred[(i * horizon + k) * dim + j] as f64).clamp(-1.0, 1.0);
    let avg = |_: usize, k: usize, j: usize| mean[k * dim + j];
    let h8 = horizon.min(8);
    ActionError {
        policy_mse: mse(horizon, &policy),
        mean_chunk_mse: mse(horizon, &avg),
        policy_mse_first8: mse(h8, &policy),
        mean_chunk_mse_first8: mse(h8, &avg),
    }
}

/// Ridge regression of `y` [n, k] on `x` [n, d] (both standardised on the fit rows), fitted on rows where
/// `fit` is true and scored on the others: R² averaged over y's columns (columns constant on the fit rows are
/// skipped). λ is chosen from a grid by 2-fold cross-validation inside the fit rows. d = 0 scores the fit
/// mean (R² ≈ 0 up to the split's shift).
pub fn ridge_r2(x: &Tensor, y: &Tensor, fit: &[bool]) -> Result<f64> {
    let (fi, ti) = (rows_where(fit, true), rows_where(fit, false));
    let (xf, yf) = (x.index_select(0, &fi), y.index_select(0, &fi));
    let (xt, yt) = (x.index_select(0, &ti), y.index_select(0, &ti));
    // 2-fold split of the fit rows for λ.
    let nf = xf.size()[0];
    let half: Vec<bool> = (0..nf).map(|i| i < nf / 2).collect();
    let lambdas = [1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0];
    let mut best = (f64::NEG_INFINITY, 1.0);
    if x.size()[1] > 0 {
        for &l in &lambdas {
            let a = fit_score(&xf, &yf, &half, l, false)?;
            let b = fit_score(&xf, &yf, &half, l, true)?;
            let s = 0.5 * (a + b);
            if s > best.0 {
                best = (s, l);
            }
        }
    }
    score(&xf, &yf, &xt, &yt, best.1)
}

/// Episodes a task needs on each side of the split for its within-task R²: a target that is constant within an
/// episode (the goal) takes only as many values as there are episodes, and a ridge fitted on a few of them scores
/// nothing but noise (4 held-out demos a task, 2 + 2: even the constant input scored −81).
pub const MIN_EPISODES_PER_SIDE: usize = 8;

/// [`ridge_r2`] within each group of rows (a task: one instruction), averaged over the groups whose target varies
/// and that have at least [`MIN_EPISODES_PER_SIDE`] episodes (`episodes[i]`: row i's) on both sides of the split;
/// NaN when none has.
pub fn ridge_r2_within(x: &Tensor, y: &Tensor, fit: &[bool], groups: &[String], episodes: &[usize]) -> Result<f64> {
    let mut names: Vec<&String> = groups.iter().collect();
    names.sort();
    names.dedup();
    let (mut sum, mut count) = (0.0, 0usize);
    for g in names {
        let rows: Vec<i64> = (0..groups.len()).filter(|&i| &groups[i] == g).map(|i| i as i64).collect();
        let f: Vec<bool> = rows.iter().map(|&i| fit[i as usize]).collect();
        let side = |want: bool| {
            let mut e: Vec<usize> =
                rows.iter().filter(|&&i| fit[i as usize] == want).map(|&i| episodes[i as usize]).collect();
            e.sort_unstable();
            e.dedup();
            e.len()
        };
        if side(true) < MIN_EPISODES_PER_SIDE || side(false) < MIN_EPISODES_PER_SIDE {
            continue;
        }
        let idx = Tensor::from_slice(&rows);
        let r = ridge_r2(&x.index_select(0, &idx), &y.index_select(0, &idx), &f)?;
        if r.is_finite() {
            sum += r;
            count += 1;
        }
    }
    Ok(if count == 0 { f64::NAN } else { sum / count as f64 })
}

/// Indices of the rows where `mask` equals `want`, as an index tensor.
fn rows_where(mask: &[bool], want: bool) -> Tensor {
    let v: Vec<i64> = mask.iter().enumerate().filter(|(_, &m)| m == want).map(|(i, _)| i as i64).collect();
    Tensor::from_slice(&v)
}

fn fit_score(x: &Tensor, y: &Tensor, half: &[bool], lambda: f64, swap: bool) -> Result<f64> {
    let (a, b) = (rows_where(half, !swap), rows_where(half, swap));
    score(&x.index_select(0, &a), &y.index_select(0, &a), &x.index_select(0, &b), &y.index_select(0, &b), lambda)
}

/// Fits on (xf, yf) with ridge `lambda` (relative to the number of fit rows) and returns R² on (xt, yt).
fn score(xf: &Tensor, yf: &Tensor, xt: &Tensor, yt: &Tensor, lambda: f64) -> Result<f64> {
    let (n, d) = (xf.size()[0], xf.size()[1]);
    let ym = yf.mean_dim(0, true, Kind::Double);
    let ys = yf.std_dim(0, true, true);
    let keep: Vec<i64> = Vec::<f64>::try_from(ys.flatten(0, -1))
        .map_err(wog_nn::NnError::from)?
        .iter()
        .enumerate()
        .filter(|(_, &s)| s > 1e-9)
        .map(|(i, _)| i as i64)
        .collect();
    if keep.is_empty() {
        return Ok(f64::NAN);
    }
    let cols = Tensor::from_slice(&keep);
    let pred = if d == 0 {
        ym.expand([xt.size()[0], -1], false)
    } else {
        let xm = xf.mean_dim(0, true, Kind::Double);
        let xs = xf.std_dim(0, true, true).clamp_min(1e-6);
        let a = (xf - &xm) / &xs;
        let at = (xt - &xm) / &xs;
        let yc = yf - &ym;
        let l = lambda * n as f64;
        let w = if d <= n {
            let g = a.transpose(0, 1).matmul(&a) + Tensor::eye(d, (Kind::Double, a.device())) * l;
            Tensor::linalg_solve(&g, &a.transpose(0, 1).matmul(&yc), true)
        } else {
            let k = a.matmul(&a.transpose(0, 1)) + Tensor::eye(n, (Kind::Double, a.device())) * l;
            a.transpose(0, 1).matmul(&Tensor::linalg_solve(&k, &yc, true))
        };
        at.matmul(&w) + &ym
    };
    let (p, t) = (pred.index_select(1, &cols), yt.index_select(1, &cols));
    let ss_res = (&t - &p).pow_tensor_scalar(2).sum_dim_intlist(0, false, Kind::Double);
    let ss_tot = (&t - t.mean_dim(0, true, Kind::Double)).pow_tensor_scalar(2).sum_dim_intlist(0, false, Kind::Double);
    let frac: Tensor = ss_res / ss_tot.clamp_min(1e-12);
    let r2 = (frac.neg() + 1.0).mean(Kind::Double);
    Ok(f64::try_from(r2).map_err(wog_nn::NnError::from)?)
}

/// The report as a markdown table (one row per input, one column per target) plus the action error.
pub fn markdown(r: &ProbeReport) -> String {
    let mut s = format!(
        "probe on {} ({} episodes, {} frames; ridge fit on even episodes, R² on odd)\n\n| input | dim |",
        r.dataset, r.episodes, r.frames
    );
    let names: Vec<&str> =
        r.rows.first().map(|row| row.r2.iter().map(|(n, _)| n.as_str()).collect()).unwrap_or_default();
    for n in &names {
        s.push_str(&format!(" R² {n} |"));
    }
    s.push_str("\n|---|---:|");
    s.push_str(&"---:|".repeat(names.len()));
    s.push('\n');
    for row in &r.rows {
        s.push_str(&format!("| {} | {} |", row.input, row.dim));
        for (_, v) in &row.r2 {
            s.push_str(&if v.is_nan() { " – |".to_string() } else { format!(" {v:.3} |") });
        }
        s.push('\n');
    }
    if r.rows.iter().any(|row| row.r2.iter().any(|(_, v)| v.is_nan())) {
        s.push_str(&format!(
            "
–: no task has {MIN_EPISODES_PER_SIDE} episodes on each side of the split (per task), or the target is constant\n"
        ));
    }
    if let Some(a) = &r.actions {
        s.push_str(&format!(
            "\nopen-loop action MSE (robot units): policy {:.4} (first 8 steps {:.4}) vs mean chunk {:.4} ({:.4})\n",
            a.policy_mse, a.policy_mse_first8, a.mean_chunk_mse, a.mean_chunk_mse_first8
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::{ridge_r2, ridge_r2_within};
    use wog_nn::{Device, Kind, Tensor};

    #[test]
    fn ridge_r2_is_near_one_for_a_linear_target_and_near_zero_for_noise() {
        wog_nn::manual_seed(0);
        let o = (Kind::Double, Device::Cpu);
        let x = Tensor::randn([400, 20], o);
        let w = Tensor::randn([20, 3], o);
        let y = x.matmul(&w) + Tensor::randn([400, 3], o) * 0.01;
        let fit: Vec<bool> = (0..400).map(|i| i % 2 == 0).collect();
        assert!(ridge_r2(&x, &y, &fit).unwrap() > 0.99);
        let noise = Tensor::randn([400, 3], o);
        assert!(ridge_r2(&x, &noise, &fit).unwrap() < 0.05);
        // No input: the fit half's mean, R² ≈ 0.
        let none = Tensor::zeros([400, 0], o);
        assert!(ridge_r2(&none, &y, &fit).unwrap().abs() < 0.05);
    }

    #[test]
    fn the_per_task_r2_does_not_credit_an_input_that_only_knows_the_task() {
        wog_nn::manual_seed(1);
        let o = (Kind::Double, Device::Cpu);
        let n = 400;
        // Four tasks; the target sits at a task-specific offset plus a within-task part that `signal` carries.
        let task = Tensor::arange(n, (Kind::Int64, Device::Cpu)).remainder(4);
        let groups: Vec<String> = Vec::<i64>::try_from(&task).unwrap().iter().map(|t| format!("task {t}")).collect();
        let signal = Tensor::randn([n, 1], o);
        let y = task.to_kind(Kind::Double).unsqueeze(1) * 10.0 + &signal;
        let knows_task = Tensor::one_hot(&task, 4).to_kind(Kind::Double);
        let fit: Vec<bool> = (0..n).map(|i| (i / 4) % 2 == 0).collect();
        let episodes: Vec<usize> = (0..n as usize).collect();
        assert!(ridge_r2(&knows_task, &y, &fit).unwrap() > 0.95, "over all rows the task alone explains it");
        assert!(
            ridge_r2_within(&knows_task, &y, &fit, &groups, &episodes).unwrap().abs() < 0.1,
            "within a task it explains nothing"
        );
        let both = Tensor::cat(&[knows_task, signal], 1);
        assert!(ridge_r2_within(&both, &y, &fit, &groups, &episodes).unwrap() > 0.95, "the within-task part is found");
        // Too few episodes a task on a side: no score rather than a noisy one.
        let few: Vec<usize> = (0..n as usize).map(|i| i % 28).collect();
        assert!(ridge_r2_within(&both, &y, &fit, &groups, &few).unwrap().is_nan());
    }
}
