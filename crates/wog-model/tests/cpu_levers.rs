//! The CPU-size levers of issue 12, behaviourally: pooled vision tokens, hashed-word prompts, a state input
//! (proprioception / the privileged oracle), repeated flow draws per VLM forward.
mod common;
use common::{batch, max_diff, tiny, wake_head};
use wog_model::config::TokenizerSpec;
use wog_model::{Objective, Policy};
use wog_nn::{Device, Kind, Tensor};

fn images(n: i64, s: i64) -> Tensor {
    wog_nn::with_global_rng(|| {
        wog_nn::manual_seed(11);
        Tensor::randint(256, [n, s, s, 3], (Kind::Uint8, Device::Cpu))
    })
}

#[test]
fn pooled_tokens_shorten_the_prompt_and_cached_features_give_the_same_z() {
    let mut cfg = tiny();
    let p_full = Policy::new(&cfg, Device::Cpu, 0).unwrap();
    let grid = p_full.vlm.num_image_tokens();
    cfg.vlm.vision_pool = Some(2);
    let p = Policy::new(&cfg, Device::Cpu, 0).unwrap();
    let img = p.prepare_images(&images(2, cfg.vlm.image_size)).unwrap();
    let feats = p.vlm.vision_features(&img).unwrap();
    assert_eq!(feats.size()[1], grid, "the tower still gives its full grid (what the cache stores)");
    let instr = vec!["open the drawer".to_string(), "press a button".to_string()];
    let a = p.vlm.forward(&img, &instr, 4).unwrap().z;
    let b = p.vlm.forward_features(&feats, None, &instr, 4).unwrap().z;
    assert!(max_diff(&a, &b) < 1e-6, "live frame and cached features pool the same way");
    let pooled = wog_nn::layers::pool_token_grid(&feats, 2).unwrap();
    let c = p.vlm.forward_features(&pooled, None, &instr, 4).unwrap().z;
    assert!(max_diff(&a, &c) < 1e-6, "pre-pooled features pass through unchanged");
}

#[test]
fn hashed_words_make_one_token_per_word() {
    let mut cfg = tiny();
    cfg.vlm.tokenizer = TokenizerSpec::Words;
    let p = Policy::new(&cfg, Device::Cpu, 0).unwrap();
    let ids = p.vlm.prompt_ids("Push the puck to a goal.").unwrap();
    let words = cfg.vlm.prompt.replace("{instruction}", "push the puck to a goal").split_whitespace().count();
    assert_eq!(ids.len(), 1 + words, "BOS + one id per word of the prompt: {ids:?}");
}

#[test]
fn a_state_input_is_required_and_changes_the_chunk() {
    let mut cfg = tiny();
    cfg.head.state_dim = Some(3);
    let p = Policy::new(&cfg, Device::Cpu, 0).unwrap();
    wake_head(&p);
    let img = images(2, cfg.vlm.image_size);
    let instr = vec!["a".to_string(), "b".to_string()];
    let s1 = Tensor::from_slice(&[0.1f32, -0.5, 0.9, 0.1, -0.5, 0.9]).view([2, 3]);
    let s2 = Tensor::from_slice(&[-0.8f32, 0.4, 0.0, 0.7, 0.2, -0.3]).view([2, 3]);
    let a = p.act_batch_seeded(&img, Some(&s1), &instr, &[1, 2]).unwrap();
    let a_again = p.act_batch_seeded(&img, Some(&s1), &instr, &[1, 2]).unwrap();
    let b = p.act_batch_seeded(&img, Some(&s2), &instr, &[1, 2]).unwrap();
    assert_eq!(max_diff(&a, &a_again), 0.0);
    assert!(max_diff(&a, &b) > 1e-4, "the state reaches the head");
    let e = p.act_batch_seeded(&img, None, &instr, &[1, 2]).unwrap_err().to_string();
    assert!(e.contains("state"), "{e}");
    let e = p.act_batch_seeded(&img, Some(&s1.narrow(1, 0, 2)), &instr, &[1, 2]).unwrap_err().to_string();
    assert!(e.contains("state"), "{e}");
    // The oracle: z left out of the conditions; the chunk then does not depend on the image.
    cfg.head.condition_on_z = false;
    let o = Policy::new(&cfg, Device::Cpu, 0).unwrap();
    wake_head(&o);
    let other = images(2, cfg.vlm.image_size).flip([1]);
    let x = o.act_batch_seeded(&img, Some(&s1), &instr, &[1, 2]).unwrap();
    let y = o.act_batch_seeded(&other, Some(&s1), &instr, &[1, 2]).unwrap();
    assert!(max_diff(&x, &y) < 1e-6, "condition_on_z = false ignores the image");
}

#[test]
fn repeated_flow_draws_average_more_noise_samples_per_vlm_forward() {
    // With r draws the loss is a mean over r·b (τ, ε) pairs: its spread over RNG seeds shrinks (≈ 1/√r).
    let spread = |r: i64| {
        let mut cfg = tiny();
        cfg.head.train_repeats = r;
        let p = Policy::new(&cfg, Device::Cpu, 0).unwrap();
        wake_head(&p);
        wog_nn::manual_seed(5);
        let b = batch(&cfg, 4);
        let losses: Vec<f64> = (0..24)
            .map(|i| {
                wog_nn::manual_seed(100 + i);
                f64::try_from(p.loss(&b, &Objective::vanilla()).unwrap().flow).unwrap()
            })
            .collect();
        let m = losses.iter().sum::<f64>() / losses.len() as f64;
        (losses.iter().map(|l| (l - m).powi(2)).sum::<f64>() / losses.len() as f64).sqrt()
    };
    let (one, eight) = (spread(1), spread(8));
    assert!(eight < 0.7 * one, "8 draws per sample: spread {eight:.4} vs {one:.4} with one draw");
}

#[test]
fn a_keypoint_tower_reads_the_pixels_beside_the_towers_features() {
    let mut cfg = tiny();
    cfg.vlm.keypoints = Some(wog_model::config::KeypointConfig {
        channels: vec![4, 8],
        kernels: vec![3, 3],
        strides: vec![2, 1],
        keypoints: 4,
        hidden: 16,
        tokens: 2,
        to_z: false,
    });
    let p = Policy::new(&cfg, Device::Cpu, 0).unwrap();
    let counted = wog_model::params::count_params(&cfg).unwrap().vlm();
    assert_eq!(counted, wog_nn::params::count_where(&p.vs, |n| n.starts_with("vlm.")), "`wog params` counts the tower");
    let img = p.prepare_images(&images(2, cfg.vlm.image_size)).unwrap();
    let feats = p.vlm.vision_features(&img).unwrap();
    let instr = vec!["open the drawer".to_string(), "press a button".to_string()];
    let live = p.vlm.forward(&img, &instr, 4).unwrap().z;
    let cached = p.vlm.forward_features(&feats, Some(&img), &instr, 4).unwrap().z;
    assert!(max_diff(&live, &cached) < 1e-6, "a live frame and its cached features + pixels give the same z");
    // The same tower features with other pixels: z changes, so the tower is read.
    let other = p.vlm.forward_features(&feats, Some(&img.flip([3])), &instr, 4).unwrap().z;
    assert!(max_diff(&live, &other) > 1e-5, "the pixels reach z");
    let e = p.vlm.forward_features(&feats, None, &instr, 4).unwrap_err().to_string();
    assert!(e.contains("vlm.keypoints") && e.contains("pixels"), "{e}");
    // `to_z`: the same weights (same seed, no new parameters), and z gains the tokens' mean past the LM.
    let mut skip = cfg.clone();
    skip.vlm.keypoints.as_mut().unwrap().to_z = true;
    let q = Policy::new(&skip, Device::Cpu, 0).unwrap();
    let (tokens, _) = q.vlm.keypoints.as_ref().unwrap().forward(&img);
    let with_skip = q.vlm.forward_features(&feats, Some(&img), &instr, 4).unwrap().z;
    let expected = &live + tokens.mean_dim(1, false, Kind::Float);
    assert!(max_diff(&with_skip, &expected) < 1e-5, "to_z adds the tower's tokens to z");
    // Trained with the frozen tower's features cached: the flow loss reaches every weight of the keypoint tower.
    let obj = Objective::vanilla();
    p.apply_objective(&obj);
    wake_head(&p);
    let mut b = batch(&cfg, 2);
    b.vision_features = Some(feats.detach());
    b.future = None;
    p.loss(&b, &obj).unwrap().total.backward();
    let grads: Vec<(String, f64)> = wog_nn::io::named_variables(&p.vs)
        .into_iter()
        .filter(|(n, _)| n.starts_with("vlm.keypoint_tower."))
        .map(|(n, v)| (n, f64::try_from(v.grad().abs().sum(Kind::Double)).unwrap()))
        .collect();
    assert_eq!(grads.len(), 10);
    assert!(grads.iter().all(|(_, g)| *g > 0.0), "{grads:?}");
}
