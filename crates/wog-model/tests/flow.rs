//! The rectified-flow head alone, trained on a known 2-D mixture of Gaussians, samples it back.
use wog_model::config::{HeadConfig, TauSampling};
use wog_model::head::DitHead;
mod common;
use wog_nn::{Device, Kind, Tensor, VarStore};

/// Two modes at (±2, 0), std 0.3, equal weights.
fn mixture(n: i64) -> Tensor {
    let sign = Tensor::randint(2, [n, 1], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
    let centre = Tensor::cat(&[&sign * 2.0, sign.zeros_like()], 1);
    centre + Tensor::randn([n, 2], (Kind::Float, Device::Cpu)) * 0.3
}

#[test]
fn rectified_flow_learns_a_gaussian_mixture() {
    wog_nn::manual_seed(0);
    let cfg = HeadConfig {
        action_dim: 2,
        horizon: 1,
        action_patch: 1,
        hidden_size: 64,
        depth: 2,
        num_heads: 4,
        mlp_ratio: 4.0,
        sample_steps: 50,
        sample_noise: 1.0,
        tau_sampling: TauSampling::Uniform,
        train_repeats: 1,
        state_dim: None,
        condition_on_z: true,
        image_tokens: false,
        adaln_conditions: false,
    };
    let vs = VarStore::new(Device::Cpu);
    let head = DitHead::new(vs.root(), &cfg, 8, 32, 0, 0);
    let mut opt = common::Adam::new(vs.trainable_variables(), 2e-3);
    let z = Tensor::zeros([256, 8], (Kind::Float, Device::Cpu));
    let cond = |b: i64| head.embed_conditions(&z.narrow(0, 0, b), None, None, None);
    for _ in 0..1500 {
        let a = mixture(256).unsqueeze(1);
        let loss = head.flow_loss(&a, &cond(256), &Tensor::ones([256, 1], (Kind::Float, Device::Cpu)));
        opt.zero_grad();
        loss.backward();
        opt.step();
    }
    wog_nn::manual_seed(1);
    let s = wog_nn::no_grad(|| head.sample(&cond(256), 50)).squeeze_dim(1);
    let s = Tensor::cat(&[s, wog_nn::no_grad(|| head.sample(&cond(256), 50)).squeeze_dim(1)], 0);
    let x = s.select(1, 0);
    let y = s.select(1, 1);
    let right = x.gt(0.0);
    let frac_right = f64::try_from(right.to_kind(Kind::Float).mean(Kind::Float)).unwrap();
    let xr = x.masked_select(&right);
    let xl = x.masked_select(&right.logical_not());
    let mean = |t: &Tensor| f64::try_from(t.mean(Kind::Float)).unwrap();
    let std = |t: &Tensor| f64::try_from(t.std(true)).unwrap();
    // Tolerances: weights within 0.12 of 0.5; mode means within 0.25 of ±2; stds within [0.15, 0.5] of 0.3.
    assert!((frac_right - 0.5).abs() < 0.12, "mode weight {frac_right}");
    assert!((mean(&xr) - 2.0).abs() < 0.25, "right mode mean {}", mean(&xr));
    assert!((mean(&xl) + 2.0).abs() < 0.25, "left mode mean {}", mean(&xl));
    assert!(mean(&y).abs() < 0.15, "y mean {}", mean(&y));
    for (name, sd) in [("right x", std(&xr)), ("left x", std(&xl)), ("y", std(&y))] {
        assert!((0.15..0.5).contains(&sd), "{name} std {sd}, expected ≈ 0.3");
    }
}
