//! `TrainedPolicy` acts through the native head (the DiT's integration on f32 buffers) and vision towers on
//! oneDNN's prepacked weights, and answers what the plain libtorch path answers for the same policy,
//! observations and seeds, batched or not.
use std::path::Path;
use wog_model::config::PolicyConfig;
use wog_model::Policy;
use wog_policy::TrainedPolicy;
use wog_serve::protocol::{ImageU8, Observation};

fn policy(cfg: &PolicyConfig) -> Policy {
    wog_nn::with_global_rng(|| {
        let p = Policy::new(cfg, wog_nn::Device::Cpu, 3).unwrap();
        // adaLN-Zero starts the head at a constant chunk: perturb it so the conditions reach the chunk.
        p.perturb_head(11, 0.05);
        p
    })
}

#[test]
fn acting_through_the_native_head_and_prepacked_towers_equals_plain_libtorch() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/models/tiny.toml");
    let cfg = PolicyConfig::from_file(&path).unwrap();
    let s = cfg.vlm.image_size as usize;
    // Towers are prepacked on the CPU at any thread count; two threads take oneDNN's parallel path.
    wog_nn::set_num_threads(2);
    let trained = TrainedPolicy::from_policy(policy(&cfg), None);
    assert!(trained.model().has_native_head(), "a wrapped policy acts through the native head");
    let towers = wog_policy::int8::quantisable_linears(&trained.model()).len();
    assert!(towers > 0);
    assert!(wog_policy::int8::quantisable_linears(&trained.model()).iter().all(|(_, l)| l.is_prepacked()));
    let reference = policy(&cfg);
    assert!(!reference.has_native_head());

    let obs: Vec<Observation> = ["reach the goal", "open the drawer", "push"]
        .iter()
        .enumerate()
        .map(|(k, p)| {
            let px = (0..s * s * 3).map(|i| ((i * (5 + k)) % 251) as u8).collect();
            let mut o = Observation::new(ImageU8::new(s, s, px).unwrap(), *p);
            o.noise_seed = Some(k as u64 + 1);
            o
        })
        .collect();
    let ours = trained.act_batch(&obs).unwrap();
    let images = trained.images(&obs).unwrap();
    let prompts: Vec<String> = obs.iter().map(|o| o.prompt.clone()).collect();
    let want = reference.act_batch_seeded(&images, None, &prompts, &[1, 2, 3]).unwrap();
    let want: Vec<f32> = Vec::try_from(&want.flatten(0, -1)).unwrap();
    let ours: Vec<f32> = ours.iter().flat_map(|c| c.data.clone()).collect();
    let diff = ours.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert_eq!(ours.len(), want.len());
    assert!(diff <= 1e-5, "native and libtorch chunks differ by {diff}");
    let spread = want.chunks(want.len() / 3).map(|c| c[0]).collect::<Vec<_>>();
    assert!((spread[0] - spread[1]).abs() > 1e-4, "the rows differ, so the comparison sees the conditions");
    // One observation alone answers as it does in the batch.
    let alone = trained.act(&obs[1]).unwrap();
    let row = &ours[alone.data.len()..2 * alone.data.len()];
    assert!(alone.data.iter().zip(row).all(|(a, b)| (a - b).abs() <= 1e-5));
}
