//! Shapes of every module (tiny preset), analytic parameter counts, and bad-input errors.
mod common;
use std::path::Path;
use wog_model::config::PolicyConfig;
use wog_model::{Objective, Policy, PolicyBatch};
use wog_nn::{Device, Kind, Tensor};

use common::{batch, tiny};

#[test]
fn every_module_has_the_documented_shapes() {
    let cfg = tiny();
    let p = Policy::new(&cfg, Device::Cpu, 0).unwrap();
    let b = batch(&cfg, 3);
    let d = p.vlm.lm_cfg.hidden_size;
    let out = p.vlm.forward(&b.images, &b.instructions, 4).unwrap();
    assert_eq!(out.z.size(), vec![3, d]);
    assert_eq!(out.tail.size(), vec![3, 4, d]);
    // The cognition token is the last position: z is the last row of the tail.
    assert!(out.z.allclose(&out.tail.select(1, 3), 1e-6, 1e-6, false));
    let feats = p.future_features(&b).unwrap();
    assert_eq!(feats.len(), 1);
    assert_eq!(feats[0].size(), vec![3, 4, 16, 32], "dino-tiny: 4 frames × 4×4 patches × 32");
    let oc = p.future.forward(&feats).unwrap();
    assert_eq!(oc.size(), vec![3, 16, 32], "O^c is N×D = 16×32");
    let cond = p.head.embed_conditions(&out.z, None, None, Some(&oc));
    assert_eq!(cond.size(), vec![3, 17, 64], "[z; O^c]");
    let v = p.head.velocity(&b.actions, &Tensor::rand([3], (Kind::Float, Device::Cpu)), &cond);
    assert_eq!(v.size(), vec![3, 16, 2]);
    let pred = p.predictor.forward(&out.tail);
    assert_eq!(pred.len(), 1);
    assert_eq!(pred[0].size(), vec![3, 16, 32]);
    let img = Tensor::zeros([32, 32, 3], (Kind::Uint8, Device::Cpu));
    assert_eq!(p.act(&img, "pick the cup").unwrap().size(), vec![16, 2]);
    for obj in [Objective::stage1(), Objective::stage2(), Objective::vanilla()] {
        let l = p.loss(&b, &obj).unwrap();
        assert_eq!(l.total.size(), Vec::<i64>::new());
        assert_eq!(l.condition.is_some(), obj.condition_loss);
    }
}

#[test]
fn analytic_parameter_counts_match_the_allocated_ones() {
    counts_match(tiny());
    // A head over patches of 4 steps and with a state input (other embedder and output shapes).
    let mut cfg = tiny();
    cfg.head.action_patch = 4;
    cfg.head.state_dim = Some(5);
    counts_match(cfg.clone());
    // ... and one that cross-attends the LM's image positions, with and without pooling.
    cfg.head.image_tokens = true;
    counts_match(cfg.clone());
    cfg.vlm.vision_pool = Some(2);
    counts_match(cfg);
}

#[test]
fn image_tokens_are_each_rows_image_positions_whatever_its_padding() {
    let mut cfg = tiny();
    cfg.head.image_tokens = true;
    cfg.vlm.vision_pool = Some(2);
    // The bare instruction (the preset's template would truncate both prompts to the same 40 bytes).
    cfg.vlm.prompt = "{instruction}".into();
    let p = Policy::new(&cfg, Device::Cpu, 0).unwrap();
    let _g = wog_nn::no_grad_guard();
    let b = batch(&cfg, 2);
    // Prompts of different lengths: the shorter row is left-padded in the batch.
    let instructions = vec!["pick".to_string(), "pick the red cup up off the table".to_string()];
    let out = p.vlm.forward(&b.images, &instructions, 4).unwrap();
    let d = p.vlm.lm_cfg.hidden_size;
    assert_eq!(out.image.size(), vec![2, 4, d], "a 2×2 pool: 4 image tokens per row");
    for i in 0..2 {
        let alone = p.vlm.forward(&b.images.narrow(0, i, 1), &instructions[i as usize..=i as usize], 4).unwrap();
        let row = out.image.narrow(0, i, 1);
        assert!(row.allclose(&alone.image, 1e-4, 1e-5, false), "row {i}: not its image positions");
        assert!(out.z.narrow(0, i, 1).allclose(&alone.z, 1e-4, 1e-5, false));
    }
    // The image positions are not the cognition token's, and the head takes all of them beside z.
    assert!(!out.image.select(1, 3).allclose(&out.z, 1e-3, 1e-3, false));
    let cond = p.conditions(&out, None, None);
    assert_eq!(cond.size(), vec![2, 5, cfg.head.hidden_size], "[z; 4 image tokens]");
    let img = Tensor::zeros([32, 32, 3], (Kind::Uint8, Device::Cpu));
    assert_eq!(p.act(&img, "pick the cup").unwrap().size(), vec![16, 2]);
    let l = p.loss(&b, &Objective::vanilla()).unwrap();
    assert!(l.total.double_value(&[]).is_finite());
}

#[test]
fn an_action_patch_must_divide_the_horizon() {
    let mut cfg = tiny();
    cfg.head.action_patch = 3;
    let text = toml::to_string(&cfg).unwrap();
    let err = PolicyConfig::from_toml(&text, "x.toml").unwrap_err().to_string();
    assert!(err.contains("action_patch = 3") && err.contains("horizon = 16"), "{err}");
    cfg.head.action_patch = 4;
    assert!(PolicyConfig::from_toml(&toml::to_string(&cfg).unwrap(), "x.toml").is_ok());
}

fn counts_match(cfg: PolicyConfig) {
    let p = Policy::new(&cfg, Device::Cpu, 0).unwrap();
    let counts = wog_model::params::count_params(&cfg).unwrap();
    let allocated = |prefix: &str| wog_nn::params::count_where(&p.vs, |n| n.starts_with(prefix));
    assert_eq!(counts.vlm(), allocated("vlm."));
    assert_eq!(counts.future, allocated("future."));
    assert_eq!(counts.head, allocated("head."));
    assert_eq!(counts.predictor, allocated("predictor."));
    assert_eq!(counts.frozen, wog_nn::params::count(&p.frozen.vs));
}

#[test]
fn paper_presets_have_the_published_sizes() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/models");
    let cfg = PolicyConfig::from_file(&root.join("paper.toml")).unwrap();
    let c = wog_model::params::count_params(&cfg).unwrap();
    // OpenVLA-7B (Prismatic: DINOv2 ViT-L/14-reg + SigLIP So400m/14 fused, Llama-2 7B): 7,541,237,184.
    let openvla = c.openvla_checkpoint() as f64;
    assert!((openvla / 7_541_237_184.0 - 1.0).abs() < 0.01, "OpenVLA-size VLM: {openvla}");
    // CogACT's DiT sizes (depth/hidden/heads S 6/384/4, B 12/768/12, L 24/1024/16) grow as expected.
    let mut prev = 0;
    for s in ["S", "B", "L"] {
        let h = wog_model::config::HeadConfig::cogact(s, 7).unwrap();
        let n = wog_model::head::DitHead::num_params(&h, 4096, 32, 16, 0);
        assert!(n > prev, "DiT-{s}: {n}");
        prev = n;
    }
}

#[test]
fn bad_inputs_name_the_input_and_the_expectation() {
    let cfg = tiny();
    let p = Policy::new(&cfg, Device::Cpu, 0).unwrap();
    let err = |b: PolicyBatch| p.loss(&b, &Objective::stage1()).unwrap_err().to_string();

    let mut b = batch(&cfg, 2);
    b.images = Tensor::rand([2, 3, 24, 24], (Kind::Float, Device::Cpu));
    let e = err(b);
    assert!(e.contains("batch.images") && e.contains("[2, 3, 32, 32]"), "{e}");

    let mut b = batch(&cfg, 2);
    b.actions = Tensor::rand([2, 16, 7], (Kind::Float, Device::Cpu));
    let e = err(b);
    assert!(e.contains("batch.actions") && e.contains("[2, 16, 2]"), "{e}");

    let mut b = batch(&cfg, 2);
    b.instructions[1] = "  ".into();
    let e = err(b);
    assert!(e.contains("batch.instructions[1]") && e.contains("empty"), "{e}");

    let b = batch(&cfg, 2);
    let _ = b.actions.get(0).get(3).get(1).fill_(f64::NAN);
    let e = err(b);
    assert!(e.contains("batch.actions") && e.contains("NaN"), "{e}");

    let mut b = batch(&cfg, 2);
    b.future = None;
    let e = err(b);
    assert!(e.contains("batch.future"), "{e}");

    let e = p.act(&Tensor::zeros([28, 28, 3], (Kind::Uint8, Device::Cpu)), "x").unwrap_err().to_string();
    assert!(e.contains("image") && e.contains("32, 32, 3"), "{e}");
    let e = p.act(&Tensor::zeros([32, 32, 3], (Kind::Float, Device::Cpu)), "x").unwrap_err().to_string();
    assert!(e.contains("uint8"), "{e}");
    let e = p.act(&Tensor::zeros([32, 32, 3], (Kind::Uint8, Device::Cpu)), "").unwrap_err().to_string();
    assert!(e.contains("instruction"), "{e}");
}
