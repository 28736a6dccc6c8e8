//! wog-dist benchmark: c10d Gloo all-reduce bandwidth and data-parallel step time, 1 vs N local ranks.
//!
//! `wog-dist-bench [--nproc 2] [--out bench/results/dist.md]` measures the one-rank step time in-process,
//! then re-launches itself as N ranks through `launch_local` (which measure all-reduce bandwidth and the
//! N-rank step time), and writes a Markdown table.
use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

use wog_dist::{launch_local_with, GradBucketer, LaunchOptions, ProcessGroup, Reduce};
use wog_nn::layers::{Activation, LayerNorm, Mlp};
use wog_nn::{Device, Kind, Tensor, VarStore};

const MIB: usize = 1 << 20;
/// A ~20M-parameter CPU-sized policy's f32 gradients (no such preset exists yet; issue 7 defines it).
const PRESET_PARAMS: usize = 20_000_000;
/// The tiny preset's trainable parameters (`wog params --model configs/models/tiny.toml`): the gradient
/// buffer `wog train` all-reduces per step on the CPU preset that exists today.
const TINY_PARAMS: usize = 626_178;
const GLOBAL_BATCH: i64 = 64;
const DIM: i64 = 256;
const HIDDEN: i64 = 1024;
const BLOCKS: usize = 4;
const STEPS: usize = 12;
const WARMUP: usize = 3;

type Res<T> = Result<T, Box<dyn std::error::Error>>;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

/// Median seconds of an in-place all-reduce (sum) of `bytes` of f32.
fn bench_all_reduce(pg: &ProcessGroup, bytes: usize, iters: usize) -> Res<f64> {
    let t = Tensor::ones([(bytes / 4) as i64], (Kind::Float, Device::Cpu));
    for _ in 0..2 {
        pg.all_reduce(&t, Reduce::Sum)?;
    }
    let mut times = Vec::with_capacity(iters);
    for _ in 0..iters {
        pg.barrier()?;
        let s = Instant::now();
        pg.all_reduce(&t, Reduce::Sum)?;
        times.push(s.elapsed().as_secs_f64());
    }
    Ok(median(times))
}

struct StepTimes {
    step: f64,
    reduce: f64,
    params: usize,
}

/// Median step time of a small residual MLP stack (SGD), per-rank batch = GLOBAL_BATCH / world.
fn bench_steps(pg: &ProcessGroup) -> Res<StepTimes> {
    wog_nn::manual_seed(0);
    let vs = VarStore::new(Device::Cpu);
    let root = vs.root();
    let blocks: Vec<(LayerNorm, Mlp)> = (0..BLOCKS)
        .map(|i| {
            let p = &(&root / "blocks") / i;
            (LayerNorm::new(&p / "norm", DIM, 1e-5), Mlp::new(&p / "mlp", DIM, HIDDEN, Activation::Gelu))
        })
        .collect();
    let params = vs.trainable_variables();
    wog_dist::broadcast_parameters(pg, &params)?;
    let mut bucketer = GradBucketer::new(&params, 25.0)?;
    let b = GLOBAL_BATCH / pg.world_size() as i64;
    let (mut steps, mut reduces) = (Vec::new(), Vec::new());
    for i in 0..WARMUP + STEPS {
        let x = Tensor::randn([b, DIM], (Kind::Float, Device::Cpu));
        let s = Instant::now();
        for p in &params {
            let mut g = p.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
        let mut h = x.shallow_clone();
        for (n, m) in &blocks {
            h = &h + m.forward(&n.forward(&h));
        }
        h.square().mean(Kind::Float).backward();
        let r = Instant::now();
        bucketer.all_reduce(pg)?;
        let reduce = r.elapsed().as_secs_f64();
        wog_nn::no_grad(|| {
            for p in &params {
                let _ = p.shallow_clone().g_sub_(&(p.grad() * 1e-3));
            }
        });
        if i >= WARMUP {
            steps.push(s.elapsed().as_secs_f64());
            reduces.push(reduce);
        }
    }
    Ok(StepTimes { step: median(steps), reduce: median(reduces), params: params.iter().map(|p| p.numel()).sum() })
}

fn worker() -> Res<()> {
    let pg = ProcessGroup::from_env()?;
    let mut lines = Vec::new();
    if pg.world_size() > 1 {
        for (label, bytes, iters) in [
            ("tiny preset's trainable params, 626,178 f32 (2.39 MiB)", TINY_PARAMS * 4, 30),
            ("1 MiB", MIB, 30),
            ("16 MiB", 16 * MIB, 10),
            ("64 MiB", 64 * MIB, 6),
            ("20M f32 params, a CPU-sized policy (76.3 MiB)", PRESET_PARAMS * 4, 6),
        ] {
            let t = bench_all_reduce(&pg, bytes, iters)?;
            let algbw = bytes as f64 / t / 1e9;
            let n = pg.world_size() as f64;
            lines.push(format!("AR|{label}|{:.2}|{algbw:.2}|{:.2}", t * 1e3, algbw * 2.0 * (n - 1.0) / n));
        }
    }
    let st = bench_steps(&pg)?;
    let threads = std::env::var("OMP_NUM_THREADS").unwrap_or_default();
    lines.push(format!("STEP|{}|{threads}|{:.2}|{:.2}|{}", pg.world_size(), st.step * 1e3, st.reduce * 1e3, st.params));
    if pg.is_main() {
        let out = std::env::var("WOG_DIST_BENCH_OUT")?;
        std::fs::write(out, lines.join("\n"))?;
    }
    pg.barrier()?;
    Ok(())
}

/// Launches `nproc` ranks of this binary with `threads` intra-op threads each; returns their report lines.
fn run_ranks(nproc: usize, threads: usize) -> Res<String> {
    let tmp = std::env::temp_dir().join(format!("wog-dist-bench-{}-{nproc}-{threads}.txt", std::process::id()));
    let mut opts = LaunchOptions::new(nproc);
    opts.env.push(("WOG_DIST_BENCH_OUT".into(), tmp.display().to_string()));
    opts.env.push(("WOG_DIST_BACKEND".into(), "gloo".into()));
    opts.env.push(("OMP_NUM_THREADS".into(), threads.to_string()));
    eprintln!("{nproc} rank(s) x {threads} thread(s)");
    launch_local_with(&opts, std::env::current_exe()?, &[] as &[&str])?;
    let text = std::fs::read_to_string(&tmp)?;
    let _ = std::fs::remove_file(&tmp);
    Ok(text)
}

fn driver(nproc: usize, out: PathBuf) -> Res<()> {
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let load = load.split_whitespace().next().unwrap_or("?").to_string();
    let mut runs = Vec::new();
    let mut single_threads = vec![cores];
    if cores / nproc.max(1) != cores {
        single_threads.push((cores / nproc).max(1));
    }
    for t in single_threads {
        runs.push(run_ranks(1, t)?);
    }
    let multi = run_ranks(nproc, (cores / nproc).max(1))?;
    runs.push(multi.clone());
    let mut md = String::new();
    md += "# wog-dist: c10d (Gloo) data parallelism on one machine\n\n";
    md += &format!(
        "Machine: 2-core CPU, no GPU (load average {load} when the run started: other jobs shared the cores). \
         Date: 2026-12-13. Backend: libtorch 2.13 c10d ProcessGroupGloo over 127.0.0.1 (TCPStore rendezvous), \
         through crates/wog-dist's C++ shim; every configuration runs as separate processes under `launch_local`.\n\n"
    );
    md += &format!(
        "Command: `cargo run -p wog-dist --bin wog-dist-bench -- --nproc {nproc} --out {}` (dev profile: \
         dependencies at opt-level 3; the work is in libtorch)\n\n",
        out.display()
    );
    md += &format!("## All-reduce (sum, f32, in place), {nproc} ranks, median\n\n");
    md += "| buffer | time (ms) | algbw (GB/s) | busbw (GB/s) |\n|---|---:|---:|---:|\n";
    for line in multi.lines() {
        let f: Vec<&str> = line.split('|').collect();
        if f.first() == Some(&"AR") {
            md += &format!("| {} | {} | {} | {} |\n", f[1], f[2], f[3], f[4]);
        }
    }
    md += "\nalgbw = bytes / time; busbw = algbw x 2(n-1)/n (the ring-equivalent traffic per rank).\n\n";
    let mut table = String::new();
    let mut params = String::new();
    for text in &runs {
        for line in text.lines() {
            let f: Vec<&str> = line.split('|').collect();
            if f.first() == Some(&"STEP") {
                let (n, t, step, red) = (f[1], f[2], f[3], f[4]);
                params = f[5].to_string();
                let world: i64 = n.parse()?;
                let ms: f64 = step.parse()?;
                let red = if world == 1 { "0 (no-op)".to_string() } else { red.to_string() };
                table += &format!(
                    "| {n} | {t} | {} | {step} | {red} | {:.0} |\n",
                    GLOBAL_BATCH / world,
                    GLOBAL_BATCH as f64 / (ms / 1e3)
                );
            }
        }
    }
    md += &format!(
        "## Step time: {BLOCKS} x (LayerNorm + MLP {DIM}-{HIDDEN}-{DIM}) residual, {params} params, global batch \
         {GLOBAL_BATCH}, SGD, median of {STEPS} steps\n\n"
    );
    md += "| ranks | threads / rank | per-rank batch | step (ms) | of which gradient all-reduce (ms) | samples/s |\n";
    md += "|---:|---:|---:|---:|---:|---:|\n";
    md += &table;
    md += "\nOn 2 cores, N ranks share the same cores, so this measures the cost of the collectives, not a \
           speed-up; the speed-up comes with one GPU or node per rank (the NCCL path, not measured: no GPU was \
           lent to this task).\n";
    std::fs::create_dir_all(out.parent().unwrap_or(std::path::Path::new(".")))?;
    std::fs::File::create(&out)?.write_all(md.as_bytes())?;
    println!("{md}");
    Ok(())
}

fn main() {
    let result = if std::env::var_os("RANK").is_some() {
        worker()
    } else {
        let args: Vec<String> = std::env::args().skip(1).collect();
        let mut nproc = 2;
        let mut out = PathBuf::from("bench/results/dist.md");
        let mut i = 0;
        let mut parsed = Ok(());
        while i < args.len() {
            match (args[i].as_str(), args.get(i + 1)) {
                ("--nproc", Some(v)) => match v.parse() {
                    Ok(n) if n >= 1 => nproc = n,
                    _ => parsed = Err(format!("--nproc `{v}`: expected a positive integer")),
                },
                ("--out", Some(v)) => out = PathBuf::from(v),
                (a, _) => parsed = Err(format!("unknown argument `{a}`: expected --nproc N or --out FILE")),
            }
            i += 2;
        }
        match parsed {
            Ok(()) => driver(nproc, out),
            Err(e) => Err(e.into()),
        }
    };
    if let Err(e) = result {
        eprintln!("wog-dist-bench: {e}");
        std::process::exit(1);
    }
}
