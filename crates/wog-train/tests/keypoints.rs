//! The keypoint tower (`vlm.keypoints`) trains on the current frame's pixels while the frozen tower's features of
//! it come from the feature cache: both reach the policy, the tower's weights move, and the checkpoint acts from
//! a frame alone (the tower reading the live pixels).
mod common;
use common::*;

#[test]
fn a_keypoint_tower_trains_on_the_pixels_beside_cached_features_and_its_checkpoint_acts() {
    std::env::set_var("WOG_NO_PROGRESS", "1");
    let dir = tmp("keypoints");
    let ds = dir.join("ds");
    copy_dir(&repo().join("fixtures/lerobot/v30_png"), &ds);
    // The tiny preset with the fixture's small pretrained DINOv2 in both branches: a cache of the current frame
    // needs one pretrained tower shared by the VLM and the future encoder.
    let dino = repo().join("fixtures/vision/dinov2");
    let tiny = std::fs::read_to_string(repo().join("configs/models/tiny.toml")).unwrap();
    let pretrained = format!("arch = \"dinov2-hf\"\nweights = {:?}", dino.display().to_string());
    assert_eq!(tiny.matches("arch = \"dinov2-tiny\"").count(), 2);
    let model = dir.join("tiny-pretrained.toml");
    std::fs::write(&model, tiny.replace("arch = \"dinov2-tiny\"", &pretrained)).unwrap();
    let cache = wog_train::cache::build(wog_train::cache::CacheArgs {
        dataset: &ds,
        model: &model,
        seed: 0,
        image_key: "observation.image",
        extra_image_keys: &[],
        batch: 8,
        device: "cpu",
        views: 0,
        train_config: None,
    })
    .unwrap();
    assert!(cache.is_dir());
    let data = format!(
        "[data]\nkind = \"lerobot\"\ndataset = {:?}\nfeature_cache = true\ncache_current_frame = true\n\
         [data.sample]\nimage_size = [32, 32]\n[data.loader]\nworkers = 1\n",
        ds.display().to_string()
    );
    let run = dir.join("run");
    let f = dir.join("vanilla-keypoints.toml");
    let parent = repo().join("configs/train/vanilla.toml");
    std::fs::write(&f, format!("extends = [{:?}]\n{data}", parent.display().to_string())).unwrap();
    let sets = [
        format!("run.out_dir=\"{}\"", run.display()),
        format!("model={:?}", model.display().to_string()),
        "run.steps=3".into(),
        "run.threads=2".into(),
        "run.eval_every=0".into(),
        "objective.freeze_vision=true".into(),
        "model_patch.head.action_dim=4".into(),
        "model_patch.vlm.keypoints={channels = [4, 8], kernels = [3, 3], strides = [2, 1], keypoints = 4, hidden = 16, tokens = 2}"
            .into(),
    ];
    let mut t = wog_train::Trainer::new(wog_train::TrainConfig::load(&f, &sets).unwrap(), false).unwrap();
    let tower = |t: &wog_train::Trainer| -> Vec<(String, wog_nn::Tensor)> {
        wog_nn::params::snapshot(&t.policy.vs)
            .into_iter()
            .filter(|(n, _)| n.starts_with("vlm.keypoint_tower."))
            .collect()
    };
    let before = tower(&t);
    assert_eq!(before.len(), 3 * 2 + 2 * 2, "two convolutions, the 1x1 maps, fc1 and fc2 (weight and bias each)");
    let summary = t.run().unwrap();
    assert!(summary.losses.iter().all(|l| l.is_finite()), "{:?}", summary.losses);
    let after: std::collections::HashMap<String, wog_nn::Tensor> = tower(&t).into_iter().collect();
    for (n, w) in &before {
        let moved = f64::try_from((&after[n] - w).abs().max()).unwrap();
        assert!(moved > 0.0, "{n} did not train");
    }
    // The checkpoint acts from a frame: the tower reads the live pixels (the cache is for training only).
    let (policy, _) = wog_policy::trained::load_model(&summary.checkpoint, wog_nn::Device::Cpu).unwrap();
    assert!(policy.vlm.keypoints.is_some());
    let frame = |v: u8| wog_nn::Tensor::full([32, 32, 3], v as i64, (wog_nn::Kind::Uint8, wog_nn::Device::Cpu));
    let a = policy.act_seeded(&frame(10), "push the block", 1).unwrap();
    assert_eq!(a.size(), [16, 4]);
    assert!(bool::try_from(a.isfinite().all()).unwrap());
    let _ = std::fs::remove_dir_all(&dir);
}
