//! `with_global_rng`: a seed-then-draw sequence is not interleaved with another holder's draws. A binary of its own:
//! a test elsewhere that draws without the lock (most do) would interleave with the unlocked reference run.
use wog_nn::{manual_seed, with_global_rng, Device, Kind, Tensor};

/// Seed, then 200 small draws: the sequence one thread gets alone.
fn seeded_draws() -> Vec<f32> {
    with_global_rng(|| {
        manual_seed(42);
        (0..200)
            .map(|_| {
                std::thread::yield_now();
                f32::try_from(Tensor::randn([1], (Kind::Float, Device::Cpu))).unwrap()
            })
            .collect()
    })
}

#[test]
fn seeded_draws_under_the_global_rng_are_not_interleaved_across_threads() {
    let alone = seeded_draws();
    let threads: Vec<_> = (0..4).map(|_| std::thread::spawn(seeded_draws)).collect();
    for t in threads {
        assert_eq!(t.join().unwrap(), alone, "another thread's draws interleaved");
    }
    // Re-entrant: a nested call on the holding thread does not deadlock.
    assert_eq!(with_global_rng(|| with_global_rng(|| 3)), 3);
}
