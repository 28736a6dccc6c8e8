//! `--dtype auto` on the CPU decides on this policy's own chunk, timed in f32 and in bf16: the choice follows the
//! two times it reports, for a model of one camera and of two, and the probe leaves no trace in the counters.
use std::path::Path;
use wog_model::config::PolicyConfig;
use wog_model::Policy;
use wog_nn::Kind;
use wog_policy::{TrainedPolicy, AUTO_CHUNK_BF16_MAX_RATIO};

/// The two medians of a reason "dtype auto: K (a chunk took A ms in K against B in K' on N threads)", as
/// (f32 ms, bf16 ms).
fn times(reason: &str) -> (f64, f64) {
    let after = |key: &str| -> f64 {
        let word = reason.split(key).nth(1).and_then(|t| t.split_whitespace().next());
        word.and_then(|w| w.parse().ok()).unwrap_or_else(|| panic!("no number after `{key}` in {reason}"))
    };
    let (chosen, other) = (after("took "), after("against "));
    if reason.starts_with("dtype auto: bf16") {
        (other, chosen)
    } else {
        (chosen, other)
    }
}

#[test]
fn auto_picks_the_dtype_whose_chunk_is_faster() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/models/tiny.toml");
    for cameras in [1, 2] {
        let mut cfg = PolicyConfig::from_file(&path).unwrap();
        cfg.vlm.cameras = cameras;
        let policy = Policy::new(&cfg, wog_nn::Device::Cpu, 0).unwrap();
        let mut trained = TrainedPolicy::from_policy(policy, None);
        let (kind, reason) = trained.probe_chunk_dtype().unwrap();
        assert!(reason.starts_with("dtype auto: f32 (") || reason.starts_with("dtype auto: bf16 ("), "{reason}");
        let (f, b) = times(&reason);
        assert!(f > 0.0 && b > 0.0, "{reason}");
        let bf16 = b <= AUTO_CHUNK_BF16_MAX_RATIO * f;
        assert_eq!(kind, if bf16 { Kind::BFloat16 } else { Kind::Float }, "{reason}");
        assert_eq!(reason.starts_with("dtype auto: bf16"), bf16, "{reason}");
        assert_eq!(trained.stats(), (0, 0), "the probe's chunks are not counted");
        assert_eq!(trained.compute(), Kind::Float, "the probe only measures; the caller sets the dtype");
    }
}
