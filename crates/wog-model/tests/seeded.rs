//! Seeded acting: a row's chunk depends only on its own image, instruction and seed — not on what it is batched
//! with, the batch order or libtorch's global RNG — so a server may fuse requests without changing any answer.
mod common;
use common::{max_diff, tiny, wake_head};
use wog_model::Policy;
use wog_nn::{Device, Kind, Tensor};

/// Batched kernels may reassociate float sums (different GEMM blocking for b = 1 and b = 4, masked padding of
/// shorter prompts), so rows agree to this absolute tolerance on actions of magnitude ~1, not bit for bit
/// (measured: at most 2.4e-7).
const TOL: f64 = 1e-5;

/// The tiny policy with its head woken (`common::wake_head`), so the chunk depends on the image and the prompt.
fn policy() -> Policy {
    let p = Policy::new(&tiny(), Device::Cpu, 3).unwrap();
    wake_head(&p);
    p
}

fn images(n: i64) -> Tensor {
    wog_nn::with_global_rng(|| {
        wog_nn::manual_seed(11);
        Tensor::randint(256, [n, 32, 32, 3], (Kind::Uint8, Device::Cpu))
    })
}

#[test]
fn batching_does_not_change_any_rows_answer() {
    let p = policy();
    let imgs = images(4);
    // Prompts of different lengths, so the batched VLM pass left-pads some of them.
    let prompts: Vec<String> =
        ["push", "open the top drawer of the cabinet", "pick up the red block and put it in the bowl", "reach"]
            .map(String::from)
            .to_vec();
    let seeds = [11u64, 22, 33, 44];
    let single: Vec<Tensor> = (0..4)
        .map(|i| {
            wog_nn::manual_seed(1000 + i as u64); // the global RNG must not matter
            p.act_seeded(&imgs.get(i), &prompts[i as usize], seeds[i as usize]).unwrap()
        })
        .collect();
    assert_eq!(single[0].size(), vec![16, 2]);
    let batched = p.act_batch_seeded(&imgs, None, &prompts, &seeds).unwrap();
    assert_eq!(batched.size(), vec![4, 16, 2]);
    for (i, s) in single.iter().enumerate() {
        let d = max_diff(&batched.get(i as i64), s);
        eprintln!("row {i}: max |batched - alone| = {d:e}");
        assert!(d <= TOL, "row {i}: batched vs alone differ by {d:e} (> {TOL:e})");
    }
    // Another composition and order: rows 2 and 0 with row 1's image under a new seed in between.
    let idx = Tensor::from_slice(&[2i64, 1, 0]);
    let mixed = p
        .act_batch_seeded(
            &imgs.index_select(0, &idx),
            None,
            &[prompts[2].clone(), prompts[1].clone(), prompts[0].clone()],
            &[33, 999, 11],
        )
        .unwrap();
    assert!(max_diff(&mixed.get(0), &single[2]) <= TOL, "row 2 changed when batched with others");
    assert!(max_diff(&mixed.get(2), &single[0]) <= TOL, "row 0 changed when batched with others");
    // The comparison is not vacuous: another seed, image or prompt gives another chunk.
    assert!(max_diff(&mixed.get(1), &single[1]) > 1e-2, "a different seed gave the same chunk");
    let other_img = p.act_seeded(&imgs.get(1), &prompts[0], 11).unwrap();
    assert!(max_diff(&other_img, &single[0]) > 1e-3, "a different image gave the same chunk");
    let other_prompt = p.act_seeded(&imgs.get(0), &prompts[1], 11).unwrap();
    assert!(max_diff(&other_prompt, &single[0]) > 1e-3, "a different prompt gave the same chunk");
}

#[test]
fn action_noise_is_a_fixed_standard_normal_stream() {
    let p = policy();
    let a = p.action_noise(5);
    assert_eq!(a.size(), vec![16, 2]);
    assert_eq!(a.kind(), Kind::Float);
    wog_nn::manual_seed(123);
    assert_eq!(max_diff(&a, &p.action_noise(5)), 0.0, "same seed, same noise, whatever the global RNG");
    assert!(max_diff(&a, &p.action_noise(6)) > 0.1);
    // 4096 chunks' worth of draws: mean ~0, std ~1 (5 standard errors of slack).
    let big = Tensor::cat(&(0..128u64).map(|s| p.action_noise(s).flatten(0, -1)).collect::<Vec<_>>(), 0);
    let n = big.size()[0] as f64;
    let mean = f64::try_from(big.mean(Kind::Float)).unwrap();
    let std = f64::try_from(big.std(true)).unwrap();
    assert!(mean.abs() < 5.0 / n.sqrt(), "mean {mean}");
    assert!((std - 1.0).abs() < 5.0 / (2.0 * n).sqrt(), "std {std}");
}

#[test]
fn seed_count_must_match_the_batch() {
    let p = policy();
    let e = p.act_batch_seeded(&images(2), None, &["a".into(), "b".into()], &[1]).unwrap_err().to_string();
    assert!(e.contains("seeds: got 1, expected one per image (2)"), "{e}");
}

#[test]
fn zero_sample_noise_makes_the_seed_irrelevant_and_scales_in_between() {
    let mut p = policy();
    let img = images(1).get(0);
    let a = p.act_seeded(&img, "push", 1).unwrap();
    let b = p.act_seeded(&img, "push", 2).unwrap();
    assert!(max_diff(&a, &b) > 1e-3, "seeds 1 and 2 gave the same chunk at full noise");
    p.cfg.head.sample_noise = 0.0;
    let a0 = p.act_seeded(&img, "push", 1).unwrap();
    let b0 = p.act_seeded(&img, "push", 2).unwrap();
    assert!(max_diff(&a0, &b0) <= TOL, "with sample_noise 0 the seed still changes the chunk");
    // Half the noise lands between the deterministic chunk and the full-noise one of the same seed.
    p.cfg.head.sample_noise = 0.5;
    let h = p.act_seeded(&img, "push", 1).unwrap();
    assert!(max_diff(&h, &a0) > 1e-4 && max_diff(&h, &a) > 1e-4, "sample_noise 0.5 equals an end point");
}

/// Every weight of `a` equals the same-named weight of `b`.
fn same_weights(a: &Policy, b: &Policy) -> bool {
    let (va, vb) = (wog_nn::io::named_variables(&a.vs), wog_nn::io::named_variables(&b.vs));
    va.len() == vb.len() && va.iter().zip(&vb).all(|((na, ta), (nb, tb))| na == nb && ta.equal(tb))
}

#[test]
fn a_policy_built_from_a_seed_is_the_same_while_another_thread_seeds_and_trains() {
    // The state decoder's CI failure: another test thread's `manual_seed`, batch and loss draws landed inside a
    // seeded build, so two policies from one seed differed. Each now holds the global generator.
    let cfg = tiny();
    let reference = Policy::new(&cfg, Device::Cpu, 3).unwrap();
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    let (stop, losses) = (AtomicBool::new(false), AtomicUsize::new(0));
    std::thread::scope(|s| {
        s.spawn(|| {
            let p = Policy::new(&cfg, Device::Cpu, 1).unwrap();
            let b = common::batch(&cfg, 2);
            while !stop.load(Ordering::Relaxed) {
                wog_nn::manual_seed(9);
                p.loss(&b, &wog_model::Objective::vanilla()).unwrap();
                losses.fetch_add(1, Ordering::Relaxed);
            }
        });
        while losses.load(Ordering::Relaxed) == 0 {
            std::thread::yield_now();
        }
        let builds = 20;
        for i in 0..builds {
            let q = Policy::new(&cfg, Device::Cpu, 3).unwrap();
            let same = same_weights(&q, &reference);
            if !same || i == builds - 1 {
                stop.store(true, Ordering::Relaxed);
            }
            assert!(same, "build {i} from seed 3 differs while another thread trains");
        }
    });
    assert!(losses.load(Ordering::Relaxed) > 1, "the other thread trained beside the builds");
    assert!(!same_weights(&Policy::new(&cfg, Device::Cpu, 4).unwrap(), &reference), "another seed, other weights");
}
