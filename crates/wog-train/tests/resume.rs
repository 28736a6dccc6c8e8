//! Kill-and-resume equality, in a test binary of its own: libtorch's generator is process-wide, so no
//! other test may draw from it while this one runs.
mod common;
use common::*;

#[test]
fn killed_and_resumed_reproduces_the_uninterrupted_run() {
    let dir = tmp("resume");
    let full = dir.join("full");
    let mut a =
        wog_train::Trainer::new(preset("stage1", &full, &["run.steps=40", "run.save_every=0", "ema.decay=0.9"]), false)
            .unwrap();
    let ra = a.run().unwrap();
    let part = dir.join("part");
    let sets = ["run.steps=40", "run.save_every=20", "ema.decay=0.9"];
    let mut b =
        wog_train::Trainer::new(preset("stage1", &part, &[sets[0], sets[1], sets[2], "run.stop_after=20"]), false)
            .unwrap();
    let rb1 = b.run().unwrap();
    assert_eq!(rb1.steps_done, 20);
    drop(b);
    let mut c = wog_train::Trainer::new(preset("stage1", &part, &sets), true).unwrap();
    let rb2 = c.run().unwrap();
    let joined: Vec<f64> = rb1.losses.iter().chain(&rb2.losses).copied().collect();
    assert_eq!(joined, ra.losses, "loss sequences differ after resume");
    let wa = a.policy.vs.variables();
    for (n, t) in c.policy.vs.variables() {
        assert!(t.equal(&wa[&n]), "{n} differs after resume");
    }
    // The EMA survives the kill too: the policy acts with the same averaged weights.
    let (ema_a, _) = wog_policy::trained::load_model(&ra.checkpoint, wog_nn::Device::Cpu).unwrap();
    let (ema_c, _) = wog_policy::trained::load_model(&rb2.checkpoint, wog_nn::Device::Cpu).unwrap();
    let ema_c = ema_c.vs.variables();
    for (n, t) in ema_a.vs.variables() {
        assert!(t.equal(&ema_c[&n]), "EMA of {n} differs after resume");
    }
    // The metrics file of the resumed run holds every step once.
    let steps: Vec<u64> =
        wog_train::metrics::read(&rb2.metrics).unwrap().iter().filter_map(|r| r["step"].as_u64()).collect();
    assert_eq!(steps, (1..=40).collect::<Vec<_>>());

    // A checkpoint cut short is refused with a clear error; the previous one still loads.
    let ckpts = wog_policy::checkpoint::list(&part.join("checkpoints"));
    let last = ckpts.last().unwrap();
    let model = last.join("model.safetensors");
    let bytes = std::fs::read(&model).unwrap();
    for cut in [0, 7, bytes.len() / 2, bytes.len() - 1] {
        std::fs::write(&model, &bytes[..cut]).unwrap();
        let e = wog_policy::checkpoint::Checkpoint::open(last).unwrap_err().to_string();
        assert!(e.contains("model.safetensors") && e.contains("truncated"), "{e}");
    }
    let prev = &ckpts[ckpts.len() - 2];
    assert!(wog_policy::trained::load_model(prev, wog_nn::Device::Cpu).is_ok());
    let _ = std::fs::remove_dir_all(&dir);
}
