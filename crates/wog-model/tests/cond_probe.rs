//! The DiT head must use its condition tokens: with z = one-hot(direction), the flow loss of a
//! 4-direction action chunk falls far below the loss of the unconditional marginal, one step a token or four.
use wog_model::config::{HeadConfig, TauSampling};
use wog_model::head::DitHead;
mod common;
use wog_nn::{Device, Kind, Tensor, VarStore};

#[test]
fn the_head_follows_its_conditions() {
    follows_conditions(1);
}

#[test]
fn the_head_follows_its_conditions_with_four_steps_a_token() {
    follows_conditions(4);
}

fn follows_conditions(action_patch: i64) {
    wog_nn::manual_seed(0);
    let cfg = HeadConfig {
        action_dim: 2,
        horizon: 16,
        action_patch,
        hidden_size: 64,
        depth: 2,
        num_heads: 4,
        mlp_ratio: 4.0,
        sample_steps: 10,
        sample_noise: 1.0,
        tau_sampling: TauSampling::Uniform,
        train_repeats: 1,
        state_dim: None,
        condition_on_z: true,
        image_tokens: false,
        adaln_conditions: false,
    };
    let vs = VarStore::new(Device::Cpu);
    let head = DitHead::new(vs.root(), &cfg, 4, 32, 0, 0);
    let mut opt = common::Adam::new(vs.trainable_variables(), 2e-3);
    let dirs = Tensor::from_slice(&[0.8f32, 0.0, -0.8, 0.0, 0.0, 0.8, 0.0, -0.8]).view([4, 2]);
    let mut last = vec![];
    for step in 1..=400 {
        let k = Tensor::randint(4, [64], (Kind::Int64, Device::Cpu));
        let z = Tensor::eye(4, (Kind::Float, Device::Cpu)).index_select(0, &k);
        let a = dirs.index_select(0, &k).unsqueeze(1).expand([64, 16, 2], false).contiguous();
        let cond = head.embed_conditions(&z, None, None, None);
        let loss = head.flow_loss(&a, &cond, &Tensor::ones([64, 16], (Kind::Float, Device::Cpu)));
        opt.zero_grad();
        loss.backward();
        opt.step();
        if step > 380 {
            last.push(f64::try_from(&loss).unwrap());
        }
    }
    let l = last.iter().sum::<f64>() / last.len() as f64;
    eprintln!("conditioned flow loss after 400 steps (action_patch {action_patch}): {l:.4}");
    assert!(l < 0.08, "the head ignores its condition: loss {l}");
    // Integrated from the noise mean (sample_noise = 0), each condition's chunk lands on its own direction.
    let z = Tensor::eye(4, (Kind::Float, Device::Cpu));
    let cond = head.embed_conditions(&z, None, None, None);
    let zero = Tensor::zeros([4, 16, 2], (Kind::Float, Device::Cpu));
    let chunk = wog_nn::no_grad(|| head.sample_from(&cond, &zero, 10)).mean_dim(1, false, Kind::Float);
    let err = f64::try_from((chunk - &dirs).abs().max()).unwrap();
    assert!(err < 0.2, "chunks from the noise mean miss their directions by {err}");
}
