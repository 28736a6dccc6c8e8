//! The feature cache's key (`FrozenEncoders::cache_key`). Alone in its binary: the tiny preset's encoder has
//! seeded random weights, and libtorch's generator is shared by the tests of one binary, which run in parallel.
mod common;
use common::tiny;
use wog_nn::Device;

#[test]
fn a_feature_cache_is_keyed_by_the_resolution_and_feature_layer_as_well_as_the_weights() {
    let key = |cfg: &wog_model::config::PolicyConfig| {
        wog_model::encoders::FrozenEncoders::for_policy(cfg, Device::Cpu, 0).unwrap().cache_key().unwrap()
    };
    let cfg = tiny();
    let (a, b) = (key(&cfg), key(&cfg));
    assert_eq!(a, b, "the same encoder, the same key");
    // The same weights (seed 0) at another input resolution: other features, so another cache.
    let mut other = tiny();
    other.vlm.image_size = 2 * cfg.vlm.image_size;
    assert_ne!(key(&cfg).1, key(&other).1);
    let mut other = tiny();
    other.future.encoders[0].image_size = Some(2 * cfg.vlm.image_size);
    assert_ne!(key(&cfg).1, key(&other).1);
    let mut other = tiny();
    other.future.encoders[0].second_to_last = !cfg.future.encoders[0].second_to_last;
    assert_ne!(key(&cfg).1, key(&other).1);
    // A middle block's features: another cache again.
    let mut other = tiny();
    other.future.encoders[0].block = Some(0);
    assert_ne!(key(&cfg).1, key(&other).1);
    // An encoder takes one feature layer. In this test, not one of its own: the key fingerprints weights drawn
    // from libtorch's global RNG, which a second test of this binary running beside it would draw from too.
    let mut cfg = tiny();
    cfg.future.encoders[0].second_to_last = true;
    cfg.future.encoders[0].block = Some(0);
    let Err(e) = wog_model::encoders::FrozenEncoders::for_policy(&cfg, Device::Cpu, 0) else {
        panic!("both layers were taken")
    };
    assert!(e.to_string().contains("second_to_last and block"), "{e}");
}
