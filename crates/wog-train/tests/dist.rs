//! Data-parallel `wog train` over c10d Gloo on 127.0.0.1, with real processes: the test binary re-invokes
//! itself (the ignored `rank_entry` test) as each rank through wog-dist's `launch_local`, so every run
//! (the one-rank references too) has libtorch's process-wide RNG to itself.
mod common;
use common::*;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use wog_train::data::{BatchSource, HostBatch};
use wog_train::synthetic::{SyntheticConfig, SyntheticSource};

const PRESET: &str = "WOG_TRAIN_TEST_PRESET";
const OUT: &str = "WOG_TRAIN_TEST_OUT";
const SETS: &str = "WOG_TRAIN_TEST_SETS";
const RESUME: &str = "WOG_TRAIN_TEST_RESUME";
const CHILD_ARGS: [&str; 5] = ["rank_entry", "--exact", "--nocapture", "--ignored", "--test-threads=1"];

fn rank_env(preset: &str, out: &Path, sets: &[&str], resume: bool) -> Vec<(String, String)> {
    vec![
        (PRESET.into(), preset.into()),
        (OUT.into(), out.display().to_string()),
        (SETS.into(), sets.join("\n")),
        (RESUME.into(), if resume { "1" } else { "0" }.into()),
        ("WOG_DIST_TIMEOUT_S".into(), "20".into()),
        ("OMP_NUM_THREADS".into(), "1".into()),
        ("WOG_NO_PROGRESS".into(), "1".into()),
    ]
}

/// `nproc` ranks of `wog train` on a preset (run.threads=1, eval off), killed after 90 s.
fn train(nproc: usize, preset: &str, out: &Path, sets: &[&str], resume: bool) {
    let mut opts = wog_dist::LaunchOptions::new(nproc);
    opts.timeout = Some(Duration::from_secs(90));
    opts.env = rank_env(preset, out, sets, resume);
    let st = wog_dist::launch_local_with(&opts, std::env::current_exe().unwrap(), &CHILD_ARGS)
        .unwrap_or_else(|e| panic!("{nproc}-rank {preset} run in {}: {e}", out.display()));
    assert!(st.success());
}

/// One rank: what `wog train --config configs/train/<preset>.toml --set …` does.
#[test]
#[ignore]
fn rank_entry() {
    let Ok(name) = std::env::var(PRESET) else { return };
    let out = PathBuf::from(std::env::var(OUT).unwrap());
    let sets = std::env::var(SETS).unwrap();
    let mut all: Vec<&str> = vec!["run.threads=1"];
    all.extend(sets.lines().filter(|l| !l.is_empty()));
    let cfg = preset(&name, &out, &all);
    let resume = std::env::var(RESUME).as_deref() == Ok("1");
    let r = wog_train::Trainer::new(cfg, resume).and_then(|mut t| t.run());
    if let Err(e) = r {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}

/// The weights (or optimizer state) of a run's latest checkpoint, by name.
fn tensors(run: &Path, file: &str) -> HashMap<String, Vec<f32>> {
    let ck = wog_policy::checkpoint::Checkpoint::open(run).unwrap();
    let f = wog_nn::io::SafetensorsFile::open(ck.dir.join(file)).unwrap();
    f.names()
        .into_iter()
        .map(|n| {
            let t = f.get(&n).unwrap().to_kind(wog_nn::Kind::Float).reshape([-1]);
            (n, Vec::<f32>::try_from(&t).unwrap())
        })
        .collect()
}

/// Largest |a − b| over every tensor (the names must match).
fn max_diff(a: &HashMap<String, Vec<f32>>, b: &HashMap<String, Vec<f32>>) -> f32 {
    assert_eq!(a.len(), b.len(), "different tensor sets");
    let mut worst = 0f32;
    for (n, x) in a {
        let y = &b[n];
        assert_eq!(x.len(), y.len(), "{n}");
        for (p, q) in x.iter().zip(y) {
            worst = worst.max((p - q).abs());
        }
    }
    worst
}

fn losses(run: &Path) -> Vec<f64> {
    wog_train::metrics::read(&run.join("metrics.jsonl")).unwrap().iter().filter_map(|r| r["loss"].as_f64()).collect()
}

fn state_step(run: &Path) -> (u64, u64) {
    let ck = wog_policy::checkpoint::Checkpoint::open(run).unwrap();
    (ck.state.step, ck.state.data_position)
}

/// Float tolerance of the weight comparisons across rank counts: gradients summed in another order
/// (two means of B averaged vs one mean of 2B) differ by a few ulps, and 6 AdamW steps at lr ≤ 1e-3 keep
/// the weights within this.
const TOL: f32 = 1e-5;

#[test]
fn two_ranks_batch_b_give_the_weights_of_one_rank_batch_2b() {
    let dir = tmp("dist-2b");
    // Stage II's condition loss alone (flow weight 0): the loss is a deterministic function of the samples,
    // so 1 rank x 8 and 2 ranks x 4 see exactly the same problem.
    let common = [
        "run.steps=6",
        "run.save_every=0",
        "objective.condition_loss=true",
        "objective.flow_weight=0",
        "run.eval_every=3",
        "run.eval_batches=2",
    ];
    let one = dir.join("one");
    train(1, "vanilla", &one, &[&common[..], &["batch.size=8"]].concat(), false);
    let two = dir.join("two");
    train(2, "vanilla", &two, &[&common[..], &["batch.size=4"]].concat(), false);
    let (w1, w2) = (tensors(&one, "model.safetensors"), tensors(&two, "model.safetensors"));
    let d = max_diff(&w1, &w2);
    eprintln!("1x8 vs 2x4: max |Δw| = {d:e}");
    assert!(d <= TOL, "weights differ by {d} > {TOL}");
    // Per-step losses (averaged over the ranks) agree too, and the run did train.
    let (l1, l2) = (losses(&one), losses(&two));
    eprintln!("losses 1x8 {l1:?}\n       2x4 {l2:?}");
    assert_eq!(l1.len(), 6);
    for (a, b) in l1.iter().zip(&l2) {
        assert!((a - b).abs() <= 1e-5 * a.abs().max(1.0), "losses {l1:?} vs {l2:?}");
    }
    assert!(l1[5] < l1[0], "the condition loss should fall: {l1:?}");
    // Held-out evaluation: each rank scores its shard of the held-out batches, averaged over the ranks, so
    // the condition cosine (deterministic given samples and weights) is the one-rank value.
    let evals = |run: &Path, key: &str| -> Vec<f64> {
        let rows = wog_train::metrics::read(&run.join("metrics.jsonl")).unwrap();
        rows.iter().filter_map(|r| r["eval"][key].as_f64()).collect()
    };
    for key in ["condition_cos_mean", "condition_cos_of_mean"] {
        let (e1, e2) = (evals(&one, key), evals(&two, key));
        assert_eq!(e1.len(), 2, "{key}: evaluations at steps 3 and 6: {e1:?}");
        for (a, b) in e1.iter().zip(&e2) {
            assert!((a - b).abs() <= 1e-5, "held-out {key} {e1:?} vs {e2:?}");
        }
    }
    // Positions count global samples: both consumed 6 x 8.
    assert_eq!(state_step(&one), (6, 48));
    assert_eq!(state_step(&two), (6, 48));
    // Only rank 0 wrote: one metrics line per step.
    assert_eq!(l2.len(), 6);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn flow_noise_accumulation_and_zero1_resume_match() {
    let dir = tmp("dist-zero");
    // Stage I with the flow loss (noise and τ drawn per global micro-batch): 2 ranks x 4 equal 1 rank x 4
    // with 2 accumulated micro-batches, sample for sample and draw for draw.
    let common = ["run.steps=6", "batch.size=4"];
    let acc = dir.join("acc");
    train(1, "stage1", &acc, &[&common[..], &["batch.accumulation=2", "run.save_every=0"]].concat(), false);
    let rep = dir.join("rep");
    train(2, "stage1", &rep, &[&common[..], &["run.save_every=0"]].concat(), false);
    let d = max_diff(&tensors(&acc, "model.safetensors"), &tensors(&rep, "model.safetensors"));
    eprintln!("1x4x2acc vs 2x4: max |Δw| = {d:e}");
    assert!(d <= TOL, "weights differ by {d} > {TOL}");
    // ZeRO-1, killed after 3 steps and resumed (each rank takes its share of the full saved state): the
    // same weights and the same full optimizer state as the replicated uninterrupted run, bit for bit.
    let zero = dir.join("zero");
    let zsets = [&common[..], &["batch.zero1=true", "run.save_every=3"]].concat();
    train(2, "stage1", &zero, &[&zsets[..], &["run.stop_after=3"]].concat(), false);
    assert_eq!(state_step(&zero), (3, 24));
    let opt3 = tensors(&zero, "optimizer.safetensors");
    assert!(opt3.keys().any(|k| k.starts_with("m.")) && opt3.values().all(|v| v.iter().all(|x| x.is_finite())));
    train(2, "stage1", &zero, &zsets, true);
    assert_eq!(state_step(&zero), (6, 48));
    let dw = max_diff(&tensors(&rep, "model.safetensors"), &tensors(&zero, "model.safetensors"));
    let dopt = max_diff(&tensors(&rep, "optimizer.safetensors"), &tensors(&zero, "optimizer.safetensors"));
    assert_eq!((dw, dopt), (0.0, 0.0), "ZeRO-1 + resume vs replicated: weights {dw}, optimizer state {dopt}");
    assert_eq!(losses(&zero), losses(&rep), "the resumed ZeRO-1 loss curve");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_dead_rank_makes_the_other_fail_with_a_clear_error() {
    let dir = tmp("dist-dead");
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let sets = ["run.steps=100000", "run.save_every=0", "batch.size=2"];
    let spawn = |rank: usize| {
        let mut c = Command::new(std::env::current_exe().unwrap());
        c.args(CHILD_ARGS)
            .envs(rank_env("vanilla", &dir, &sets, false))
            .env("RANK", rank.to_string())
            .env("LOCAL_RANK", rank.to_string())
            .env("WORLD_SIZE", "2")
            .env("MASTER_ADDR", "127.0.0.1")
            .env("MASTER_PORT", port.to_string())
            .stdout(Stdio::null())
            .stderr(Stdio::piped());
        c.spawn().unwrap()
    };
    let mut r0 = spawn(0);
    let mut r1 = spawn(1);
    // Let them train two steps together, then kill rank 1 (SIGKILL: no goodbye on the socket).
    let metrics = dir.join("metrics.jsonl");
    let t = Instant::now();
    while std::fs::read_to_string(&metrics).map(|s| s.lines().count()).unwrap_or(0) < 2 {
        assert!(t.elapsed() < Duration::from_secs(60), "the 2-rank run did not start");
        assert!(r0.try_wait().unwrap().is_none() && r1.try_wait().unwrap().is_none(), "a rank exited early");
        std::thread::sleep(Duration::from_millis(50));
    }
    r1.kill().unwrap();
    let _ = r1.wait();
    let killed = Instant::now();
    let status = loop {
        if let Some(st) = r0.try_wait().unwrap() {
            break st;
        }
        if killed.elapsed() > Duration::from_secs(45) {
            let _ = r0.kill();
            panic!("rank 0 still running 45 s after rank 1 died: it hangs");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut err = String::new();
    std::io::Read::read_to_string(r0.stderr.as_mut().unwrap(), &mut err).unwrap();
    eprintln!("rank 0 exited after {:.1} s with {status}", killed.elapsed().as_secs_f64());
    assert!(!status.success());
    let last = err.lines().rfind(|l| l.starts_with("error:")).unwrap_or_else(|| panic!("no error line in:\n{err}"));
    eprintln!("{last}");
    assert!(last.contains("rank 0 of 2") && last.contains("peer rank exited"), "{last}");
    let _ = std::fs::remove_dir_all(&dir);
}

// ---------------------------------------------------------------- shards, in process (no libtorch RNG)

fn synthetic() -> SyntheticSource {
    SyntheticSource::new(SyntheticConfig { no_action_frac: 0.3, episode_end_frac: 0.3, ..Default::default() }, 7, false)
}

/// The bytes of every field of a batch, row by row.
fn rows(b: &HostBatch) -> Vec<String> {
    (0..b.batch).map(|i| format!("{:?}", b.rows(i, 1))).collect()
}

/// A source that forwards `next_batch` only, so it shards with the trait's default `next_shard`.
struct Plain(SyntheticSource);

impl BatchSource for Plain {
    fn next_batch(&mut self, size: usize) -> wog_train::Result<HostBatch> {
        self.0.next_batch(size)
    }
    fn position(&self) -> u64 {
        self.0.position()
    }
    fn seek(&mut self, position: u64) -> wog_train::Result<()> {
        self.0.seek(position)
    }
    fn dataset_names(&self) -> Vec<String> {
        self.0.dataset_names()
    }
    fn held_out(&self) -> Option<Box<dyn BatchSource>> {
        None
    }
}

#[test]
fn rank_shards_are_disjoint_and_their_union_is_the_single_stream() {
    let (b, steps) = (3usize, 4usize);
    for world in [2usize, 3] {
        let mut single = synthetic();
        let mut own: Vec<SyntheticSource> = (0..world).map(|_| synthetic()).collect();
        let mut plain: Vec<Plain> = (0..world).map(|_| Plain(synthetic())).collect();
        for step in 0..steps {
            let stream = rows(&single.next_batch(b * world).unwrap());
            let mut union = Vec::new();
            for r in 0..world {
                let s = own[r].next_shard(b, r, world).unwrap();
                assert_eq!(s.batch, b);
                assert_eq!(own[r].position(), ((step + 1) * b * world) as u64, "positions count global samples");
                // The default (draw all, keep own rows) and the override (draw own rows only) agree.
                assert_eq!(rows(&plain[r].next_shard(b, r, world).unwrap()), rows(&s));
                union.extend(rows(&s));
            }
            // Rank r's rows are the stream's rows [r·b, (r+1)·b): disjoint, and together the whole stream.
            assert_eq!(union, stream, "world {world} step {step}");
        }
        // Resumable: seeking every rank to the global position continues each shard exactly.
        let pos = own[0].position();
        for r in 0..world {
            let next = rows(&own[r].next_shard(b, r, world).unwrap());
            let mut fresh = synthetic();
            fresh.seek(pos).unwrap();
            assert_eq!(rows(&fresh.next_shard(b, r, world).unwrap()), next);
        }
    }
}
