//! The LM config of an OpenVLA / Prismatic `config.json`: `text_config` over transformers' LlamaConfig defaults.
use wog_lm::LlamaConfig;

fn write(name: &str, text: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("wog-lm-openvla-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("config.json");
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn openvla_7b_text_config_is_llama2_7b_with_its_padded_vocab() {
    // openvla/openvla-7b stores only these four keys in text_config and relies on LlamaConfig's defaults.
    let p = write(
        "7b",
        r#"{"model_type": "openvla", "llm_backbone_id": "llama2-7b-pure", "pad_to_multiple_of": 64,
            "text_config": {"model_type": "llama", "pad_token_id": 32000, "torch_dtype": "bfloat16", "vocab_size": 32064}}"#,
    );
    let c = LlamaConfig::from_openvla_file(&p).unwrap();
    let l2 = LlamaConfig::llama2_7b();
    assert_eq!((c.hidden_size, c.intermediate_size, c.num_hidden_layers), (4096, 11008, 32));
    assert_eq!((c.num_attention_heads, c.num_key_value_heads, c.head_dim), (32, 32, 128));
    assert_eq!((c.vocab_size, c.rope_theta, c.rms_norm_eps), (32064, 10000.0, 1e-6));
    assert!(!c.tie_word_embeddings);
    // Llama-2-7B's 6,738,415,616 plus 64 padded rows in the embeddings and the untied head.
    assert_eq!(c.num_params(), l2.num_params() + 2 * 64 * 4096);
    assert_eq!(c.num_params(), 6_738_939_904);
}

#[test]
fn openvla_text_config_keeps_rope_parameters_and_names_the_file_in_errors() {
    let p = write(
        "tiny",
        r#"{"text_config": {"model_type": "llama", "vocab_size": 260, "hidden_size": 32, "intermediate_size": 64,
            "num_hidden_layers": 2, "num_attention_heads": 4, "num_key_value_heads": 2, "head_dim": null,
            "rope_parameters": {"rope_theta": 50000.0, "rope_type": "default"}}}"#,
    );
    let c = LlamaConfig::from_openvla_file(&p).unwrap();
    assert_eq!((c.rope_theta, c.head_dim, c.num_key_value_heads), (50000.0, 8, 2));
    let p = write("none", r#"{"timm_model_ids": ["a"]}"#);
    let e = LlamaConfig::from_openvla_file(&p).unwrap_err().to_string();
    assert!(e.contains("config.json") && e.contains("text_config") && !e.contains('\n'), "{e}");
    let p = write("bad", r#"{"text_config": {"model_type": "gpt2"}}"#);
    let e = LlamaConfig::from_openvla_file(&p).unwrap_err().to_string();
    assert!(e.contains("config.json") && e.contains("gpt2") && !e.contains('\n'), "{e}");
}
