//! Multi-process tests over Gloo on 127.0.0.1: the test binary re-invokes itself (the ignored
//! `rank_entry` test) as each rank, with `WOG_DIST_TEST_ROLE` saying what to do.
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use wog_dist::{
    broadcast_parameters, launch_local_with, shard_indices, DistError, GradBucketer, LaunchOptions, ProcessGroup,
    Reduce,
};
use wog_nn::layers::{Activation, LayerNorm, Mlp};
use wog_nn::{Device, Kind, Tensor, VarStore};

const ROLE: &str = "WOG_DIST_TEST_ROLE";
const OUT: &str = "WOG_DIST_TEST_OUT";
const CHILD_ARGS: [&str; 5] = ["rank_entry", "--exact", "--nocapture", "--ignored", "--test-threads=1"];

fn out_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("wog-dist-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn launch(role: &str, nproc: usize, out: &Path, timeout_s: u64) -> wog_dist::Result<std::process::ExitStatus> {
    let mut opts = LaunchOptions::new(nproc);
    opts.timeout = Some(Duration::from_secs(timeout_s));
    opts.env = vec![
        (ROLE.into(), role.into()),
        (OUT.into(), out.display().to_string()),
        ("WOG_DIST_TIMEOUT_S".into(), "10".into()),
        ("OMP_NUM_THREADS".into(), "1".into()),
    ];
    launch_local_with(&opts, std::env::current_exe().unwrap(), &CHILD_ARGS)
}

fn vals(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(&t.to_kind(Kind::Float).reshape([-1])).unwrap()
}

// ---------------------------------------------------------------- the model both sides train

const IN: i64 = 6;
const HID: i64 = 16;
const OUT_DIM: i64 = 3;
const B: i64 = 4;
const K: i64 = 4;
const LR_SGD: f64 = 0.1;

struct Model {
    vs: VarStore,
    norm: LayerNorm,
    mlp: Mlp,
}

impl Model {
    fn new(seed: u64) -> Self {
        wog_nn::manual_seed(seed);
        let vs = VarStore::new(Device::Cpu);
        let root = vs.root();
        let norm = LayerNorm::new(&root / "norm", IN, 1e-5);
        let mlp = Mlp::named(&root / "mlp", "fc1", "fc2", IN, HID, OUT_DIM, Activation::Gelu);
        Self { vs, norm, mlp }
    }

    fn params(&self) -> Vec<Tensor> {
        self.vs.trainable_variables()
    }

    /// Mean squared error of the batch `rows` of the data set.
    fn loss(&self, x: &Tensor, y: &Tensor, rows: &[usize]) -> Tensor {
        let idx = Tensor::from_slice(&rows.iter().map(|&r| r as i64).collect::<Vec<_>>());
        let pred = self.mlp.forward(&self.norm.forward(&x.index_select(0, &idx)));
        (pred - y.index_select(0, &idx)).square().mean(Kind::Float)
    }
}

/// The stream: 2·B·K samples, identical on every rank (seeded).
fn data() -> (Tensor, Tensor) {
    wog_nn::manual_seed(1234);
    let x = Tensor::randn([2 * B * K, IN], (Kind::Float, Device::Cpu));
    let w = Tensor::randn([IN, OUT_DIM], (Kind::Float, Device::Cpu));
    let y = x.matmul(&w).sin();
    (x, y)
}

fn sgd(params: &[Tensor], lr: f64) {
    let _g = wog_nn::no_grad_guard();
    for p in params {
        let _ = p.shallow_clone().g_sub_(&(p.grad() * lr));
    }
}

fn zero_grads(params: &[Tensor]) {
    for p in params {
        let mut g = p.grad();
        if g.defined() {
            let _ = g.zero_();
        }
    }
}

/// One rank of `world` (or the single-process reference when `pg` is the one-rank group): K SGD steps with
/// bucketed gradient averaging. Returns the final flat weights. (The trainer's ZeRO-1 AdamW, the project's one
/// sharded optimizer, is tested through the trainer: wog-train's tests/dist.rs.)
fn train(pg: &ProcessGroup) -> Vec<f32> {
    let (x, y) = data();
    // Every rank starts from different random weights: broadcast_parameters must make them rank 0's.
    let model = Model::new(7 + pg.rank() as u64);
    let params = model.params();
    broadcast_parameters(pg, &params).unwrap();
    let stream_len = (2 * B * K) as usize;
    let mine = shard_indices(stream_len, pg.rank(), pg.world_size());
    let per_rank = (2 * B) as usize / pg.world_size();
    // A tiny bucket size so the gradients travel in several buckets.
    let mut bucketer = GradBucketer::new(&params, 0.0005).unwrap();
    assert!(pg.world_size() == 1 || bucketer.num_buckets() > 1);
    let batch = |k: usize| mine[k * per_rank..(k + 1) * per_rank].to_vec();
    for k in 0..K as usize {
        zero_grads(&params);
        model.loss(&x, &y, &batch(k)).backward();
        bucketer.all_reduce(pg).unwrap();
        sgd(&params, LR_SGD);
    }
    params.iter().flat_map(vals).collect()
}

fn write_f32(path: &Path, v: &[f32]) {
    let bytes: Vec<u8> = v.iter().flat_map(|f| f.to_le_bytes()).collect();
    std::fs::write(path, bytes).unwrap();
}

fn read_f32(path: &Path) -> Vec<f32> {
    let b = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

// ---------------------------------------------------------------- what each rank runs

fn role_collectives(pg: &ProcessGroup) {
    let r = pg.rank() as f32;
    assert_eq!(pg.world_size(), 2);
    let t = Tensor::from_slice(&[r + 1.0, 2.0 * (r + 1.0)]);
    pg.all_reduce(&t, Reduce::Sum).unwrap();
    assert_eq!(vals(&t), vec![3.0, 6.0]);
    let t = Tensor::from_slice(&[r + 1.0, 10.0 * r]).reshape([1, 2]);
    pg.all_reduce(&t, Reduce::Avg).unwrap();
    assert_eq!(vals(&t), vec![1.5, 5.0]);
    let t = Tensor::from_slice(&[r, -r]);
    pg.all_reduce(&t, Reduce::Max).unwrap();
    assert_eq!(vals(&t), vec![1.0, 0.0]);
    let t = Tensor::full([3, 2], r as f64 + 5.0, (Kind::Float, Device::Cpu));
    pg.broadcast(&t, 1).unwrap();
    assert_eq!(vals(&t), vec![6.0; 6]);
    let parts = pg.all_gather(&Tensor::from_slice(&[10.0 * r, 10.0 * r + 1.0])).unwrap();
    assert_eq!(parts.iter().map(vals).collect::<Vec<_>>(), vec![vec![0.0, 1.0], vec![10.0, 11.0]]);
    let big = Tensor::ones([1 << 20], (Kind::Float, Device::Cpu)) * (r as f64 + 1.0);
    pg.all_reduce(&big, Reduce::Sum).unwrap();
    assert_eq!(big.sum(Kind::Float).double_value(&[]), 3.0 * (1 << 20) as f64);
    let err = pg.all_reduce(&Tensor::from_slice(&[1i64, 2]), Reduce::Avg).unwrap_err();
    assert!(err.to_string().contains("float"), "{err}");
    pg.barrier().unwrap();
    println!("collectives ok on rank {}", pg.rank());
}

fn role_die(pg: &ProcessGroup, hang: bool) {
    pg.barrier().unwrap();
    if pg.rank() == 1 {
        eprintln!("rank 1 exits on purpose");
        std::process::exit(7);
    }
    if hang {
        // A rank busy with a long local computation: only the launcher can stop it.
        std::thread::sleep(Duration::from_secs(60));
        std::process::exit(0);
    }
    let t = Tensor::ones([1024], (Kind::Float, Device::Cpu));
    for _ in 0..1000 {
        if let Err(e) = pg.all_reduce(&t, Reduce::Sum) {
            eprintln!("rank 0 error: {e}");
            std::process::exit(3);
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    eprintln!("rank 0: all-reduce with a dead peer kept succeeding");
    std::process::exit(0);
}

#[test]
#[ignore = "run by the multi-process tests as each rank"]
fn rank_entry() {
    let Ok(role) = std::env::var(ROLE) else { return };
    let pg = ProcessGroup::from_env().unwrap();
    match role.as_str() {
        "collectives" => role_collectives(&pg),
        "train" => {
            let w = train(&pg);
            let out = PathBuf::from(std::env::var(OUT).unwrap());
            write_f32(&out.join(format!("rank{}.f32", pg.rank())), &w);
        }
        "die" => role_die(&pg, false),
        "die_hang" => role_die(&pg, true),
        other => panic!("unknown role {other}"),
    }
}

// ---------------------------------------------------------------- the tests

#[test]
fn two_ranks_all_reduce_broadcast_gather() {
    let out = out_dir("collectives");
    let st = launch("collectives", 2, &out, 60).unwrap();
    assert!(st.success());
}

#[test]
fn two_ranks_batch_b_equal_one_rank_batch_2b() {
    let out = out_dir("train");
    launch("train", 2, &out, 60).unwrap();
    let r0 = read_f32(&out.join("rank0.f32"));
    let r1 = read_f32(&out.join("rank1.f32"));
    assert_eq!(r0, r1, "ranks ended with different weights");
    // The reference starts from rank 0's seed (7) and steps on the full batch of 2B.
    let reference = train(&ProcessGroup::single());
    assert_eq!(reference.len(), r0.len());
    let start = Model::new(7).params().iter().flat_map(vals).collect::<Vec<_>>();
    let moved = start.iter().zip(&reference).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    assert!(moved > 1e-2, "training did not move the weights ({moved})");
    let diff = r0.iter().zip(&reference).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    assert!(diff < 2e-5, "2 ranks x B differ from 1 rank x 2B by {diff}");
}

#[test]
fn a_dead_rank_makes_the_survivor_fail_not_hang() {
    // Started by hand (no launcher that would kill rank 0): rank 0 must notice by itself.
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let start = Instant::now();
    let mut kids: Vec<_> = (0..2)
        .map(|rank| {
            Command::new(std::env::current_exe().unwrap())
                .args(CHILD_ARGS)
                .env(ROLE, "die")
                .env("RANK", rank.to_string())
                .env("WORLD_SIZE", "2")
                .env("MASTER_ADDR", "127.0.0.1")
                .env("MASTER_PORT", port.to_string())
                .env("WOG_DIST_TIMEOUT_S", "5")
                .env("OMP_NUM_THREADS", "1")
                .stdout(Stdio::null())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    let r1 = kids.pop().unwrap().wait_with_output().unwrap();
    assert_eq!(r1.status.code(), Some(7));
    let r0 = kids.pop().unwrap().wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&r0.stderr);
    assert_eq!(r0.status.code(), Some(3), "rank 0 stderr: {err}");
    assert!(err.contains("rank 0 error: c10d all_reduce"), "rank 0 stderr: {err}");
    assert!(start.elapsed() < Duration::from_secs(30), "took {:?}", start.elapsed());
}

#[test]
fn launcher_kills_the_others_and_names_the_dead_rank() {
    let out = out_dir("die");
    let start = Instant::now();
    let err = launch("die_hang", 2, &out, 50).unwrap_err();
    match &err {
        DistError::RankFailed { rank, world, status } => {
            assert_eq!((*rank, *world), (1, 2));
            assert_eq!(status, "exit code 7");
        }
        e => panic!("expected RankFailed, got {e}"),
    }
    assert_eq!(err.to_string(), "rank 1 of 2 failed: exit code 7");
    assert!(start.elapsed() < Duration::from_secs(20), "took {:?}", start.elapsed());
}

#[test]
fn from_env_names_the_bad_variable() {
    let run = |env: &[(&str, &str)]| {
        let mut c = Command::new(std::env::current_exe().unwrap());
        c.args(["from_env_child", "--exact", "--nocapture", "--ignored"]).env(ROLE, "env");
        for v in ["RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT", "WOG_DIST_BACKEND"] {
            c.env_remove(v);
        }
        c.envs(env.iter().copied());
        let o = c.output().unwrap();
        String::from_utf8_lossy(&o.stdout).to_string()
    };
    assert!(run(&[]).contains("ENV: single rank 0/1"));
    assert!(run(&[("WORLD_SIZE", "1")]).contains("ENV: single rank 0/1"));
    let base = [("WORLD_SIZE", "2"), ("RANK", "0")];
    assert!(run(&base).contains("ENV: environment variable MASTER_ADDR is not set"));
    let e = run(&[base[0], base[1], ("MASTER_ADDR", "127.0.0.1"), ("MASTER_PORT", "http")]);
    assert!(e.contains("ENV: environment variable MASTER_PORT `http` is not a TCP port"), "{e}");
    assert!(run(&[("WORLD_SIZE", "2"), ("RANK", "2")]).contains("ENV: environment variable RANK 2 is not below"));
    assert!(run(&[("WORLD_SIZE", "two")]).contains("ENV: environment variable WORLD_SIZE `two` is not"));
    let e = run(&[("WORLD_SIZE", "1"), ("WOG_DIST_BACKEND", "mpi")]);
    assert!(e.contains("ENV: environment variable WOG_DIST_BACKEND `mpi`: expected gloo or nccl"), "{e}");
    if !wog_dist::nccl_available() {
        let nccl =
            [base[0], base[1], ("MASTER_ADDR", "127.0.0.1"), ("MASTER_PORT", "29999"), ("WOG_DIST_BACKEND", "nccl")];
        assert!(run(&nccl).contains("ENV: backend nccl requested but this build of wog-dist has no NCCL"));
    }
}

#[test]
#[ignore = "run by from_env_names_the_bad_variable"]
fn from_env_child() {
    if std::env::var(ROLE).as_deref() != Ok("env") {
        return;
    }
    match ProcessGroup::from_env() {
        Ok(pg) => println!("ENV: single rank {}/{}", pg.rank(), pg.world_size()),
        Err(e) => println!("ENV: {e}"),
    }
}
