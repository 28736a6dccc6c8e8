//! A VLM of two cameras (`vlm.cameras = 2`, e.g. a fixed view and a wrist camera): both reach the chunk, each
//! through the same tower and pooling, in order; cached features (camera after camera) act as the live frames do;
//! inputs of the wrong camera count are refused by name.
mod common;
use common::{batch, max_diff, tiny, wake_head};
use wog_model::{Objective, Policy};
use wog_nn::{Device, Kind, Tensor};

fn frames(n: i64, s: i64, seed: u64) -> Tensor {
    wog_nn::with_global_rng(|| {
        wog_nn::manual_seed(seed);
        Tensor::randint(256, [n, s, s, 3], (Kind::Uint8, Device::Cpu))
    })
}

fn two_cameras(pool: Option<i64>) -> Policy {
    let mut cfg = tiny();
    cfg.vlm.cameras = 2;
    cfg.vlm.vision_pool = pool;
    let p = Policy::new(&cfg, Device::Cpu, 0).unwrap();
    wake_head(&p);
    p
}

#[test]
fn both_cameras_reach_the_chunk_in_order() {
    let p = two_cameras(Some(2));
    let s = p.cfg.vlm.image_size;
    let (main, wrist, other) = (frames(2, s, 1), frames(2, s, 2), frames(2, s, 3));
    let pair = |a: &Tensor, b: &Tensor| Tensor::stack(&[a, b], 1); // [2, 2, s, s, 3]
    let instr = vec!["reach the goal".to_string(), "push the puck".to_string()];
    let act = |x: &Tensor| p.act_batch_seeded(x, None, &instr, &[5, 6]).unwrap();
    let a = act(&pair(&main, &wrist));
    assert_eq!(a.size(), [2, 16, p.cfg.head.action_dim]);
    assert_eq!(max_diff(&a, &act(&pair(&main, &wrist))), 0.0, "seeded: the same answer twice");
    assert!(max_diff(&a, &act(&pair(&main, &other))) > 1e-4, "the second camera reaches the chunk");
    assert!(max_diff(&a, &act(&pair(&other, &wrist))) > 1e-4, "so does the first");
    assert!(max_diff(&a, &act(&pair(&wrist, &main))) > 1e-4, "the cameras are not interchangeable");
    // The LM sees each camera's pooled grid: 2 cameras x 2x2 tokens.
    assert_eq!(p.vlm.num_lm_image_tokens(), 2 * 4);
    let out = p.vlm.forward(&p.prepare_images(&pair(&main, &wrist)).unwrap(), &instr, 4).unwrap();
    assert_eq!(out.image.size()[1], 8);
}

#[test]
fn cached_features_camera_after_camera_act_as_the_frames_do() {
    let p = two_cameras(Some(2));
    let s = p.cfg.vlm.image_size;
    let (main, wrist) = (frames(3, s, 4), frames(3, s, 5));
    let instr: Vec<String> = (0..3).map(|i| format!("task {i}")).collect();
    let live = p.vlm.forward(&p.prepare_images(&Tensor::stack(&[&main, &wrist], 1)).unwrap(), &instr, 4).unwrap();
    // What a feature cache per camera holds: each camera's full tower grid, concatenated on tokens.
    let f0 = p.vlm.tower_features(&p.prepare_frames(&main).unwrap()).unwrap();
    let f1 = p.vlm.tower_features(&p.prepare_frames(&wrist).unwrap()).unwrap();
    let cached = p.vlm.forward_features(&Tensor::cat(&[&f0, &f1], 1), None, &instr, 4).unwrap();
    assert!(max_diff(&live.z, &cached.z) < 1e-6, "z: {}", max_diff(&live.z, &cached.z));
    // The training loss from cached features runs at the shape the loader gives.
    let mut b = batch(&p.cfg, 3);
    b.images = Tensor::zeros([3, 2, 3, 0, 0], (Kind::Float, Device::Cpu));
    b.vision_features = Some(Tensor::cat(&[&f0, &f1], 1));
    b.future = None;
    let loss = p.loss(&b, &Objective::vanilla()).unwrap();
    assert!(loss.total.double_value(&[]).is_finite());
}

#[test]
fn the_wrong_camera_count_is_refused_by_name() {
    let p = two_cameras(None);
    let s = p.cfg.vlm.image_size;
    let e = p.act_batch_seeded(&frames(1, s, 6), None, &["a".to_string()], &[0]).unwrap_err().to_string();
    assert!(e.contains("cameras = 2"), "{e}");
    let mut b = batch(&p.cfg, 2); // one camera's images for a two-camera model
    let e = p.loss(&b, &Objective::vanilla()).unwrap_err().to_string();
    assert!(e.contains("batch.images"), "{e}");
    let f = p.vlm.tower_features(&p.prepare_frames(&frames(2, s, 7)).unwrap()).unwrap();
    b.vision_features = Some(f); // one camera's cached features
    let e = p.loss(&b, &Objective::vanilla()).unwrap_err().to_string();
    assert!(e.contains("batch.vision_features"), "{e}");
    let mut cfg = tiny();
    cfg.vlm.cameras = 2;
    cfg.vlm.keypoints = Some(Default::default());
    let e = Policy::new(&cfg, Device::Cpu, 0).err().unwrap().to_string();
    assert!(e.contains("vlm.cameras"), "{e}");
}
