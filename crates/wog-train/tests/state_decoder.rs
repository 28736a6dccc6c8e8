//! The state decoder trains from the data's `state_target_key` through the trainer: its loss is logged, its
//! weights move, and the checkpoint still acts from a frame alone (no state anywhere at inference).
mod common;
use common::*;

#[test]
fn a_state_decoder_trains_on_the_named_feature_and_its_checkpoint_acts_from_a_frame() {
    std::env::set_var("WOG_NO_PROGRESS", "1");
    let dir = tmp("state-decoder");
    let ds = repo().join("fixtures/lerobot/v30_png");
    let data = format!(
        "[data]\nkind = \"lerobot\"\ndataset = {:?}\n[data.sample]\nimage_size = [32, 32]\n\
         state_target_key = \"observation.state\"\n[data.loader]\nworkers = 1\n",
        ds.display().to_string()
    );
    let f = dir.join("vanilla-state.toml");
    std::fs::create_dir_all(&dir).unwrap();
    let parent = repo().join("configs/train/vanilla.toml");
    std::fs::write(&f, format!("extends = [{:?}]\n{data}", parent.display().to_string())).unwrap();
    let run = dir.join("run");
    let sets = [
        format!("run.out_dir=\"{}\"", run.display()),
        "run.steps=3".into(),
        "run.log_every=1".into(),
        "run.threads=2".into(),
        "run.eval_every=0".into(),
        "model_patch.head.action_dim=4".into(),
        "model_patch.state_decoder={dim = 3, hidden = 8}".into(),
    ];
    let mut t = wog_train::Trainer::new(wog_train::TrainConfig::load(&f, &sets).unwrap(), false).unwrap();
    let decoder = |t: &wog_train::Trainer| -> Vec<(String, wog_nn::Tensor)> {
        wog_nn::params::snapshot(&t.policy.vs).into_iter().filter(|(n, _)| n.starts_with("state_decoder.")).collect()
    };
    let before = decoder(&t);
    assert_eq!(before.len(), 4, "fc1 and fc2, weight and bias each");
    let summary = t.run().unwrap();
    let after: std::collections::HashMap<String, wog_nn::Tensor> = decoder(&t).into_iter().collect();
    for (n, w) in &before {
        assert!(f64::try_from((&after[n] - w).abs().max()).unwrap() > 0.0, "{n} did not train");
    }
    let logged: Vec<f64> = std::fs::read_to_string(&summary.metrics)
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()?.get("state")?.as_f64())
        .collect();
    assert_eq!(logged.len(), 3, "one state loss a step");
    assert!(logged.iter().all(|v| v.is_finite() && *v > 0.0), "{logged:?}");
    let (policy, _) = wog_policy::trained::load_model(&summary.checkpoint, wog_nn::Device::Cpu).unwrap();
    assert!(policy.state_decoder.is_some(), "the checkpoint keeps the decoder's weights");
    let frame = wog_nn::Tensor::full([32, 32, 3], 10, (wog_nn::Kind::Uint8, wog_nn::Device::Cpu));
    let a = policy.act_seeded(&frame, "push the block", 1).unwrap();
    assert_eq!(a.size(), [16, 4]);
    let _ = std::fs::remove_dir_all(&dir);
}
