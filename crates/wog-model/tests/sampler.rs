//! The inference sampler (`DitHead::sample_from`, which precomputes per chunk what does not depend on the sample)
//! integrates exactly the velocity the training path learns (`DitHead::velocity`): with seeded noise and every
//! parameter random (adaLN-Zero's zero init would make the velocity 0 and the test vacuous), its chunks equal a
//! plain Euler loop over `velocity` to 1e-5 — with one condition token (inference: z) and with several
//! (stage I's [z; O^c]), one action per DiT token and four, and with the global conditions in the adaLN too
//! (`adaln_conditions`: every row's modulations differ), from z or from a state token alone (the oracle). The
//! native head (`NativeHead`: the same integration on f32 buffers, what acting on the CPU uses) is held to the
//! same 1e-5 in every one of those cases.
use wog_model::config::HeadConfig;
use wog_model::head::{DitHead, NativeHead};
use wog_nn::{Device, Kind, Tensor, VarStore};

fn head(action_patch: i64, adaln: bool, state: bool) -> (VarStore, DitHead) {
    // CogACT-S's head settings (16 steps, 10 Euler steps, noise scale 1), at test width.
    let cfg = HeadConfig {
        hidden_size: 64,
        depth: 3,
        num_heads: 4,
        action_patch,
        adaln_conditions: adaln,
        state_dim: state.then_some(5),
        condition_on_z: !state,
        ..HeadConfig::cogact("S", 4).unwrap()
    };
    let vs = VarStore::new(Device::Cpu);
    let head = DitHead::new(vs.root(), &cfg, 24, 32, 16, 0);
    wog_nn::no_grad(|| {
        for (_, mut v) in vs.variables() {
            let r = v.randn_like() * 0.08;
            v.copy_(&r);
        }
    });
    (vs, head)
}

/// The training path's velocity, integrated step by step.
fn reference(head: &DitHead, cond: &Tensor, noise: &Tensor, steps: usize) -> Tensor {
    let b = cond.size()[0];
    let dt = 1.0 / steps as f64;
    let mut x = noise.shallow_clone();
    for i in 0..steps {
        let tau = Tensor::full([b], i as f64 * dt, (Kind::Float, Device::Cpu));
        x = &x + head.velocity(&x, &tau, cond) * dt;
    }
    x
}

fn check(action_patch: i64, oc_tokens: Option<i64>) {
    check_with(action_patch, oc_tokens, false, false)
}

fn check_with(action_patch: i64, oc_tokens: Option<i64>, adaln: bool, state: bool) {
    wog_nn::manual_seed(7);
    let (_vs, head) = head(action_patch, adaln, state);
    let z = Tensor::randn([3, 24], (Kind::Float, Device::Cpu));
    let s = Tensor::randn([3, 5], (Kind::Float, Device::Cpu));
    let oc = oc_tokens.map(|n| Tensor::randn([3, n, 32], (Kind::Float, Device::Cpu)));
    let cond = head.embed_conditions(&z, None, state.then_some(&s), oc.as_ref());
    let noise = Tensor::randn([3, 16, 4], (Kind::Float, Device::Cpu));
    let (ours, want) = wog_nn::no_grad(|| (head.sample_from(&cond, &noise, 10), reference(&head, &cond, &noise, 10)));
    let diff = f64::try_from((&ours - &want).abs().max()).unwrap();
    let moved = f64::try_from((&want - &noise).abs().max()).unwrap();
    eprintln!(
        "action_patch {action_patch}, O^c {oc_tokens:?}, adaLN conditions {adaln}, state {state}: max |planned - reference| {diff:.2e}, chunk moved {moved:.2}"
    );
    assert!(moved > 0.5, "the velocity is ~0 ({moved}): the comparison says nothing");
    assert!(diff <= 1e-5, "the planned sampler differs from the training path's velocity by {diff}");
    let native = NativeHead::new(&head, 10).unwrap();
    assert!(native.applies(&cond));
    let ours = wog_nn::no_grad(|| native.sample(&cond, &noise)).unwrap();
    let diff = f64::try_from((&ours - &want).abs().max()).unwrap();
    eprintln!("  native head: max |native - reference| {diff:.2e}");
    assert!(diff <= 1e-5, "the native head differs from the training path's velocity by {diff}");
}

#[test]
fn planned_sampler_equals_the_velocity_loop_with_z_alone() {
    check(1, None);
    check(4, None);
}

#[test]
fn planned_sampler_equals_the_velocity_loop_with_z_and_oc() {
    check(1, Some(16));
    check(4, Some(16));
}

#[test]
fn planned_sampler_equals_the_velocity_loop_with_the_conditions_in_the_adaln() {
    check_with(4, None, true, false);
    check_with(4, Some(16), true, false);
    check_with(1, None, true, true);
}
