//! Mixture presets parse with the paper's names and ratios; sampling frequencies match the weights
//! (chi-square over 100k draws); proportional-to-size mode.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use wog_data::{MixMode, Mixture};

fn preset(name: &str) -> std::path::PathBuf {
    std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/mixtures").join(name)
}

#[test]
fn oxe_presets_match_the_paper() {
    let m = Mixture::load(&preset("oxe_wog.toml")).unwrap();
    assert_eq!(m.config.datasets.len(), 26);
    assert_eq!(m.config.datasets[0].name, "Fractal");
    assert_eq!(m.config.datasets[0].weight, 0.140639);
    assert_eq!(m.config.datasets[25].name, "DROID");
    assert!((m.probs.iter().sum::<f64>() - 1.0).abs() < 1e-12);
    let h = Mixture::load(&preset("oxe_wog_human.toml")).unwrap();
    assert_eq!(h.config.datasets.len(), 27);
    let last = h.config.datasets.last().unwrap();
    assert_eq!((last.name.as_str(), last.weight, last.has_actions), ("Human Manip. Data", 0.167972, false));
    assert!(h.config.datasets.iter().any(|d| d.name == "Berkeley Autolab UR5" && d.weight == 0.011192));
}

/// Pearson chi-square with k-1 degrees of freedom against the 0.999 quantile (Wilson-Hilferty).
fn chi2_ok(counts: &[u64], probs: &[f64], n: u64) -> (f64, f64) {
    let stat: f64 = counts.iter().zip(probs).map(|(&c, &p)| (c as f64 - n as f64 * p).powi(2) / (n as f64 * p)).sum();
    let k = (probs.len() - 1) as f64;
    let z = 3.09; // 0.999
    let crit = k * (1.0 - 2.0 / (9.0 * k) + z * (2.0 / (9.0 * k)).sqrt()).powi(3);
    (stat, crit)
}

#[test]
fn sampling_frequencies_match_weights() {
    for name in ["oxe_wog.toml", "oxe_wog_human.toml"] {
        let m = Mixture::load(&preset(name)).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let n = 100_000;
        let mut counts = vec![0u64; m.probs.len()];
        for _ in 0..n {
            counts[m.sample(&mut rng)] += 1;
        }
        let (stat, crit) = chi2_ok(&counts, &m.probs, n);
        assert!(stat < crit, "{name}: chi2 {stat} >= {crit}");
        // And a wrong distribution is rejected by the same bound (the test can fail).
        let uniform = vec![1.0 / m.probs.len() as f64; m.probs.len()];
        let (bad, _) = chi2_ok(&counts, &uniform, n);
        assert!(bad > crit);
    }
}

#[test]
fn proportional_to_sample_count() {
    let cfg: wog_data::MixtureConfig = toml::from_str(
        "mode = \"proportional\"\n[[datasets]]\nname = \"a\"\n[[datasets]]\nname = \"b\"\n[[datasets]]\nname = \"c\"\n",
    )
    .unwrap();
    assert_eq!(cfg.mode, MixMode::Proportional);
    assert!(Mixture::new(cfg.clone(), None).is_err());
    let m = Mixture::new(cfg, Some(&[100, 300, 600])).unwrap();
    assert_eq!(m.probs, vec![0.1, 0.3, 0.6]);
    let e = toml::from_str::<wog_data::MixtureConfig>("[[datasets]]\nname = \"a\"\nwieght = 2\n").unwrap_err();
    assert!(e.to_string().contains("wieght"));
}
