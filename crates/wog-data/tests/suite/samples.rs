//! WoG samples at episode boundaries: chunks never cross into the next episode, masks and clamps are right at
//! the last steps; normalisation round trip; human (no-action) and transformed (UMI-style) sources.

use crate::common::*;
use wog_data::norm::{normalise, unnormalise};
use wog_data::{build_sample, ActionTransform, LeRobotDataset, NormMode, SampleSpec};

#[test]
fn chunks_and_future_frames_respect_episode_ends() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    write(&root, &[20, 6], wog_data::lerobot::ImageStorage::Png);
    let ds = LeRobotDataset::open(&root).unwrap();
    let spec = SampleSpec::default();
    let id = ActionTransform::Identity;
    // Episode 0, t = 10: actions 10..19 valid, 20..25 past the end (mask false, repeat the last action).
    let s = build_sample(&ds, "d", 0, 10, &spec, None, &id, true).unwrap();
    assert_eq!(s.actions.len(), 16 * 3);
    for k in 0..16 {
        assert_eq!(s.action_mask[k], 10 + k < 20, "k={k}");
        let want = action(0, (10 + k).min(19));
        assert_eq!(&s.actions[k * 3..k * 3 + 3], &want, "k={k}: never the next episode's action");
    }
    assert_eq!(s.future_frame_idx, vec![14, 18, 19, 19]);
    assert_eq!(s.future_clamped, vec![false, false, true, true]);
    assert_eq!(s.future[0], picture(0, 14));
    assert_eq!(s.future[3], picture(0, 19), "clamped to the last frame of episode 0, not episode 1");
    assert_eq!(s.image, picture(0, 10));
    assert_eq!(s.instruction, "task a");
    assert_eq!(s.vae_frames().len(), 5);
    // Last step of the last episode.
    let s = build_sample(&ds, "d", 1, 5, &spec, None, &id, true).unwrap();
    assert_eq!(s.action_mask.iter().filter(|m| **m).count(), 1);
    assert!(s.future_clamped.iter().all(|c| *c));
    assert_eq!(s.future_frame_idx, vec![5; 4]);
    assert_eq!(s.instruction, "task b");
    // First step: nothing clamped for a long episode.
    let s = build_sample(&ds, "d", 0, 0, &spec, None, &id, true).unwrap();
    assert!(s.action_mask.iter().all(|m| *m));
    assert_eq!(s.future_frame_idx, vec![4, 8, 12, 16]);
    assert!(build_sample(&ds, "d", 1, 6, &spec, None, &id, true).is_err());
}

#[test]
fn normalisation_bounds_q99_and_passthrough() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    write(&root, &[30, 30], wog_data::lerobot::ImageStorage::Png);
    let ds = LeRobotDataset::open(&root).unwrap();
    let st = ds.stats().unwrap().get("action").unwrap().clone();
    let spec = SampleSpec::default();
    let s = build_sample(&ds, "d", 1, 3, &spec, Some(&st), &ActionTransform::Identity, true).unwrap();
    assert!(s.actions.iter().all(|v| (-1.0..=1.0).contains(v)));
    let mut back = s.actions.clone();
    unnormalise(&st, NormMode::BoundsQ99, None, &mut back).unwrap();
    let (raw, _) = wog_data::sample::action_chunk(ds.episode_values(1, "action").unwrap(), 3, 3, 16);
    for (a, b) in back.iter().zip(&raw) {
        assert!((a - b).abs() < 1e-4, "{a} vs {b}");
    }
    // Dimension 0 (the episode index, constant 1 here? no: 0 and 1) has range; a zero-range stat passes through.
    let mut z = st.clone();
    z.q01[2] = 0.5;
    z.q99[2] = 0.5;
    let mut x = vec![3.0f32, 3.0, 3.0];
    normalise(&z, NormMode::BoundsQ99, None, &mut x).unwrap();
    assert_eq!(x[2], 3.0);
    assert!(normalise(&st, NormMode::BoundsQ99, None, &mut [0.0; 4]).is_err());
}

#[test]
fn human_and_umi_sources() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    write(&root, &[12], wog_data::lerobot::ImageStorage::Png);
    let ds = LeRobotDataset::open(&root).unwrap();
    let spec = SampleSpec::default();
    let human = build_sample(&ds, "human", 0, 2, &spec, None, &ActionTransform::Pad { dim: 7 }, false).unwrap();
    assert!(!human.has_actions);
    assert!(human.action_mask.iter().all(|m| !m));
    assert_eq!(human.actions, vec![0.0; 16 * 7]);
    assert_eq!(human.future.len(), 4);
    let t = ActionTransform::Linear { matrix: vec![vec![0.0, 1.0, 0.0], vec![2.0, 0.0, 0.0]], bias: vec![0.0, 1.0] };
    let umi = build_sample(&ds, "umi", 0, 2, &spec, None, &t, true).unwrap();
    assert_eq!(umi.action_dim, 2);
    assert_eq!(&umi.actions[..2], &[action(0, 2)[1], 1.0]);
    let bad = ActionTransform::Select { indices: vec![5] };
    let e = build_sample(&ds, "umi", 0, 2, &spec, None, &bad, true).unwrap_err().to_string();
    assert!(e.contains("index 5"), "{e}");
}

#[test]
fn seeking_without_a_frame_cache_gives_the_same_samples() {
    // A 0-byte frame cache decodes just the sample's frames by seeking; a cache decodes whole episodes once.
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    write(&root, &[23, 9, 17], h264());
    let cached = LeRobotDataset::open(&root).unwrap();
    let seek = LeRobotDataset::open_with_cache(&root, 0).unwrap();
    let spec = SampleSpec::default();
    let id = ActionTransform::Identity;
    for (e, t) in [(0, 0), (0, 7), (0, 22), (1, 3), (1, 8), (2, 0), (2, 16)] {
        let a = build_sample(&cached, "d", e, t, &spec, None, &id, true).unwrap();
        let b = build_sample(&seek, "d", e, t, &spec, None, &id, true).unwrap();
        assert_eq!(a.image, b.image, "episode {e} t {t}: current frame");
        assert_eq!(a.future, b.future, "episode {e} t {t}: future frames");
        assert_eq!(a.future_frame_idx, b.future_frame_idx);
        assert!(a.image.mean_abs_diff(&picture(e, t)) < 3.0, "episode {e} t {t}: decoded picture");
    }
}

/// Issue 12: LeRobot's meta/stats.json quantiles are averages of per-episode quantiles. A gripper that is
/// closed (+1) through every even episode and opens (-1) for the first half of every odd one has per-episode
/// q01 of +1 and -1, averaged to 0: normalising to [q01, q99] and clipping then maps every "open" command to
/// the bottom of the range, which un-normalises to 0, not -1. The loader normalises with exact statistics of
/// the frames, so every action comes back as itself.
#[test]
fn loader_normalises_with_exact_quantiles_not_averaged_per_episode_ones() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    let mut w = wog_data::LeRobotWriter::create(&root, features(), 10, wog_data::lerobot::ImageStorage::Png).unwrap();
    let lens = [40usize, 40, 40, 40];
    for (e, &len) in lens.iter().enumerate() {
        for i in 0..len {
            let g = if e % 2 == 1 && i < len / 2 { -1.0 } else { 1.0 };
            w.add_frame(&[("action", &[0.1 * i as f32, e as f32, g])], &[("observation.image", &picture(e, i))])
                .unwrap();
        }
        w.save_episode("task a").unwrap();
    }
    w.finalize().unwrap();
    // What LeRobot's aggregate_stats writes for the gripper: q01 = mean(+1, -1, +1, -1) = 0, q99 = 1.
    let sp = root.join("meta/stats.json");
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&sp).unwrap()).unwrap();
    v["action"]["q01"][2] = serde_json::json!(0.0);
    v["action"]["q99"][2] = serde_json::json!(1.0);
    std::fs::write(&sp, v.to_string()).unwrap();
    let averaged = LeRobotDataset::open(&root).unwrap().stats().unwrap().get("action").unwrap().clone();
    let mut a = vec![0.0, 1.0, -1.0];
    normalise(&averaged, NormMode::BoundsQ99, None, &mut a).unwrap();
    unnormalise(&averaged, NormMode::BoundsQ99, None, &mut a).unwrap();
    assert_eq!(a[2], 0.0, "with the averaged quantiles an open command comes back as 0");

    let spec = SampleSpec { norm: NormMode::BoundsQ99, decode_future: false, ..SampleSpec::default() };
    let mix: wog_data::MixtureConfig =
        toml::from_str(&format!("[[datasets]]\nname = \"d\"\npath = \"{}\"\n", root.display())).unwrap();
    let mix = wog_data::Mixture::new(mix, None).unwrap();
    let loader = wog_data::Loader::from_mixture(&mix, std::path::Path::new("/"), &spec, Default::default()).unwrap();
    let src = &loader.sources()[0];
    let stats = src.stats.as_ref().unwrap();
    // Exact to the histogram's resolution (8192 bins over [min, max]).
    assert!((stats.q01[2] + 1.0).abs() < 1e-3 && (stats.q99[2] - 1.0).abs() < 1e-3, "{stats:?}");
    // An open command of episode 1 survives normalisation and un-normalisation with the loader's statistics.
    let s = build_sample(&src.dataset, "d", 1, 0, &spec, Some(stats), &ActionTransform::Identity, true).unwrap();
    let mut chunk = s.actions.clone();
    unnormalise(stats, NormMode::BoundsQ99, None, &mut chunk).unwrap();
    assert!((chunk[2] + 1.0).abs() < 1e-3, "open command came back as {}", chunk[2]);
}

/// A state target (`state_target_key`, what a policy's state decoder regresses from z) is the named feature at
/// frame t, normalised as the loader normalises that feature: named as the action, it is each chunk's first action.
#[test]
fn a_state_target_is_the_feature_at_t_normalised_like_the_rest() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    write(&root, &[20, 6, 12], wog_data::lerobot::ImageStorage::Png);
    let spec = SampleSpec { decode_future: false, state_target_key: Some("action".into()), ..SampleSpec::default() };
    let mix: wog_data::MixtureConfig =
        toml::from_str(&format!("[[datasets]]\nname = \"d\"\npath = \"{}\"\n", root.display())).unwrap();
    let mix = wog_data::Mixture::new(mix, None).unwrap();
    let cfg = wog_data::LoaderConfig { batch_size: 8, ..Default::default() };
    let loader = wog_data::Loader::from_mixture(&mix, std::path::Path::new("/"), &spec, cfg.clone()).unwrap();
    let b = loader.batch_at(0).unwrap();
    assert_eq!((b.state_target_dim, b.state_target.len(), b.state_dim), (3, 8 * 3, 0));
    for i in 0..8 {
        let first = &b.actions[i * 16 * 3..i * 16 * 3 + 3];
        assert_eq!(&b.state_target[i * 3..i * 3 + 3], first, "sample {i} at {:?}", b.positions[i]);
    }
    assert!(b.state_target.iter().any(|v| v.abs() > 0.1), "not all zeros: {:?}", b.state_target);
    // Chosen dims, in the order given.
    let picked = SampleSpec { state_target_dims: Some(vec![2, 0]), ..spec.clone() };
    let l = wog_data::Loader::from_mixture(&mix, std::path::Path::new("/"), &picked, cfg.clone()).unwrap();
    let p = l.batch_at(0).unwrap();
    assert_eq!(p.state_target_dim, 2);
    for i in 0..8 {
        assert_eq!(&p.state_target[i * 2..i * 2 + 2], &[b.state_target[i * 3 + 2], b.state_target[i * 3]]);
    }
    let past = SampleSpec { state_target_dims: Some(vec![3]), ..spec.clone() };
    let l = wog_data::Loader::from_mixture(&mix, std::path::Path::new("/"), &past, cfg.clone()).unwrap();
    let e = l.batch_at(0).unwrap_err().to_string();
    assert!(e.contains("state_target_dims") && e.contains("dim 3"), "{e}");
    let spec = SampleSpec { state_target_key: Some("observation.environment_state".into()), ..spec };
    let e = match wog_data::Loader::from_mixture(&mix, std::path::Path::new("/"), &spec, Default::default()) {
        Ok(l) => l.batch_at(0).map(|_| ()).unwrap_err().to_string(),
        Err(e) => e.to_string(),
    };
    assert!(e.contains("observation.environment_state"), "{e}");
}
