//! The weights' exponential moving average, in a test binary of its own (libtorch's generator is process-wide).
mod common;
use common::*;

/// `[ema]`: the checkpoint keeps e_k = d·e_{k-1} + (1 − d)·w_k of every trained tensor (e_0 = the initial weights),
/// a loaded policy acts with it, and `Weights::Raw` acts with the optimizer's weights instead.
#[test]
fn the_policy_acts_with_the_ema_of_the_trained_weights_unless_asked_for_the_raw_ones() {
    let dir = tmp("ema");
    let d = 0.8;
    let sets = ["run.steps=5", "run.stop_after=1", "ema.decay=0.8"];
    let mut t = wog_train::Trainer::new(preset("vanilla", &dir, &sets), false).unwrap();
    let trained: Vec<String> = wog_nn::io::named_variables(&t.policy.vs)
        .into_iter()
        .filter(|(_, v)| v.requires_grad())
        .map(|(n, _)| n)
        .collect();
    let mut by_hand: std::collections::HashMap<String, wog_nn::Tensor> =
        wog_nn::params::snapshot(&t.policy.vs).into_iter().collect();
    let mut last = None;
    for _ in 0..5 {
        last = Some(t.run().unwrap().checkpoint);
        let w = t.policy.vs.variables();
        for n in &trained {
            let e = &by_hand[n] * d + &w[n] * (1.0 - d);
            by_hand.insert(n.clone(), e);
        }
    }
    let ck = last.unwrap();
    let raw = t.policy.vs.variables();
    let (ema, _) = wog_policy::trained::load_model(&ck, wog_nn::Device::Cpu).unwrap();
    let (plain, _) = wog_policy::trained::load_model_with(&ck, wog_nn::Device::Cpu, wog_policy::Weights::Raw).unwrap();
    let (ema, plain) = (ema.vs.variables(), plain.vs.variables());
    let mut moved = 0;
    for n in &trained {
        let err = f64::try_from((&ema[n] - &by_hand[n]).abs().max()).unwrap();
        assert!(err < 1e-6, "EMA of {n} is off the recurrence by {err}");
        assert!(plain[n].equal(&raw[n]), "Weights::Raw of {n} is not the trained weight");
        moved += usize::from(!ema[n].equal(&raw[n]));
    }
    assert!(
        moved * 2 > trained.len(),
        "the EMA equals the raw weights for {} of {} tensors",
        trained.len() - moved,
        trained.len()
    );
    let _ = std::fs::remove_dir_all(&dir);
}
