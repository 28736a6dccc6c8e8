//! `run.dtype = "bf16"`: the matmul-type ops compute in bf16 (autocast) from f32 master weights; the
//! optimizer state, the gradients and the checkpoint stay f32; the loss is finite and falls. In a test
//! binary of its own: it compares against an f32 run of the same seed (libtorch's generator is global).
mod common;
use common::*;
use wog_nn::{Device, Kind};

#[test]
fn bf16_training_computes_in_bf16_keeps_f32_master_weights_and_the_loss_falls() {
    let dir = tmp("bf16");
    let sets = ["run.steps=20", "batch.size=4", "run.save_every=0", "optim.lr=2e-3"];
    let mut a = wog_train::Trainer::new(preset("stage1", &dir.join("f32"), &sets), false).unwrap();
    let ra = a.run().unwrap();
    let mut sets16 = sets.to_vec();
    sets16.push("run.dtype=\"bf16\"");
    let mut b = wog_train::Trainer::new(preset("stage1", &dir.join("bf16"), &sets16), false).unwrap();
    let rb = b.run().unwrap();
    assert!(rb.losses.iter().all(|l| l.is_finite()), "{:?}", rb.losses);
    let (first, last) = (mean(&rb.losses[..5]), mean(&rb.losses[rb.losses.len() - 5..]));
    assert!(last < first * 0.9, "bf16 loss did not fall: {first:.4} -> {last:.4}");
    // Same seed, same data. The DiT's output layer starts at zero, so step 1 is the same loss in both; after
    // that the bf16 run drifts from the f32 one (it did compute in bf16) but stays close.
    assert_eq!(ra.losses[0], rb.losses[0]);
    assert!(ra.losses.iter().zip(&rb.losses).skip(1).all(|(a, b)| a != b), "bf16 equals f32 to the last digit");
    let (la, lb) = (mean(&ra.losses[15..]), mean(&rb.losses[15..]));
    assert!((la - lb).abs() < 0.2 * la, "bf16 {lb:.4} vs f32 {la:.4} over the last 5 steps");
    // Master weights, and the checkpoint's weights and AdamW moments, are f32.
    for (n, t) in b.policy.vs.variables() {
        assert_eq!(t.kind(), Kind::Float, "{n}");
    }
    let ck = wog_policy::checkpoint::Checkpoint::open(&rb.checkpoint).unwrap();
    for f in [ck.model().unwrap(), ck.optimizer().unwrap()] {
        for n in f.names() {
            assert_eq!(f.get(&n).unwrap().kind(), Kind::Float, "checkpoint tensor {n}");
        }
    }
    // Inside the trainer's autocast the VLM, the frozen encoders, the Q-Former and the DiT compute in
    // bf16, while the losses are f32 and the gradients of the f32 weights are f32.
    let batch = wog_train::data::open_source(&b.cfg.data, 0, 4, None)
        .unwrap()
        .next_batch(4)
        .unwrap()
        .to_policy_batch(Device::Cpu);
    let p = &b.policy;
    let feats32 = p.future_features(&batch).unwrap();
    let _g = wog_nn::autocast::AutocastGuard::new(Device::Cpu, Kind::BFloat16).unwrap();
    let out = p.vlm.forward(&batch.images, &batch.instructions, p.cfg.predictor.last_k).unwrap();
    assert_eq!(out.z.kind(), Kind::BFloat16, "VLM");
    // The frozen encoder's matmuls run in bf16 (its final LayerNorm returns f32): close, not equal.
    let feats = p.future_features(&batch).unwrap();
    let err = f64::try_from((feats[0].to_kind(Kind::Float) - &feats32[0]).abs().max()).unwrap();
    let scale = f64::try_from(feats32[0].abs().max()).unwrap();
    assert!(err > 0.0 && err < 0.1 * scale, "frozen encoder in bf16: max error {err} of {scale}");
    let oc = p.future.forward(&feats).unwrap();
    assert_eq!(oc.kind(), Kind::BFloat16, "Q-Former");
    let loss = p.loss(&batch, &b.cfg.objective).unwrap();
    assert_eq!(loss.total.kind(), Kind::Float, "the loss is reduced in f32");
    loss.total.backward();
    let (_, w) = p.vs.variables().into_iter().find(|(n, _)| n.starts_with("head.")).unwrap();
    assert_eq!(w.grad().kind(), Kind::Float);
    let _ = std::fs::remove_dir_all(&dir);
}
