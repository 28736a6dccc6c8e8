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
    let b = p.vlm.forward_features(&feats, &instr, 4).unwrap().z;
    assert!(max_diff(&a, &b) < 1e-6, "live frame and cached features pool the same way");
    let pooled = wog_nn::layers::pool_token_grid(&feats, 2).unwrap();
    let c = p.vlm.forward_features(&pooled, &instr, 4).unwrap().z;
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
