//! A policy of two cameras behind `TrainedPolicy`: the second is the observation's `observation/wrist_image`,
//! required, of the model's size, and it reaches the chunk.
use std::path::Path;
use wog_model::config::PolicyConfig;
use wog_model::Policy;
use wog_policy::TrainedPolicy;
use wog_serve::protocol::{ImageU8, Observation};

fn image(s: usize, k: usize) -> ImageU8 {
    ImageU8::new(s, s, (0..s * s * 3).map(|i| ((i * (7 + k)) % 251) as u8).collect()).unwrap()
}

#[test]
fn the_wrist_image_is_the_second_camera() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/models/tiny.toml");
    let mut cfg = PolicyConfig::from_file(&path).unwrap();
    cfg.vlm.cameras = 2;
    let policy = Policy::new(&cfg, wog_nn::Device::Cpu, 0).unwrap();
    // The head starts with zeroed output layers (every chunk the same): perturb it so the inputs show.
    policy.perturb_head(7, 0.05);
    let s = cfg.vlm.image_size as usize;
    let trained = TrainedPolicy::from_policy(policy, None);
    let keys = trained.metadata().extras.iter().find(|(k, _)| k == "image_keys").map(|(_, v)| format!("{v:?}"));
    assert!(keys.is_some_and(|k| k.contains("observation/wrist_image")), "the metadata names both cameras");
    let mut obs = Observation::new(image(s, 0), "reach the goal");
    let e = trained.act(&obs).unwrap_err().to_string();
    assert!(e.contains("observation/wrist_image"), "{e}");
    obs.wrist_image = Some(image(s + 2, 1));
    let e = trained.act(&obs).unwrap_err().to_string();
    assert!(e.contains("observation/wrist_image") && e.contains(&format!("{s}x{s}")), "{e}");
    obs.wrist_image = Some(image(s, 1));
    obs.noise_seed = Some(3);
    let a = trained.act(&obs).unwrap();
    assert_eq!((a.horizon, a.action_dim), (16, cfg.head.action_dim as usize));
    assert_eq!(a.data, trained.act(&obs).unwrap().data, "seeded");
    obs.wrist_image = Some(image(s, 2));
    let b = trained.act(&obs).unwrap();
    assert!(a.data.iter().zip(&b.data).any(|(x, y)| (x - y).abs() > 1e-5), "the wrist image reaches the chunk");
}
