//! The loader is deterministic given a seed (whatever the worker count) and resumes exactly at a position; the
//! feature cache is read instead of decoding and is rebuilt when stale.

use std::sync::Arc;

use crate::common::*;
use wog_data::cache::FeatureCache;
use wog_data::{ActionTransform, Image, LeRobotDataset, Loader, LoaderConfig, SampleSpec, Source};

fn source(ds: Arc<LeRobotDataset>, cache: Option<Arc<FeatureCache>>) -> Source {
    let stats = ds.stats().unwrap().get("action").cloned();
    Source {
        name: "d".into(),
        dataset: ds,
        spec: SampleSpec::default(),
        has_actions: true,
        transform: ActionTransform::Identity,
        stats,
        cache,
        extra_caches: Vec::new(),
        frames: None,
        cache_current: false,
        draw_views: false,
        current_pixels: false,
        episode_weights: None,
    }
}

#[test]
fn deterministic_and_resumable() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    write(&root, &[10, 14, 8], wog_data::lerobot::ImageStorage::Png);
    let ds = Arc::new(LeRobotDataset::open(&root).unwrap());
    let mut cfg = LoaderConfig { batch_size: 4, workers: 1, seed: 3, ..Default::default() };
    cfg.augment.enabled = true;
    let mut a = Loader::new(vec![source(ds.clone(), None)], vec![1.0], cfg.clone()).unwrap();
    let seq: Vec<_> = (0..6).map(|_| a.next_batch().unwrap()).collect();
    assert_eq!(seq[0].images.len(), 4 * H * W * 3);
    assert_eq!(seq[0].actions.len(), 4 * 16 * 3);
    assert_eq!(seq[0].future.len(), 4 * 4 * H * W * 3);
    assert_ne!(seq[0].positions, seq[1].positions);
    cfg.workers = 3;
    let mut b = Loader::new(vec![source(ds.clone(), None)], vec![1.0], cfg.clone()).unwrap();
    for s in &seq[..3] {
        assert_eq!(&b.next_batch().unwrap(), s, "3 workers give the same batches");
    }
    let st = b.state();
    assert_eq!(st.position, 3);
    drop(b);
    let mut c = Loader::new(vec![source(ds.clone(), None)], vec![1.0], cfg.clone()).unwrap();
    c.restore(st).unwrap();
    for s in &seq[3..] {
        assert_eq!(&c.next_batch().unwrap(), s, "resumed batches match the uninterrupted run");
    }
    cfg.seed = 4;
    let mut d = Loader::new(vec![source(ds, None)], vec![1.0], cfg).unwrap();
    assert_ne!(d.next_batch().unwrap().positions, seq[0].positions);
}

/// A stand-in frozen encoder: 2 tokens x 3 dims from each frame's mean colour.
fn encoder(frames: &[Image]) -> wog_data::Result<Vec<f32>> {
    let mut out = Vec::new();
    for f in frames {
        let n = (f.height * f.width) as f32;
        let mut m = [0f32; 3];
        for p in f.data.chunks_exact(3) {
            for c in 0..3 {
                m[c] += p[c] as f32 / n;
            }
        }
        out.extend_from_slice(&m);
        out.extend(m.iter().map(|x| x / 2.0));
    }
    Ok(out)
}

#[test]
fn feature_cache_is_used_and_rebuilt_when_stale() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    write(&root, &[10, 6], wog_data::lerobot::ImageStorage::Png);
    let ds = Arc::new(LeRobotDataset::open(&root).unwrap());
    let cdir = FeatureCache::default_dir(&ds, "toy", "abc123");
    let mut calls = 0;
    let mut enc = |f: &[Image]| {
        calls += f.len();
        encoder(f)
    };
    let (cache, built) =
        FeatureCache::open_or_build(&cdir, &ds, "observation.image", "toy", "abc123", (2, 3), 4, None, &mut enc, None)
            .unwrap();
    assert!(built);
    let (_, built) =
        FeatureCache::open_or_build(&cdir, &ds, "observation.image", "toy", "abc123", (2, 3), 4, None, &mut enc, None)
            .unwrap();
    assert!(!built, "a valid cache is reused");
    assert_eq!(calls, 16, "the encoder ran once per frame");
    // Other weights: stale.
    let e = FeatureCache::open(&cdir, &ds, "toy", "other", None).err().unwrap();
    assert!(matches!(e, wog_data::DataError::StaleCache { .. }), "{e}");
    // The loader reads cached features for the future frames instead of decoding them.
    let cache = Arc::new(cache);
    let cfg = LoaderConfig { batch_size: 3, workers: 2, seed: 1, ..Default::default() };
    let mut l = Loader::new(vec![source(ds.clone(), Some(cache.clone()))], vec![1.0], cfg).unwrap();
    let b = l.next_batch().unwrap();
    assert!(b.future.is_empty());
    assert_eq!(b.feature_shape, (2, 3));
    assert_eq!(b.future_features.len(), 3 * 4 * 6);
    let (ep, t) = b.positions[0];
    let idx = (t + 4).min(ds.episode(ep).length - 1);
    let want = encoder(&[picture(ep, idx)]).unwrap();
    for (a, w) in b.future_features[..6].iter().zip(&want) {
        assert!((a - w).abs() <= w.abs() * 1e-3 + 1e-3, "f16 cache {a} vs {w}");
    }
    // The current frame can come from the cache too: nothing is decoded, its features are frame t's.
    let cfg = LoaderConfig { batch_size: 3, workers: 1, seed: 1, ..Default::default() };
    let cur = Source { cache_current: true, ..source(ds.clone(), Some(cache.clone())) };
    let mut lc = Loader::new(vec![cur], vec![1.0], cfg).unwrap();
    let bc = lc.next_batch().unwrap();
    assert!(bc.images.is_empty() && bc.future.is_empty() && (bc.height, bc.width) == (0, 0));
    assert_eq!(bc.image_features.len(), 3 * 6);
    let (ep, t) = bc.positions[1];
    let want = encoder(&[picture(ep, t)]).unwrap();
    for (a, w) in bc.image_features[6..12].iter().zip(&want) {
        assert!((a - w).abs() <= w.abs() * 1e-3 + 1e-3, "current-frame feature {a} vs {w}");
    }
    drop(lc);
    // With `current_pixels` (a keypoint tower trains on them) the same batch carries frame t's pixels too.
    let cfg = LoaderConfig { batch_size: 3, workers: 1, seed: 1, ..Default::default() };
    let px = Source { cache_current: true, current_pixels: true, ..source(ds.clone(), Some(cache.clone())) };
    let bp = Loader::new(vec![px], vec![1.0], cfg).unwrap().next_batch().unwrap();
    assert_eq!((bp.image_features.len(), bp.positions.clone()), (bc.image_features.len(), bc.positions.clone()));
    let frame = bp.images.len() / 3;
    let (ep, t) = bp.positions[1];
    assert_eq!(&bp.images[frame..2 * frame], &picture(ep, t).data[..], "the pixels are frame t's");
    // Another dataset version (one more episode written over it): stale, then rebuilt.
    drop(l);
    drop(cache);
    std::fs::remove_dir_all(root.join("data")).unwrap();
    std::fs::remove_dir_all(root.join("meta")).unwrap();
    write(&root, &[10, 6, 3], wog_data::lerobot::ImageStorage::Png);
    let ds2 = LeRobotDataset::open(&root).unwrap();
    let e = FeatureCache::open(&cdir, &ds2, "toy", "abc123", None).err().unwrap();
    assert!(matches!(e, wog_data::DataError::StaleCache { .. }), "{e}");
    let (c2, built) = FeatureCache::open_or_build(
        &cdir,
        &ds2,
        "observation.image",
        "toy",
        "abc123",
        (2, 3),
        4,
        None,
        &mut encoder,
        None,
    )
    .unwrap();
    assert!(built);
    assert_eq!(c2.meta.frames, 19);
}

/// A cache of augmented views (`CacheViews`): view 0 is the plain cache's frame, views 1.. are the encoder over
/// the seeded crops / jitters of that frame; other views make the cache stale; a training source draws its current
/// frame from all views, a held-out one (`draw_views` off) reads view 0 only; future frames are always view 0.
#[test]
fn augmented_views_are_cached_and_drawn_for_training_only() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    write(&root, &[10, 6], wog_data::lerobot::ImageStorage::Png);
    let ds = Arc::new(LeRobotDataset::open(&root).unwrap());
    let base = FeatureCache::default_dir(&ds, "toy", "abc123");
    let (plain, _) = FeatureCache::open_or_build(
        &base,
        &ds,
        "observation.image",
        "toy",
        "abc123",
        (2, 3),
        4,
        None,
        &mut encoder,
        None,
    )
    .unwrap();
    let views = wog_data::CacheViews::new(4, &wog_data::Augment::default(), 0).unwrap();
    assert!(wog_data::CacheViews::new(1, &wog_data::Augment::default(), 0).is_err());
    let vdir = views.dir(&base);
    assert_ne!(vdir, base);
    let mut calls = 0;
    let mut enc = |f: &[Image]| {
        calls += f.len();
        encoder(f)
    };
    let (cache, built) = FeatureCache::open_or_build(
        &vdir,
        &ds,
        "observation.image",
        "toy",
        "abc123",
        (2, 3),
        6,
        Some(&views),
        &mut enc,
        None,
    )
    .unwrap();
    assert!(built);
    let cache = Arc::new(cache);
    assert_eq!(calls, 16 * 4, "the encoder ran once per view of every frame");
    assert_eq!((cache.meta.frames, cache.meta.views()), (16, 4));
    let view = |g: usize, v: usize| {
        let mut out = Vec::new();
        cache.extend_view(g, v, &mut out);
        out
    };
    for g in 0..16 {
        assert_eq!(view(g, 0), plain.frame(g), "view 0 is the frame as recorded");
        assert_eq!(cache.frame(g), plain.frame(g));
    }
    // Views 1.. are the encoder over the seeded augmentations of the frame (frame 12 is episode 1's t = 2).
    let imgs = views.images(12, &picture(1, 2));
    assert_eq!(imgs.len(), 4);
    for v in 1..4 {
        let want = encoder(&imgs[v..v + 1]).unwrap();
        for (a, w) in view(12, v).iter().zip(&want) {
            assert!((a - w).abs() <= w.abs() * 1e-3 + 1e-3, "view {v}: {a} vs {w}");
        }
        assert_ne!(view(12, v), view(12, 0), "view {v} is not the frame itself");
    }
    // Another view set lives in a folder of its own; the same views are reused.
    let three = wog_data::CacheViews::new(3, &wog_data::Augment::default(), 0).unwrap();
    assert_ne!(three.dir(&base), vdir);
    assert_eq!(FeatureCache::views_dir(&ds, "toy", "abc123", Some(&views)), vdir);
    assert_eq!(FeatureCache::views_dir(&ds, "toy", "abc123", None), base);
    // Opened as one view or as other views, the cache is stale.
    for other in [None, Some(&three)] {
        let e = FeatureCache::open(&vdir, &ds, "toy", "abc123", other).err().unwrap();
        assert!(matches!(e, wog_data::DataError::StaleCache { .. }), "{e}");
    }
    let (_, built) = FeatureCache::open_or_build(
        &vdir,
        &ds,
        "observation.image",
        "toy",
        "abc123",
        (2, 3),
        6,
        Some(&views),
        &mut encoder,
        None,
    )
    .unwrap();
    assert!(!built, "the same views are reused");
    // Training draws the current frame from every view; held-out reads view 0; futures are view 0.
    let drawn = |draw_views: bool| {
        let cfg = LoaderConfig { batch_size: 8, workers: 1, seed: 2, ..Default::default() };
        let src = Source { cache_current: true, draw_views, ..source(ds.clone(), Some(cache.clone())) };
        let mut l = Loader::new(vec![src], vec![1.0], cfg).unwrap();
        let mut seen = [0usize; 4];
        for _ in 0..8 {
            let b = l.next_batch().unwrap();
            for (i, (ep, t)) in b.positions.iter().enumerate() {
                let g = ds.episode(*ep).from + t;
                let got = &b.image_features[i * 6..(i + 1) * 6];
                let v = (0..4).find(|&v| view(g, v) == got).expect("the features of one of the frame's views");
                seen[v] += 1;
                let f = (t + 4).min(ds.episode(*ep).length - 1);
                assert_eq!(&b.future_features[i * 4 * 6..i * 4 * 6 + 6], &plain.frame(ds.episode(*ep).from + f)[..]);
            }
        }
        seen
    };
    let train = drawn(true);
    assert!(train.iter().all(|&n| n >= 8), "64 training draws cover each of 4 views: {train:?}");
    assert_eq!(drawn(false), [64, 0, 0, 0], "held-out samples read the frame as recorded");
}

#[test]
fn episode_split_is_disjoint_and_the_loader_keeps_to_it() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    write(&root, &[5, 6, 7, 8, 9], wog_data::lerobot::ImageStorage::Png);
    let ds = Arc::new(LeRobotDataset::open(&root).unwrap());
    let train = wog_data::episode_split(&ds, 2, false);
    let held = wog_data::episode_split(&ds, 2, true);
    assert_eq!(train.len() + held.len(), ds.num_frames());
    assert!(train.iter().all(|g| !held.contains(g)));
    // Episodes 1 and 3 (every 2nd) are held out: 6 + 8 frames.
    assert_eq!(held.len(), 14);
    let cfg = LoaderConfig { batch_size: 8, workers: 1, seed: 5, ..Default::default() };
    let src = Source { frames: Some(Arc::new(held)), ..source(ds.clone(), None) };
    let mut l = Loader::new(vec![src], vec![1.0], cfg).unwrap();
    for _ in 0..4 {
        for (ep, _) in l.next_batch().unwrap().positions {
            assert!(ep == 1 || ep == 3, "drew episode {ep} outside the held-out split");
        }
    }
}

/// Episodes of task a (0, 2) and task b (1, 3), equal lengths: weighting a 3:1 gives it ~3/4 of the draws,
/// weight 0 removes b, the held-out split keeps the weights, and a task the dataset lacks is an error.
#[test]
fn task_weights_set_each_tasks_share_of_the_draws() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    write(&root, &[12, 12, 12, 12], wog_data::lerobot::ImageStorage::Png);
    let spec = SampleSpec { decode_future: false, ..SampleSpec::default() };
    let share_of_a = |weights: &str, every: Option<usize>| -> wog_data::Result<f64> {
        let mix: wog_data::MixtureConfig = toml::from_str(&format!(
            "[[datasets]]\nname = \"d\"\npath = \"{}\"\ntask_weights = {{ {weights} }}\n",
            root.display()
        ))
        .unwrap();
        let mix = wog_data::Mixture::new(mix, None).unwrap();
        let cfg = LoaderConfig { batch_size: 50, workers: 1, seed: 5, ..Default::default() };
        let mut l = Loader::from_mixture(&mix, std::path::Path::new("/"), &spec, cfg.clone())?;
        if let Some(every) = every {
            let s = &l.sources()[0];
            let frames = wog_data::episode_split(&s.dataset, every, false);
            l = Loader::new(vec![Source { frames: Some(Arc::new(frames)), ..s.clone() }], vec![1.0], cfg)?;
        }
        let mut a = 0usize;
        let mut n = 0usize;
        for _ in 0..40 {
            let b = l.next_batch()?;
            for ((ep, _), ins) in b.positions.iter().zip(&b.instructions) {
                assert_eq!(ins, if ep % 2 == 0 { "task a" } else { "task b" });
                if every == Some(4) {
                    assert_ne!(ep % 4, 3, "episode 3 is held out");
                }
                a += (ep % 2 == 0) as usize;
                n += 1;
            }
        }
        Ok(a as f64 / n as f64)
    };
    let even = share_of_a("", None).unwrap();
    assert!((even - 0.5).abs() < 0.05, "unweighted share {even}");
    let three = share_of_a("\"task a\" = 3.0", None).unwrap();
    assert!((three - 0.75).abs() < 0.04, "3:1 share {three}");
    assert_eq!(share_of_a("\"task b\" = 0.0", None).unwrap(), 1.0);
    // Training episodes 0, 1, 2 (episode 3 held out): a has 2 of them at weight 1, b one at weight 2 → 1/2.
    let split = share_of_a("\"task b\" = 2.0", Some(4)).unwrap();
    assert!((split - 0.5).abs() < 0.05, "split share {split}");
    let e = share_of_a("\"task c\" = 2.0", None).unwrap_err().to_string();
    assert!(e.contains("task c") && e.contains("task a"), "{e}");
    assert!(share_of_a("\"task a\" = -1.0", None).is_err());
    assert!(share_of_a("\"task a\" = 0.0, \"task b\" = 0.0", None).is_err());
}

/// A second camera (`extra_image_keys`): decoded, each sample's frames follow one another (main camera first);
/// from the caches, each sample's features are the main camera's then the wrist's, both of frame t, and the future
/// frames stay the main camera's. A missing camera cache is an error when the loader is made, not a silent single
/// camera.
#[test]
fn a_second_camera_follows_the_first_decoded_and_cached() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    let mut feats = features();
    let wrist = "observation.images.wrist";
    feats.0.push((wrist.into(), feats.0[0].1.clone()));
    let mut w = wog_data::LeRobotWriter::create(&root, feats, 10, wog_data::lerobot::ImageStorage::Png).unwrap();
    let mirror = |img: Image| Image::new(H, W, img.data.iter().map(|v| 255 - v).collect()).unwrap();
    for (e, len) in [9usize, 7].into_iter().enumerate() {
        for i in 0..len {
            w.add_frame(
                &[("action", &action(e, i))],
                &[("observation.image", &picture(e, i)), (wrist, &mirror(picture(e, i)))],
            )
            .unwrap();
        }
        w.save_episode("task a").unwrap();
    }
    w.finalize().unwrap();
    let ds = Arc::new(LeRobotDataset::open(&root).unwrap());
    let spec = SampleSpec { extra_image_keys: vec![wrist.into()], ..SampleSpec::default() };
    let cfg = LoaderConfig { batch_size: 3, workers: 1, seed: 2, ..Default::default() };
    let two = Source { spec: spec.clone(), ..source(ds.clone(), None) };
    let b = Loader::new(vec![two], vec![1.0], cfg.clone()).unwrap().next_batch().unwrap();
    assert_eq!((b.cameras, b.images.len()), (2, 3 * 2 * H * W * 3));
    let frame = H * W * 3;
    let (ep, t) = b.positions[1];
    assert_eq!(&b.images[2 * frame..3 * frame], &picture(ep, t).data[..], "sample 1, camera 0");
    assert_eq!(&b.images[3 * frame..4 * frame], &mirror(picture(ep, t)).data[..], "sample 1, camera 1");

    let base = FeatureCache::default_dir(&ds, "toy", "abc123");
    let build = |dir: &std::path::Path, key: &str| {
        let mut enc = encoder;
        FeatureCache::open_or_build(dir, &ds, key, "toy", "abc123", (2, 3), 4, None, &mut enc, None).unwrap().0
    };
    let main = Arc::new(build(&base, "observation.image"));
    let cam = FeatureCache::camera_dir(&base, wrist);
    assert_eq!(cam.file_name().unwrap().to_string_lossy(), format!("toy-abc123@{wrist}"));
    let cur = Source { spec: spec.clone(), cache_current: true, ..source(ds.clone(), Some(main.clone())) };
    let e = Loader::new(vec![cur.clone()], vec![1.0], cfg.clone()).err().unwrap().to_string();
    assert!(e.contains("extra cameras"), "{e}");
    let with = Source { extra_caches: vec![Arc::new(build(&cam, wrist))], ..cur };
    let bc = Loader::new(vec![with], vec![1.0], cfg).unwrap().next_batch().unwrap();
    assert!(bc.images.is_empty());
    assert_eq!(bc.image_features.len(), 3 * 2 * 6, "[3 samples, 2 cameras x 2 tokens, 3 dims]");
    let (ep, t) = bc.positions[2];
    let want = [encoder(&[picture(ep, t)]).unwrap(), encoder(&[mirror(picture(ep, t))]).unwrap()].concat();
    for (a, w) in bc.image_features[24..36].iter().zip(&want) {
        assert!((a - w).abs() <= w.abs() * 1e-3 + 1e-3, "sample 2's features, camera after camera: {a} vs {w}");
    }
    let idx = (t + 4).min(ds.episode(ep).length - 1);
    let fut = encoder(&[picture(ep, idx)]).unwrap();
    let got = &bc.future_features[2 * 4 * 6..2 * 4 * 6 + 6];
    assert!(got.iter().zip(&fut).all(|(a, w)| (a - w).abs() <= w.abs() * 1e-3 + 1e-3), "future: the main camera");
}

#[test]
fn two_builds_of_one_cache_at_once_both_succeed_and_agree() {
    // Two runs started on one dataset build its cache at the same time: here the second runs to the end while the
    // first is between batches. Each writes a temporary file of its own; with one shared name the second truncated
    // the first's and the first's rename then failed.
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    write(&root, &[10, 6], wog_data::lerobot::ImageStorage::Png);
    let ds = Arc::new(LeRobotDataset::open(&root).unwrap());
    let cdir = FeatureCache::default_dir(&ds, "toy", "abc123");
    let build = |enc: &mut dyn FnMut(&[Image]) -> wog_data::Result<Vec<f32>>| {
        FeatureCache::build(&cdir, &ds, "observation.image", "toy", "abc123", (2, 3), 4, None, enc, None)
    };
    let mut inner_done = false;
    let mut outer = |f: &[Image]| {
        if !inner_done {
            inner_done = true;
            build(&mut encoder).unwrap();
        }
        encoder(f)
    };
    let cache = build(&mut outer).unwrap();
    assert!(inner_done);
    let again = FeatureCache::open(&cdir, &ds, "toy", "abc123", None).unwrap();
    assert_eq!(again.meta.frames, 16);
    let frame = ds.episode_frames(1, "observation.image").unwrap()[2].clone();
    let want = encoder(std::slice::from_ref(&frame)).unwrap();
    let (a, b) = (cache.frame(12), again.frame(12));
    for (x, y) in a.iter().zip(&want).chain(b.iter().zip(&want)) {
        assert!((x - y).abs() < 1e-2, "{x} vs {y}");
    }
    let left: Vec<_> = std::fs::read_dir(&cdir).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(left.len(), 2, "only features.f16 and meta.json are left: {left:?}");
}
