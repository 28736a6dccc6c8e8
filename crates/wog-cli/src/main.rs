//! `wog`: the command-line edge of the framework (anyhow lives here only).

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use std::path::PathBuf;

mod act;
mod bench;
mod params;

#[derive(Parser)]
#[command(name = "wog", version, about = "World Guidance VLA policies: train, evaluate, serve")]
struct Cli {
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
    },
    /// One-off prediction from the shell: image + instruction -> a [horizon, action_dim] chunk.
    Act {
        #[arg(long)]
        checkpoint: PathBuf,
        #[arg(long)]
        image: PathBuf,
        #[arg(long)]
        prompt: String,
        /// Resize the image to the model's input size instead of refusing another size.
        #[arg(long)]
        resize: bool,
        #[arg(long, default_value = "cpu")]
        device: String,
    },
}

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_env("WOG_LOG").unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .init();
    if let Err(e) = run(Cli::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::Train { config, overrides, resume, print_config } => {
            let cfg = wog_train::TrainConfig::load(&config, &overrides)?;
            let resolved = cfg.resolved_toml()?;
            if print_config {
                println!("{resolved}");
                return Ok(());
            }
            eprintln!("resolved config ({}):\n{resolved}", config.display());
            let mut trainer = wog_train::Trainer::new(cfg, resume)?;
            let s = trainer.run().context("training")?;
            println!("checkpoint: {}", s.checkpoint.display());
            println!("metrics: {}", s.metrics.display());
            Ok(())
        }
        Cmd::Params { model, json } => params::run(&model, json),
        Cmd::Bench { model, batch, steps, torch, out } => {
            bench::run(bench::BenchArgs { model: &model, batch, steps, torch, out: out.as_deref() })
        }
        Cmd::Act { checkpoint, image, prompt, resize, device } => act::run(&checkpoint, &image, &prompt, resize, &device),
    }
}
