//! `wog`: the command-line edge of the framework (anyhow lives here only).

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use std::path::PathBuf;

mod bench;
mod dataset;
mod launch;
mod params;
mod plot;
mod quantize;
mod serve;

#[derive(Parser)]
#[command(name = "wog", version, about = "World Guidance VLA policies: train, evaluate, serve")]
struct Cli {
    /// Write the log to this file (appended) instead of the terminal, which then shows only the progress bars
    /// (training steps, samples/s, loss, ETA; hidden when `WOG_NO_PROGRESS` is set or stderr is not a terminal).
    #[arg(long, global = true, value_name = "FILE")]
    log: Option<PathBuf>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Train a preset (stage1, stage2, finetune, vanilla, ablations): one trainer, many configs.
    Train {
        #[arg(long)]
        config: PathBuf,
        /// Override any key: --set optim.lr=3e-4 --set run.steps=200
        #[arg(long = "set")]
        overrides: Vec<String>,
        /// Continue from the run's latest checkpoint, exactly.
        #[arg(long)]
        resume: bool,
        /// Print the resolved config and exit.
        #[arg(long)]
        print_config: bool,
        /// Train nothing: evaluate the policy (`run.init_from`) on the held-out split (`data.held_out_every`,
        /// or the synthetic task's held-out draws) and print the metrics as JSON: flow loss from z, flow loss
        /// with the true future conditions (stage I's upper bound), per-query condition cosine.
        #[arg(long)]
        eval_only: bool,
    },
    /// Render a run's metrics.jsonl (losses, lr, grad norm, condition cosine) to a PNG.
    Plot {
        /// Run folders (or their metrics.jsonl), drawn on one figure in one colour each.
        #[arg(required = true)]
        runs: Vec<PathBuf>,
        #[arg(long, default_value = "curves.png")]
        out: PathBuf,
        /// The figure's title (default: the run, its preset and its last step; or the runs' names).
        #[arg(long)]
        title: Option<String>,
    },
    /// Parameter counts of a model preset per module (analytic: paper-size presets are not allocated).
    Params {
        #[arg(long)]
        model: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Training-step and chunk-inference timing of a preset, f32 and bf16, beside the PyTorch reference.
    Bench {
        #[arg(long)]
        model: PathBuf,
        #[arg(long, default_value_t = 16)]
        batch: i64,
        #[arg(long, default_value_t = 20)]
        steps: usize,
        /// Also run bench/torch_reference.py in the same run and print the ratio.
        #[arg(long)]
        torch: bool,
        /// Append the markdown table to this file.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Dtypes to time, comma-separated: f32, bf16, int8 (--breakdown of a --checkpoint calibrated by
        /// `wog quantize`), auto (f32, plus bf16 where this machine runs it faster).
        #[arg(long, default_value = "auto")]
        dtypes: String,
        /// Time one batch-1 chunk by part (vision tower, projector + LM, conditions, DiT plan, each Euler step,
        /// the whole chunk) instead of the training step and chunk.
        #[arg(long)]
        breakdown: bool,
        /// With --breakdown: also write the parts as JSON to this file.
        #[arg(long)]
        json: Option<PathBuf>,
        /// With --breakdown: time this trained checkpoint (a run's out_dir or a step folder) instead of random
        /// weights of --model.
        #[arg(long)]
        checkpoint: Option<PathBuf>,
    },
    /// One-off prediction from the shell: image + instruction -> a [horizon, action_dim] chunk.
    Act {
        #[arg(long)]
        checkpoint: PathBuf,
        #[arg(long)]
        image: PathBuf,
        /// The second camera's image, for a model of two cameras (`vlm.cameras = 2`; `observation/wrist_image`).
        #[arg(long)]
        wrist_image: Option<PathBuf>,
        #[arg(long)]
        prompt: String,
        /// Resize the image to the model's input size instead of refusing another size.
        #[arg(long)]
        resize: bool,
        #[arg(long, default_value = "cpu")]
        device: String,
        /// Inference dtype: f32 (the default here, so a one-off answer is the same on every machine), bf16
        /// (autocast), int8 (after `wog quantize`) or auto, as `wog serve --dtype`.
        #[arg(long, default_value = "f32")]
        dtype: String,
        /// Seed of the sampler's initial noise (default: the seed a fresh `wog serve` gives its first request).
        #[arg(long)]
        seed: Option<u64>,
    },
    /// Serve a checkpoint over openpi's websocket + msgpack protocol (the unmodified openpi-client drives it).
    Serve(serve::ServeArgs),
    /// Diagnostics of a checkpoint on held-out demonstrations (feature cache built): ridge probes from z, the
    /// pooled frozen features and a constant to the environment state (R² per target), and the open-loop
    /// action error of seeded chunks against the expert's, beside the dataset-mean chunk.
    Probe {
        #[arg(long)]
        checkpoint: PathBuf,
        /// A LeRobot dataset with `observation.environment_state` (e.g. gen_demos.py --seed 1 --eval-seed 99).
        #[arg(long)]
        dataset: PathBuf,
        /// Probe every n-th frame of each episode.
        #[arg(long, default_value_t = 2)]
        every: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// The further cameras of a policy of several (`vlm.cameras`), as it was trained (repeat for more).
        #[arg(long = "extra-image-key")]
        extra_image_keys: Vec<String>,
        /// Also write the report as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Calibrate a checkpoint for int8 inference (`--dtype int8`, CPU): run its vision tower in f32 over frames
    /// of its data, store each layer's activation ranges in the checkpoint folder, and print how far the int8
    /// tower's features are from f32's on other frames.
    Quantize {
        #[arg(long)]
        checkpoint: PathBuf,
        /// A LeRobot dataset the policy acts on (its training data will do).
        #[arg(long)]
        dataset: PathBuf,
        /// Frames to calibrate on, spread over the episodes.
        #[arg(long, default_value_t = 64)]
        frames: usize,
        /// Camera to read (default: the dataset's first).
        #[arg(long)]
        image_key: Option<String>,
    },
    /// Inspect or re-compute a LeRobot dataset.
    Dataset {
        #[command(subcommand)]
        cmd: DatasetCmd,
    },
    /// The frozen-feature cache of a dataset.
    Cache {
        #[command(subcommand)]
        cmd: CacheCmd,
    },
    /// Start N local ranks of `wog <args…>` (data-parallel over c10d): wog launch --nproc 2 -- train --config …
    Launch {
        #[arg(long)]
        nproc: usize,
        #[arg(last = true, required = true)]
        args: Vec<String>,
    },
}

#[derive(Subcommand)]
enum DatasetCmd {
    /// Episodes, frames, fps, features (dtype, shape, codec), tasks and per-feature stats.
    Info {
        path: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// (Re)compute meta/stats.json in a streaming pass.
    Stats { path: PathBuf },
}

#[derive(Subcommand)]
enum CacheCmd {
    /// Run the model preset's frozen encoder once over every frame of the dataset.
    Build {
        #[arg(long)]
        dataset: PathBuf,
        /// Model preset (configs/models/*.toml) whose frozen encoder to run.
        #[arg(long)]
        model: PathBuf,
        /// The run's seed (random-initialised encoders are seeded as Policy::new seeds them).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value = "observation.image")]
        image_key: String,
        /// A further camera to cache beside --image-key, for a model with `vlm.cameras` > 1 (repeat for more).
        #[arg(long = "extra-image-key")]
        extra_image_keys: Vec<String>,
        #[arg(long, default_value_t = 16)]
        batch: usize,
        #[arg(long, default_value = "cpu")]
        device: String,
        /// Views of every frame: the frame and N − 1 seeded crops / colour jitters, for a run with
        /// `data.cache_views = N` (augmentation while training on cached features).
        #[arg(long, default_value_t = 1)]
        views: usize,
        /// With --views: the training preset whose `data.loader.augment` draws the views (default: its defaults).
        #[arg(long)]
        train_config: Option<PathBuf>,
    },
}

fn main() {
    let cli = Cli::parse();
    let filter = || tracing_subscriber::EnvFilter::try_from_env("WOG_LOG").unwrap_or_else(|_| "info".into());
    let log_file = match &cli.log {
        Some(path) => match std::fs::OpenOptions::new().create(true).append(true).open(path) {
            Ok(f) => Some((path.clone(), f)),
            Err(e) => {
                eprintln!("error: {}: cannot open the log file ({e})", path.display());
                std::process::exit(1);
            }
        },
        None => None,
    };
    match &log_file {
        Some((_, f)) => {
            let f = f.try_clone().expect("a log file handle can be cloned");
            tracing_subscriber::fmt()
                .with_env_filter(filter())
                .with_ansi(false)
                .with_writer(std::sync::Mutex::new(f))
                .init()
        }
        None => tracing_subscriber::fmt().with_env_filter(filter()).with_writer(std::io::stderr).init(),
    }
    if let Err(e) = run(cli) {
        if let Some((path, mut f)) = log_file {
            use std::io::Write;
            let _ = writeln!(f, "error: {e:#}");
            eprintln!("error: {e:#} (log: {})", path.display());
        } else {
            eprintln!("error: {e:#}");
        }
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::Train { config, overrides, resume, print_config, eval_only } => {
            let cfg = wog_train::TrainConfig::load(&config, &overrides)?;
            let resolved = cfg.resolved_toml()?;
            if print_config {
                println!("{resolved}");
                return Ok(());
            }
            // Data-parallel runs: only rank 0 speaks (every rank trains).
            let main = wog_train::dist::is_main_process();
            if main {
                eprintln!("resolved config ({}):\n{resolved}", config.display());
            }
            let mut trainer = wog_train::Trainer::new(cfg, resume)?;
            if eval_only {
                let m = trainer.evaluate().context("evaluation")?;
                if m.is_null() {
                    anyhow::bail!("--eval-only: the data has no held-out split; set data.held_out_every = N (N >= 2)");
                }
                if main {
                    println!("{m}");
                }
                return Ok(());
            }
            let s = trainer.run().context("training")?;
            if main {
                println!("checkpoint: {}", s.checkpoint.display());
                println!("metrics: {}", s.metrics.display());
            }
            Ok(())
        }
        Cmd::Params { model, json } => params::run(&model, json),
        Cmd::Plot { runs, out, title } => plot::run(&runs, &out, title.as_deref()),
        Cmd::Bench { model, batch, steps, torch, out, dtypes, breakdown, json, checkpoint } => {
            bench::run(bench::BenchArgs {
                model: &model,
                batch,
                steps,
                torch,
                out: out.as_deref(),
                dtypes: &dtypes,
                breakdown,
                json: json.as_deref(),
                checkpoint: checkpoint.as_deref(),
            })
        }
        Cmd::Act { checkpoint, image, wrist_image, prompt, resize, device, dtype, seed } => {
            serve::act(&checkpoint, &image, wrist_image.as_deref(), &prompt, resize, &device, &dtype, seed)
        }
        Cmd::Serve(args) => serve::run(args),
        Cmd::Probe { checkpoint, dataset, every, seed, extra_image_keys, json } => {
            let policy = wog_policy::TrainedPolicy::load(&checkpoint, "cpu", "f32")?;
            let targets = wog_train::probe::metaworld_targets();
            let model = policy.model();
            let r = wog_train::probe::run(&model, policy.norm(), &dataset, &extra_image_keys, &targets, every, seed)?;
            print!("{}", wog_train::probe::markdown(&r));
            if let Some(p) = json {
                std::fs::write(&p, serde_json::to_string_pretty(&r)?)?;
            }
            Ok(())
        }
        Cmd::Quantize { checkpoint, dataset, frames, image_key } => quantize::run(quantize::QuantizeArgs {
            checkpoint: &checkpoint,
            dataset: &dataset,
            frames,
            image_key: image_key.as_deref(),
        }),
        Cmd::Dataset { cmd: DatasetCmd::Info { path, json } } => dataset::info(&path, json),
        Cmd::Dataset { cmd: DatasetCmd::Stats { path } } => dataset::stats(&path),
        Cmd::Cache {
            cmd:
                CacheCmd::Build { dataset, model, seed, image_key, extra_image_keys, batch, device, views, train_config },
        } => dataset::cache_build(dataset::CacheArgs {
            dataset: &dataset,
            model: &model,
            seed,
            image_key: &image_key,
            extra_image_keys: &extra_image_keys,
            batch,
            device: &device,
            views,
            train_config: train_config.as_deref(),
        }),
        Cmd::Launch { nproc, args } => launch::run(nproc, &args),
    }
}
