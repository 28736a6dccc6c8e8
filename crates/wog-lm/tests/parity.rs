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

fn copy_fixture(name: &str, tag: &str) -> PathBuf {
    let dst = std::env::temp_dir().join(format!("wog-lm-parity-{}-{tag}", std::process::id()));
    std::fs::create_dir_all(&dst).unwrap();
    for f in ["config.json", "model.safetensors"] {
        std::fs::copy(fixture(name).join(f), dst.join(f)).unwrap();
    }
    dst
}

/// Rewrites `dir/model.safetensors` through `edit` on its (name, tensor) list.
fn rewrite(dir: &std::path::Path, edit: impl Fn(&mut Vec<(String, Tensor)>)) {
    let st = SafetensorsFile::open(dir.join("model.safetensors")).unwrap();
    let mut ts: Vec<(String, Tensor)> = st.names().into_iter().map(|n| (n.clone(), st.get(&n).unwrap())).collect();
    drop(st);
    edit(&mut ts);
    wog_nn::io::save_safetensors(dir.join("model.safetensors"), &ts, Default::default()).unwrap();
}

fn load_err(dir: &std::path::Path) -> String {
    let e = load_hf_dir(dir, Device::Cpu, Kind::Float).err().expect("load must fail").to_string();
    assert!(!e.contains('\n') && e.contains(&dir.display().to_string()), "{e}");
    e
}

#[test]
fn bad_hf_folders_give_one_line_errors() {
    let d = copy_fixture("llama_theta", "missing");
    rewrite(&d, |ts| ts.retain(|(n, _)| n != "model.layers.1.mlp.up_proj.weight"));
    let e = load_err(&d);
    assert!(e.contains("model.layers.1.mlp.up_proj.weight") && e.contains("missing"), "{e}");

    let d = copy_fixture("llama_theta", "shape");
    rewrite(&d, |ts| {
        for (n, t) in ts.iter_mut() {
            if n == "model.layers.0.self_attn.k_proj.weight" {
                *t = t.narrow(0, 0, 16);
            }
        }
    });
    let e = load_err(&d);
    assert!(e.contains("model.layers.0.self_attn.k_proj.weight") && e.contains("shape"), "{e}");

    let d = copy_fixture("llama_theta", "truncated");
    let bytes = std::fs::read(d.join("model.safetensors")).unwrap();
    std::fs::write(d.join("model.safetensors"), &bytes[..bytes.len() / 2]).unwrap();
    let e = load_err(&d);
    assert!(e.contains("model.safetensors") && e.contains("truncated"), "{e}");

    let d = copy_fixture("llama_theta", "arch");
    let cfg = std::fs::read_to_string(d.join("config.json")).unwrap().replace("\"llama\"", "\"gpt_neox\"");
    std::fs::write(d.join("config.json"), cfg).unwrap();
    let e = load_err(&d);
    assert!(e.contains("config.json") && e.contains("unknown model_type `gpt_neox`"), "{e}");
}

#[test]
fn hf_tokenizer_json_round_trip_of_the_gguf_tokenizer() {
    // The GGUF-embedded tokenizer saved as tokenizer.json and read back through the HF path gives the same ids.
    let g = wog_lm::gguf::GgufFile::open(wog_lm::find_smollm2_gguf().unwrap()).unwrap();
    let tok = wog_lm::Tokenizer::from_gguf(&g).unwrap();
    let wog_lm::Tokenizer::Hf { tok: inner, .. } = &tok else { panic!("expected an HF tokenizer") };
    let dir = std::env::temp_dir().join(format!("wog-lm-tok-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    inner.save(dir.join("tokenizer.json"), false).unwrap();
    let back = wog_lm::Tokenizer::from_hf_file(dir.join("tokenizer.json")).unwrap();
    let text = "<|im_start|>user\nStack 3 cubes, then stop.<|im_end|>";
    assert_eq!(back.encode(text).unwrap(), tok.encode(text).unwrap());
    assert_eq!(back.vocab_size(), 49152);
    assert_eq!(back.decode(&back.encode("plain text").unwrap()).unwrap(), "plain text");
    let e = wog_lm::Tokenizer::from_hf_file(dir.join("nope.json")).unwrap_err().to_string();
    assert!(e.contains("nope.json") && !e.contains('\n'), "{e}");
}
