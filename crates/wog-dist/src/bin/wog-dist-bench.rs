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
/// Bytes of the ~20M-parameter CPU preset's f32 gradients.
const PRESET_PARAMS: usize = 20_000_000;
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
            let p = &root / format!("blocks.{i}");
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
    for (label, bytes, iters) in [
        ("1 MiB", MIB, 30),
        ("16 MiB", 16 * MIB, 10),
        ("64 MiB", 64 * MIB, 6),
        ("CPU preset, 20M f32 params (76.3 MiB)", PRESET_PARAMS * 4, 6),
    ] {
        let t = bench_all_reduce(&pg, bytes, iters)?;
        let algbw = bytes as f64 / t / 1e9;
        let n = pg.world_size() as f64;
        lines.push(format!("AR|{label}|{:.2}|{algbw:.2}|{:.2}", t * 1e3, algbw * 2.0 * (n - 1.0) / n));
    }
    let st = bench_steps(&pg)?;
    lines.push(format!("STEP|{}|{:.2}|{:.2}|{}", pg.world_size(), st.step * 1e3, st.reduce * 1e3, st.params));
    if pg.is_main() {
        let out = std::env::var("WOG_DIST_BENCH_OUT")?;
        std::fs::write(out, lines.join("\n"))?;
    }
    pg.barrier()?;
    Ok(())
}

fn driver(nproc: usize, out: PathBuf) -> Res<()> {
    let threads = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    wog_nn::set_num_threads(threads);
    eprintln!("1 rank, {threads} threads: step time");
    let one = bench_steps(&ProcessGroup::single())?;
    let tmp = std::env::temp_dir().join(format!("wog-dist-bench-{}.txt", std::process::id()));
    let mut opts = LaunchOptions::new(nproc);
    opts.env.push(("WOG_DIST_BENCH_OUT".into(), tmp.display().to_string()));
    opts.env.push(("WOG_DIST_BACKEND".into(), "gloo".into()));
    eprintln!("{nproc} ranks: all-reduce bandwidth and step time");
    let exe = std::env::current_exe()?;
    launch_local_with(&opts, &exe, &[] as &[&str])?;
    let text = std::fs::read_to_string(&tmp)?;
    let _ = std::fs::remove_file(&tmp);
    let omp = (threads / nproc).max(1);
    let mut md = String::new();
    md += "# wog-dist: c10d (Gloo) data parallelism on one machine\n\n";
    md += "Machine: 2-core CPU, no GPU. Date: 2026-12-13. Backend: libtorch 2.13 c10d ProcessGroupGloo over \
           127.0.0.1 (TCPStore rendezvous), through crates/wog-dist's C++ shim.\n\n";
    md += &format!(
        "Command: `cargo run --release -p wog-dist --bin wog-dist-bench -- --nproc {nproc} --out {}`\n\n",
        out.display()
    );
    md += &format!("## All-reduce (sum, f32, in place), {nproc} ranks, median\n\n");
    md += "| buffer | time (ms) | algbw (GB/s) | busbw (GB/s) |\n|---|---:|---:|---:|\n";
    let mut step_n = None;
    for line in text.lines() {
        let f: Vec<&str> = line.split('|').collect();
        match f.first() {
            Some(&"AR") => md += &format!("| {} | {} | {} | {} |\n", f[1], f[2], f[3], f[4]),
            Some(&"STEP") => step_n = Some((f[2].to_string(), f[3].to_string(), f[4].to_string())),
            _ => {}
        }
    }
    md += "\nalgbw = bytes / time; busbw = algbw x 2(n-1)/n (the ring-equivalent traffic per rank).\n\n";
    let (n_step, n_red, params) = step_n.ok_or("workers reported no step time")?;
    md += &format!(
        "## Step time: {BLOCKS} x (LayerNorm + MLP {DIM}-{HIDDEN}-{DIM}), {params} params, global batch {GLOBAL_BATCH}, \
         SGD, median of {STEPS} steps\n\n"
    );
    md += "| ranks | threads / rank | per-rank batch | step (ms) | of which gradient all-reduce (ms) | samples/s |\n";
    md += "|---:|---:|---:|---:|---:|---:|\n";
    md += &format!(
        "| 1 | {threads} | {GLOBAL_BATCH} | {:.2} | {:.2} (no-op) | {:.0} |\n",
        one.step * 1e3,
        one.reduce * 1e3,
        GLOBAL_BATCH as f64 / one.step
    );
    let n_ms: f64 = n_step.parse()?;
    md += &format!(
        "| {nproc} | {omp} | {} | {n_step} | {n_red} | {:.0} |\n",
        GLOBAL_BATCH / nproc as i64,
        GLOBAL_BATCH as f64 / (n_ms / 1e3)
    );
    md += "\nOn 2 cores, N ranks split the same cores (OMP_NUM_THREADS = cores / N), so data parallelism here \
           measures the overhead of the collectives, not a speed-up; the speed-up comes with one GPU or node per \
           rank (NCCL path, not measured: no GPU was lent to this task).\n";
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
