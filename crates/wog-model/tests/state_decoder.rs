//! The state decoder (an auxiliary loss regressing privileged state from z), behaviourally: it adds its
//! loss to the total, trains z through the VLM, stays out of acting, and asks for its target by name.
mod common;
use common::{batch, max_diff, tiny, wake_head};
use wog_model::config::StateDecoderConfig;
use wog_model::{Objective, Policy};
use wog_nn::{Device, Kind, Tensor};

fn with_decoder(dim: i64) -> wog_model::PolicyConfig {
    let mut cfg = tiny();
    cfg.state_decoder = Some(StateDecoderConfig { dim, hidden: 16, input: Default::default() });
    cfg
}

fn target(b: i64, dim: i64) -> Tensor {
    wog_nn::with_global_rng(|| {
        wog_nn::manual_seed(3);
        Tensor::rand([b, dim], (Kind::Float, Device::Cpu)) * 2.0 - 1.0
    })
}

/// Whether some parameter named `prefix…` has a non-zero gradient.
fn reached(p: &Policy, prefix: &str) -> bool {
    wog_nn::io::named_variables(&p.vs).iter().any(|(n, t)| {
        n.starts_with(prefix) && t.grad().defined() && f64::try_from(t.grad().abs().sum(Kind::Float)).unwrap() > 0.0
    })
}

#[test]
fn its_count_is_what_is_allocated_and_the_trainable_rule_follows_its_weight() {
    let cfg = with_decoder(5);
    let p = Policy::new(&cfg, Device::Cpu, 0).unwrap();
    let c = wog_model::params::count_params(&cfg).unwrap();
    let names = wog_nn::io::named_variables(&p.vs);
    let allocated: i64 =
        names.iter().filter(|(n, _)| n.starts_with("state_decoder.")).map(|(_, t)| t.numel() as i64).sum();
    assert_eq!(c.state_decoder as i64, allocated);
    assert_eq!(c.state_decoder, (64 * 16 + 16 + 16 * 5 + 5) as u64, "z (64) → 16 → 5, with biases");
    assert_eq!(c.trainable(), p.num_params(), "the whole trainable count includes it");
    let mut obj = Objective::vanilla();
    assert!(obj.trainable("state_decoder.fc1.weight"));
    obj.state_weight = 0.0;
    assert!(!obj.trainable("state_decoder.fc1.weight"));
}

#[test]
fn its_loss_joins_the_total_and_trains_z_through_the_vlm() {
    let cfg = with_decoder(5);
    let p = Policy::new(&cfg, Device::Cpu, 0).unwrap();
    let obj = Objective { state_weight: 0.5, ..Objective::vanilla() };
    p.apply_objective(&obj);
    let mut b = batch(&cfg, 3);
    b.state_target = Some(target(3, 5));
    wog_nn::manual_seed(9);
    let out = p.loss(&b, &obj).unwrap();
    let (tot, flow) = (f64::try_from(&out.total).unwrap(), f64::try_from(&out.flow).unwrap());
    let state = f64::try_from(out.state.as_ref().expect("a state loss")).unwrap();
    assert!(state > 0.0 && (tot - flow - 0.5 * state).abs() < 1e-6, "total {tot} = flow {flow} + 0.5 · {state}");
    // The state loss alone reaches the decoder and the LM that makes z.
    out.state.unwrap().backward();
    let reached = |prefix: &str| reached(&p, prefix);
    assert!(reached("state_decoder.fc2"), "the decoder trains");
    assert!(reached("vlm.language_model"), "its gradient reaches the LM through z");
    assert!(!reached("head."), "the state loss does not touch the action head");

    // At weight 0 the decoder does not train, so it does not run either: no state loss, the total is the flow's.
    let off = Objective { state_weight: 0.0, ..Objective::vanilla() };
    wog_nn::manual_seed(9);
    let out = p.loss(&b, &off).unwrap();
    assert!(out.state.is_none(), "no state loss at weight 0");
    assert_eq!(f64::try_from(&out.total).unwrap(), f64::try_from(&out.flow).unwrap());
}

#[test]
fn a_decoder_needs_its_target_by_name_and_never_changes_what_the_policy_does() {
    let cfg = with_decoder(4);
    let p = Policy::new(&cfg, Device::Cpu, 0).unwrap();
    let e = p.loss(&batch(&cfg, 2), &Objective::vanilla()).unwrap_err().to_string();
    assert!(e.contains("state_target_key"), "{e}");
    let mut b = batch(&cfg, 2);
    b.state_target = Some(target(2, 3));
    let e = p.loss(&b, &Objective::vanilla()).unwrap_err().to_string();
    assert!(e.contains("state_target"), "{e}");
    // The decoder is built after every other box, so the same seed gives the same other weights: acting is
    // the same chunk with and without it (it never runs at inference).
    let q = Policy::new(&tiny(), Device::Cpu, 0).unwrap();
    wake_head(&p);
    wake_head(&q);
    let s = cfg.vlm.image_size;
    let img = wog_nn::with_global_rng(|| {
        wog_nn::manual_seed(5);
        Tensor::randint(256, [2, s, s, 3], (Kind::Uint8, Device::Cpu))
    });
    let instr = vec!["reach the goal".to_string(), "push the puck".to_string()];
    let a = p.act_batch_seeded(&img, None, &instr, &[1, 2]).unwrap();
    let c = q.act_batch_seeded(&img, None, &instr, &[1, 2]).unwrap();
    assert_eq!(max_diff(&a, &c), 0.0);
}

#[test]
fn a_decoder_on_the_keypoints_trains_the_tower_and_not_the_lm() {
    let mut cfg = with_decoder(5);
    let e = Policy::new(&cfg, Device::Cpu, 0).err();
    assert!(e.is_none(), "reading z needs no tower");
    cfg.state_decoder.as_mut().unwrap().input = wog_model::config::StateDecoderInput::Keypoints;
    let e = Policy::new(&cfg, Device::Cpu, 0).err().expect("no keypoint tower").to_string();
    assert!(e.contains("vlm.keypoints"), "{e}");
    cfg.vlm.keypoints = Some(wog_model::config::KeypointConfig {
        channels: vec![4],
        kernels: vec![3],
        strides: vec![2],
        keypoints: 6,
        hidden: 8,
        tokens: 1,
        to_z: false,
    });
    let p = Policy::new(&cfg, Device::Cpu, 0).unwrap();
    let c = wog_model::params::count_params(&cfg).unwrap();
    assert_eq!(c.state_decoder, (12 * 16 + 16 + 16 * 5 + 5) as u64, "2 · 6 keypoint coordinates → 16 → 5");
    assert_eq!(c.trainable(), p.num_params());
    let obj = Objective::vanilla();
    p.apply_objective(&obj);
    let mut b = batch(&cfg, 3);
    b.state_target = Some(target(3, 5));
    let out = p.loss(&b, &obj).unwrap();
    out.state.unwrap().backward();
    let reached = |prefix: &str| reached(&p, prefix);
    assert!(reached("vlm.keypoint_tower.conv"), "the loss finds the state through the CNN");
    assert!(!reached("vlm.language_model"), "and does not cross the LM");
}
