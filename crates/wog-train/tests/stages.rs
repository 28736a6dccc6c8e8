//! Stage I then stage II on the synthetic task whose actions the future shows.
mod common;
use common::*;
use wog_nn::Tensor;

#[test]
fn stage1_then_stage2_train_and_the_policy_acts_from_the_current_frame() {
    let dir = tmp("stages");
    // Stage I: the flow loss with [z; O^c] falls tenfold (issue 2). The direction is visible only in the future
    // frames (`cue_prob = 0`), so below the unconditional mixture's floor (0.144, ~8.7x under the first loss)
    // only a head that reads O^c can go. Measured at this budget (600 steps of 32) over seeds 0/1/2: 51x, 79x,
    // 41x; at 300 steps the Q-Former had found the dot for seed 0 only (18x, 6.2x, 8.6x).
    let s1 = preset(
        "stage1",
        &dir.join("s1"),
        &["run.steps=600", "batch.size=32", "optim.lr=2e-3", "run.save_every=0", "data.cue_prob=0.0"],
    );
    let mut t1 = wog_train::Trainer::new(s1, false).unwrap();
    let r1 = t1.run().unwrap();
    let (first, last) = (mean(&r1.losses[..10]), mean(&r1.losses[r1.losses.len() - 10..]));
    assert!(first / last >= 10.0, "stage-I loss fell only {first:.4} -> {last:.4} ({:.1}x)", first / last);

    // Stage II from the stage-I checkpoint: the future encoder stays bit-identical, the cosine loss falls.
    let s2 = preset(
        "stage2",
        &dir.join("s2"),
        &[&format!("run.init_from=\"{}\"", dir.join("s1").display()), "run.steps=60", "run.save_every=0"],
    );
    let mut t2 = wog_train::Trainer::new(s2, false).unwrap();
    let before = wog_nn::params::snapshot(&t2.policy.vs);
    let r2 = t2.run().unwrap();
    let after = t2.policy.vs.variables();
    let (mut future_same, mut pred_changed, mut vlm_changed) = (0, 0, 0);
    for (name, old) in &before {
        let same = old.equal(&after[name]);
        if name.starts_with("future.") {
            assert!(same, "{name} changed in stage II");
            future_same += 1;
        } else if name.starts_with("predictor.") && !same {
            pred_changed += 1;
        } else if name.starts_with("vlm.") && !same {
            vlm_changed += 1;
        }
    }
    assert!(future_same > 10 && pred_changed > 10 && vlm_changed > 10, "{future_same} {pred_changed} {vlm_changed}");
    let cond: Vec<f64> =
        wog_train::metrics::read(&r2.metrics).unwrap().iter().filter_map(|r| r["condition"].as_f64()).collect();
    let (c0, c1) = (mean(&cond[..5]), mean(&cond[cond.len() - 5..]));
    assert!(c1 < c0 * 0.9, "stage-II cosine loss did not fall: {c0:.4} -> {c1:.4}");

    // The trained policy acts from one uint8 frame and an instruction.
    let (policy, _) = wog_policy::trained::load_model(&r2.checkpoint, wog_nn::Device::Cpu).unwrap();
    let img = Tensor::zeros([32, 32, 3], (wog_nn::Kind::Uint8, wog_nn::Device::Cpu));
    let a = policy.act(&img, "follow the dot").unwrap();
    assert_eq!(a.size(), vec![16, 2]);
    let _ = std::fs::remove_dir_all(&dir);
}
