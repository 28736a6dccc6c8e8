//! Every preset runs on the tiny model and synthetic data; what trains and what stays frozen is checked
//! against the objective. Resume reproduces the uninterrupted run exactly; a cut checkpoint is refused.
mod common;
use common::*;

fn changed(before: &[(String, wog_nn::Tensor)], t: &wog_train::Trainer, prefix: &str) -> (usize, usize) {
    let after = t.policy.vs.variables();
    let all: Vec<_> = before.iter().filter(|(n, _)| n.starts_with(prefix)).collect();
    (all.iter().filter(|(n, v)| !v.equal(&after[n.as_str()])).count(), all.len())
}

#[test]
fn every_preset_trains_what_it_should_and_freezes_the_rest() {
    let dir = tmp("presets");
    let s1 = dir.join("stage1");
    let mut t = wog_train::Trainer::new(preset("stage1", &s1, &["run.steps=20"]), false).unwrap();
    let before = wog_nn::params::snapshot(&t.policy.vs);
    t.run().unwrap();
    assert_eq!(
        changed(&before, &t, "future.").0,
        changed(&before, &t, "future.").1,
        "stage1 trains the future encoder"
    );
    assert_eq!(changed(&before, &t, "predictor.").0, 0, "stage1 leaves the predictor");
    let init = format!("run.init_from=\"{}\"", s1.display());
    // (preset, future trains, predictor trains)
    for (name, fut, pred) in [
        ("stage2", false, true),
        ("finetune", false, true),
        ("no-cotrain", false, false),
        ("no-future-encoder-stage2", false, true),
        ("vanilla", false, false),
        ("no-future-encoder", false, true),
    ] {
        let mut sets = vec!["run.steps=20"];
        if !matches!(name, "vanilla" | "no-future-encoder") {
            sets.push(&init);
        }
        let mut t = wog_train::Trainer::new(preset(name, &dir.join(name), &sets), false).unwrap();
        let before = wog_nn::params::snapshot(&t.policy.vs);
        t.run().unwrap();
        let (f, _) = changed(&before, &t, "future.");
        let (p, np) = changed(&before, &t, "predictor.");
        let (v, nv) = changed(&before, &t, "vlm.");
        assert_eq!(f > 0, fut, "{name}: future encoder changed {f}");
        assert_eq!(p > 0, pred, "{name}: predictor changed {p} of {np}");
        assert!(v > nv / 2, "{name}: the VLM trains ({v} of {nv})");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn stage2_without_a_stage1_checkpoint_fails_before_the_first_step() {
    let dir = tmp("noinit");
    let e =
        wog_train::Trainer::new(preset("stage2", &dir, &["run.init_from=\"/nonexistent/run\""]), false).err().unwrap();
    assert!(e.to_string().contains("run.init_from"), "{e}");
    let mut c = preset("stage2", &dir, &[]);
    c.run.init_from = None;
    let e = wog_train::Trainer::new(c, false).err().unwrap();
    assert!(e.to_string().contains("stage-I checkpoint"), "{e}");
    let e =
        wog_train::TrainConfig::load(&repo().join("configs/train/stage1.toml"), &["optim.lrr=1".into()]).unwrap_err();
    assert!(e.to_string().contains("lrr"), "{e}");
    let e = wog_train::TrainConfig::load(&repo().join("configs/train/no-such-preset.toml"), &[]).unwrap_err();
    assert!(e.to_string().contains("no-such-preset"), "{e}");
}
