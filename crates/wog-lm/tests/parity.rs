//! Parity with transformers 5.27.1 on the fixtures of tools/fixtures/gen_lm.py (fixtures/lm/).
//! Tolerance: max |wog − transformers| ≤ 1e-4 in f32 on every hidden state and on the logits.

use std::path::PathBuf;
use wog_lm::pretrained::load_hf_dir;
use wog_lm::{ModelType, RopeScaling};
use wog_nn::io::SafetensorsFile;
use wog_nn::{Device, Kind, Tensor};

const TOL: f64 = 1e-4;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/lm").join(name)
}

/// max |a − b| over the positions where `mask` [b, s] is 1 (all when None).
fn max_err(a: &Tensor, b: &Tensor, mask: Option<&Tensor>) -> f64 {
    let d = (a - b).abs();
    let d = match mask {
        Some(m) => d * m.to_kind(Kind::Float).unsqueeze(-1),
        None => d,
    };
    d.max().double_value(&[])
}

fn check(name: &str) {
    let dir = fixture(name);
    let lm = load_hf_dir(&dir, Device::Cpu, Kind::Float).unwrap();
    let exp = SafetensorsFile::open(dir.join("expected.safetensors")).unwrap();
    for tag in ["plain", "padded"] {
        let ids = exp.get(&format!("{tag}.input_ids")).unwrap();
        let mask = exp.get(&format!("{tag}.attention_mask")).ok();
        let (out, logits) = lm.lm.forward(&ids, mask.as_ref()).unwrap();
        assert_eq!(out.hidden_states.len() as i64, lm.config.num_hidden_layers + 1);
        for (i, h) in out.hidden_states.iter().enumerate() {
            let e = exp.get(&format!("{tag}.hidden_states.{i}")).unwrap();
            let err = max_err(h, &e, mask.as_ref());
            assert!(err <= TOL, "{name} {tag} hidden_states.{i}: max abs err {err:e} > {TOL:e}");
        }
        let err = max_err(&logits, &exp.get(&format!("{tag}.logits")).unwrap(), mask.as_ref());
        assert!(err <= TOL, "{name} {tag} logits: max abs err {err:e} > {TOL:e}");
    }
}

#[test]
fn llama_with_top_level_rope_theta() {
    let cfg = wog_lm::LlamaConfig::from_file(fixture("llama_theta/config.json")).unwrap();
    assert_eq!((cfg.rope_theta, cfg.head_dim, cfg.tie_word_embeddings), (50000.0, 16, false));
    check("llama_theta");
}

#[test]
fn qwen2_with_transformers5_rope_parameters() {
    let cfg = wog_lm::LlamaConfig::from_file(fixture("qwen2_params/config.json")).unwrap();
    assert_eq!((cfg.model_type, cfg.rope_theta, cfg.tie_word_embeddings), (ModelType::Qwen2, 1e6, true));
    check("qwen2_params");
}

#[test]
fn llama3_rope_scaling() {
    let cfg = wog_lm::LlamaConfig::from_file(fixture("llama3_scaled/config.json")).unwrap();
    assert!(matches!(cfg.rope_scaling, RopeScaling::Llama3 { .. }));
    check("llama3_scaled");
}
