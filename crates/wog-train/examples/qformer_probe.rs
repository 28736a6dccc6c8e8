//! Diagnostic: how fast does the future encoder learn the synthetic task's direction when supervised
//! directly (cross-entropy on a linear read-out), instead of through the DiT's flow loss?
//!
//!     cargo run -p wog-train --example qformer_probe -- [dot_size] [steps] [qformer|stacked]
//!
//! `qformer` reads O^c [16, 32] (the Q-Former's output); `stacked` reads the projected, stacked tokens the
//! Q-Former attends to [64, hidden] (no attention: one weight per token and channel). Prints the
//! training accuracy of each 50-step window. The README's Status cites its output.
use wog_nn::{Device, Kind, Tensor};
use wog_train::data::BatchSource;
use wog_train::synthetic::{SyntheticConfig, SyntheticSource};

/// Direction index of each sample from its first action: +x, −x, +y, −y -> 0, 1, 2, 3. actions [b, 16, 2] -> [b]
fn direction(actions: &Tensor) -> Tensor {
    let a = actions.select(1, 0);
    let (x, y) = (a.select(1, 0), a.select(1, 1));
    x.lt(-0.1).to_kind(Kind::Int64) + y.gt(0.1).to_kind(Kind::Int64) * 2 + y.lt(-0.1).to_kind(Kind::Int64) * 3
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let dot: usize = args.first().map_or(Ok(13), |s| s.parse())?;
    let steps: usize = args.get(1).map_or(Ok(300), |s| s.parse())?;
    let read = args.get(2).map_or("qformer", |s| s.as_str()).to_string();
    std::env::set_var("WOG_NO_PROGRESS", "1");
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let sets = ["run.out_dir=\"/tmp/wog-qformer-probe\"".to_string(), "run.threads=2".into()];
    let trainer =
        wog_train::Trainer::new(wog_train::TrainConfig::load(&root.join("configs/train/stage1.toml"), &sets)?, false)?;
    let p = &trainer.policy;
    let head_vs = wog_nn::VarStore::new(Device::Cpu);
    let width = match read.as_str() {
        "qformer" => p.cfg.future.qformer.num_queries * p.cfg.future.qformer.out_dim,
        "stacked" => 64 * p.cfg.future.qformer.hidden_size,
        other => anyhow::bail!("read-out `{other}`: expected qformer or stacked"),
    };
    let readout = wog_nn::layers::Linear::new(&head_vs.root() / "readout", width, 4, true);
    let mut params: Vec<(String, Tensor)> =
        p.vs.variables().into_iter().filter(|(n, _)| n.starts_with("future.")).collect();
    params.extend(head_vs.variables());
    let mut opt = wog_train::optim::AdamW::new(&toml::from_str("lr = 2e-3\nweight_decay = 0.0")?, params);
    let data = SyntheticConfig { cue_prob: 0.0, dot_size: dot, ..Default::default() };
    let mut src = SyntheticSource::new(data, 3, false);
    let mut hits = Vec::with_capacity(steps);
    for s in 1..=steps {
        let b = src.next_batch(32)?.to_policy_batch(Device::Cpu);
        let label = direction(&b.actions);
        let feats = p.future_features(&b)?;
        let x = if read == "qformer" { p.future.forward(&feats)? } else { p.future.stack(&feats)? };
        let logits = readout.forward(&x.flatten(1, -1));
        let loss = logits.cross_entropy_for_logits(&label);
        opt.zero_grad();
        loss.backward();
        opt.step(2e-3);
        hits.push(f64::try_from(logits.argmax(1, false).eq_tensor(&label).to_kind(Kind::Double).mean(Kind::Double))?);
        if s % 50 == 0 {
            let acc = hits[s - 50..].iter().sum::<f64>() / 50.0;
            println!(
                "dot {dot} px, {read}: step {s:5}  loss {:.4}  accuracy (last 50 steps) {acc:.3}",
                f64::try_from(&loss)?
            );
        }
    }
    Ok(())
}
