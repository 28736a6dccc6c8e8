//! Llama model mechanics on random tiny weights: parameter counts, shapes, masks and the KV cache.

use wog_lm::{LlamaConfig, LlamaForCausalLM, ModelType, RopeScaling};
use wog_nn::{Device, Kind, Tensor, VarStore};

fn tiny_model(cfg: &LlamaConfig) -> (VarStore, LlamaForCausalLM) {
    wog_nn::manual_seed(0);
    let vs = VarStore::new(Device::Cpu);
    let m = LlamaForCausalLM::new(vs.root(), cfg);
    (vs, m)
}

fn max_abs(a: &Tensor, b: &Tensor) -> f64 {
    (a - b).abs().max().double_value(&[])
}

#[test]
fn num_params_matches_allocation() {
    let mut qwen = LlamaConfig::tiny();
    qwen.model_type = ModelType::Qwen2;
    qwen.tie_word_embeddings = false;
    let mut biased = LlamaConfig::tiny();
    biased.attention_bias = true;
    biased.mlp_bias = true;
    for cfg in [LlamaConfig::tiny(), qwen, biased] {
        let (vs, _m) = tiny_model(&cfg);
        assert_eq!(cfg.num_params(), wog_nn::params::count(&vs), "{cfg:?}");
    }
}

#[test]
fn paper_size_counts() {
    assert_eq!(LlamaConfig::llama2_7b().num_params(), 6_738_415_616);
    // SmolLM2-135M: 134,515,008 parameters (tied embeddings).
    assert_eq!(LlamaConfig::smollm2_135m().num_params(), 134_515_008);
}

#[test]
fn hidden_states_shapes_and_last_is_normed() {
    let cfg = LlamaConfig::tiny();
    let (_vs, m) = tiny_model(&cfg);
    let ids = Tensor::from_slice(&[256i64, 72, 105, 33, 10, 20]).view([2, 3]);
    let (out, logits) = m.forward(&ids, None).unwrap();
    assert_eq!(out.hidden_states.len() as i64, cfg.num_hidden_layers + 1);
    for h in &out.hidden_states {
        assert_eq!(h.size(), [2, 3, cfg.hidden_size]);
    }
    assert_eq!(logits.size(), [2, 3, cfg.vocab_size]);
    assert_eq!(max_abs(&out.hidden_states[0], &m.model.embed(&ids)), 0.0);
    assert_eq!(max_abs(out.hidden_states.last().unwrap(), &out.last_hidden_state), 0.0);
}

#[test]
fn left_padding_does_not_change_real_tokens() {
    let cfg = LlamaConfig::tiny();
    let (_vs, m) = tiny_model(&cfg);
    let real = Tensor::from_slice(&[256i64, 5, 6, 7]).view([1, 4]);
    let padded = Tensor::from_slice(&[258i64, 258, 256, 5, 6, 7]).view([1, 6]);
    let mask = Tensor::from_slice(&[0i64, 0, 1, 1, 1, 1]).view([1, 6]);
    let a = m.model.forward_embeds(&m.model.embed(&real), None);
    let b = m.model.forward_embeds(&m.model.embed(&padded), Some(&mask));
    for (x, y) in a.hidden_states.iter().zip(&b.hidden_states) {
        assert!(max_abs(x, &y.narrow(1, 2, 4)) < 1e-5);
    }
    assert!(b.last_hidden_state.isfinite().all().int64_value(&[]) == 1, "padding rows must not produce NaN");
}

#[test]
fn kv_cache_generation_equals_reforward() {
    let cfg = LlamaConfig::tiny();
    let (_vs, m) = tiny_model(&cfg);
    let ids = Tensor::from_slice(&[258i64, 256, 40, 41, 256, 50, 51, 52]).view([2, 4]);
    let mask = Tensor::from_slice(&[0i64, 1, 1, 1, 1, 1, 1, 1]).view([2, 4]);
    let gen = m.generate_greedy(&ids, Some(&mask), 6, &[]).unwrap();
    // Reference: re-run the whole (growing) sequence each step without a cache.
    for row in 0..2 {
        let start = if row == 0 { 1 } else { 0 };
        let mut seq: Vec<i64> = Vec::<i64>::try_from(ids.get(row)).unwrap()[start..].to_vec();
        let mut expect = vec![];
        for _ in 0..6 {
            let t = Tensor::from_slice(&seq).unsqueeze(0);
            let (_, logits) = m.forward(&t, None).unwrap();
            let next = logits.get(0).get(seq.len() as i64 - 1).argmax(-1, false).int64_value(&[]);
            expect.push(next);
            seq.push(next);
        }
        assert_eq!(gen[row as usize], expect, "row {row}");
    }
}

#[test]
fn bf16_forward_runs_close_to_f32() {
    let cfg = LlamaConfig::tiny();
    let (mut vs, m) = tiny_model(&cfg);
    let ids = Tensor::from_slice(&[256i64, 1, 2, 3]).view([1, 4]);
    let (a, _) = m.forward(&ids, None).unwrap();
    vs.bfloat16();
    let (b, _) = m.forward(&ids, None).unwrap();
    assert_eq!(b.last_hidden_state.kind(), Kind::BFloat16);
    assert!(max_abs(&a.last_hidden_state, &b.last_hidden_state.to_kind(Kind::Float)) < 0.1);
}

#[test]
fn bad_inputs_are_errors() {
    let cfg = LlamaConfig::tiny();
    let (_vs, m) = tiny_model(&cfg);
    let e = m.model.try_forward_embeds(&Tensor::zeros([1, 3, 7], (Kind::Float, Device::Cpu)), None).unwrap_err();
    assert!(e.to_string().contains("embeds") && e.to_string().contains("64"), "{e}");
    let emb = Tensor::zeros([1, 3, 64], (Kind::Float, Device::Cpu));
    let e = m.model.try_forward_embeds(&emb, Some(&Tensor::ones([1, 4], (Kind::Int64, Device::Cpu)))).unwrap_err();
    assert!(e.to_string().contains("attention_mask"), "{e}");
    let e = m.forward(&Tensor::from_slice(&[1i64, 999]).view([1, 2]), None).unwrap_err();
    assert!(e.to_string().contains("token ids"), "{e}");
}

const BASE: &str = r#""vocab_size": 32, "hidden_size": 16, "intermediate_size": 32, "num_hidden_layers": 1,
    "num_attention_heads": 2, "num_key_value_heads": 1, "rms_norm_eps": 1e-6"#;

#[test]
fn config_rope_theta_both_forms() {
    let v4 =
        LlamaConfig::from_json(&format!(r#"{{{BASE}, "model_type": "llama", "rope_theta": 500000.0}}"#), "a").unwrap();
    assert_eq!(v4.rope_theta, 500000.0);
    let v5 = LlamaConfig::from_json(
        &format!(r#"{{{BASE}, "model_type": "qwen2", "rope_parameters": {{"rope_theta": 1000000.0, "rope_type": "default"}}}}"#),
        "b",
    )
    .unwrap();
    assert_eq!(v5.rope_theta, 1_000_000.0);
    assert_eq!(v5.model_type, ModelType::Qwen2);
    assert!(v5.qkv_bias() && !v5.o_bias());
    let l3 = LlamaConfig::from_json(
        &format!(
            r#"{{{BASE}, "rope_theta": 500000.0, "rope_scaling": {{"rope_type": "llama3", "factor": 8.0,
            "low_freq_factor": 1.0, "high_freq_factor": 4.0, "original_max_position_embeddings": 8192}}}}"#
        ),
        "c",
    )
    .unwrap();
    assert!(matches!(l3.rope_scaling, RopeScaling::Llama3 { .. }));
    // Round trip through our own serialisation.
    let back: LlamaConfig = serde_json::from_str(&serde_json::to_string(&l3).unwrap()).unwrap();
    assert_eq!(back, l3);
}

#[test]
fn config_errors_are_one_line_and_named() {
    let cases = [
        (format!(r#"{{{BASE}, "rope_parameters": {{"rope_type": "default"}}}}"#), "rope_theta"),
        (format!(r#"{{{BASE}, "rope_parameters": {{"rope_theta": 1e4, "rope_type": "yarn", "factor": 4}}}}"#), "yarn"),
        (format!(r#"{{{BASE}, "model_type": "gpt2"}}"#), "gpt2"),
        (format!(r#"{{{BASE}, "rope_theta": 1e4, "rope_parameters": {{"rope_theta": 1e5}}}}"#), "disagrees"),
        (r#"{"hidden_size": 16}"#.to_string(), "vocab_size"),
    ];
    for (json, needle) in cases {
        let e = LlamaConfig::from_json(&json, "dir/config.json").unwrap_err().to_string();
        assert!(e.starts_with("dir/config.json: ") && e.contains(needle) && !e.contains('\n'), "{e}");
    }
}
