//! GGUF: dequantisation kernels against gguf-py (llama.cpp's reference), a tiny Llama written as GGUF
//! against transformers' hidden states, the real SmolLM2-135M-Instruct against transformers' greedy
//! continuation, and one-line errors for bad files.

use std::path::{Path, PathBuf};
use wog_lm::gguf::{dequantize, GgmlType};
use wog_lm::pretrained::{find_smollm2_gguf, load_gguf};
use wog_nn::io::{tensor_bytes, SafetensorsFile};
use wog_nn::{Device, Kind, Tensor};

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/lm")
}

#[test]
fn dequant_matches_gguf_py() {
    let f = SafetensorsFile::open(fixtures().join("dequant.safetensors")).unwrap();
    let kinds = [
        ("Q4_0", GgmlType::Q4_0),
        ("Q4_1", GgmlType::Q4_1),
        ("Q5_0", GgmlType::Q5_0),
        ("Q5_1", GgmlType::Q5_1),
        ("Q8_0", GgmlType::Q8_0),
        ("Q4_K", GgmlType::Q4K),
        ("Q5_K", GgmlType::Q5K),
        ("Q6_K", GgmlType::Q6K),
        ("F16", GgmlType::F16),
        ("BF16", GgmlType::BF16),
    ];
    for (name, ty) in kinds {
        let raw = tensor_bytes(&f.get(&format!("{name}.raw")).unwrap());
        let exp = f.get(&format!("{name}.f32")).unwrap().flatten(0, -1);
        let got = Tensor::from_slice(&dequantize(ty, &raw));
        assert_eq!(got.size(), exp.size(), "{name}");
        // Both sides compute the same f32 products; allow one rounding.
        let err = (&got - &exp).abs().max().double_value(&[]);
        let scale = exp.abs().max().double_value(&[]).max(1e-6);
        assert!(err <= 1e-6 * scale, "{name}: max abs err {err:e} (scale {scale})");
    }
}

/// A minimal GGUF v3 writer (F32 tensors only) for the tests.
enum Val {
    Str(&'static str),
    U32(u32),
    F32(f32),
}

fn gguf_bytes(kv: &[(&str, Val)], tensors: &[(String, Vec<i64>, Vec<f32>)]) -> Vec<u8> {
    let mut b = b"GGUF".to_vec();
    let s = |b: &mut Vec<u8>, t: &str| {
        b.extend((t.len() as u64).to_le_bytes());
        b.extend(t.as_bytes());
    };
    b.extend(3u32.to_le_bytes());
    b.extend((tensors.len() as u64).to_le_bytes());
    b.extend((kv.len() as u64).to_le_bytes());
    for (k, v) in kv {
        s(&mut b, k);
        match v {
            Val::Str(t) => {
                b.extend(8u32.to_le_bytes());
                s(&mut b, t);
            }
            Val::U32(x) => {
                b.extend(4u32.to_le_bytes());
                b.extend(x.to_le_bytes());
            }
            Val::F32(x) => {
                b.extend(6u32.to_le_bytes());
                b.extend(x.to_le_bytes());
            }
        }
    }
    let mut off = 0u64;
    for (name, shape, data) in tensors {
        s(&mut b, name);
        b.extend((shape.len() as u32).to_le_bytes());
        for d in shape.iter().rev() {
            b.extend((*d as u64).to_le_bytes());
        }
        b.extend(0u32.to_le_bytes());
        b.extend(off.to_le_bytes());
        off += (data.len() as u64 * 4).div_ceil(32) * 32;
    }
    while b.len() % 32 != 0 {
        b.push(0);
    }
    for (_, _, data) in tensors {
        let start = b.len();
        data.iter().for_each(|x| b.extend(x.to_le_bytes()));
        while (b.len() - start) % 32 != 0 {
            b.push(0);
        }
    }
    b
}

/// llama.cpp's `permute` of q/k rows (convert_hf_to_gguf.py).
fn permute(w: &Tensor, heads: i64) -> Tensor {
    let s = w.size();
    w.reshape([heads, 2, s[0] / heads / 2, s[1]]).transpose(1, 2).reshape(s.as_slice())
}

fn hf_to_gguf_name(n: &str) -> String {
    wog_lm::pretrained::gguf_name(n).unwrap()
}

/// The llama_theta fixture (transformers weights) as a GGUF file, q/k permuted as llama.cpp does.
fn llama_theta_gguf(drop: Option<&str>, reshape: Option<&str>) -> Vec<u8> {
    let st = SafetensorsFile::open(fixtures().join("llama_theta/model.safetensors")).unwrap();
    let mut tensors = vec![];
    let mut names = st.names();
    names.sort();
    for n in names {
        let g = hf_to_gguf_name(&n);
        if Some(g.as_str()) == drop {
            continue;
        }
        let mut t = st.get(&n).unwrap();
        if g.contains("attn_q.") {
            t = permute(&t, 4);
        } else if g.contains("attn_k.") {
            t = permute(&t, 2);
        }
        let mut shape = t.size();
        if Some(g.as_str()) == reshape {
            shape.reverse();
        }
        let data = Vec::<f32>::try_from(t.flatten(0, -1)).unwrap();
        tensors.push((g, shape, data));
    }
    let kv = [
        ("general.architecture", Val::Str("llama")),
        ("llama.block_count", Val::U32(3)),
        ("llama.context_length", Val::U32(128)),
        ("llama.embedding_length", Val::U32(48)),
        ("llama.feed_forward_length", Val::U32(80)),
        ("llama.attention.head_count", Val::U32(4)),
        ("llama.attention.head_count_kv", Val::U32(2)),
        ("llama.attention.key_length", Val::U32(16)),
        ("llama.attention.layer_norm_rms_epsilon", Val::F32(1e-5)),
        ("llama.rope.freq_base", Val::F32(50000.0)),
    ];
    gguf_bytes(&kv, &tensors)
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

fn tmp() -> PathBuf {
    std::env::temp_dir().join(format!("wog-lm-gguf-test-{}", std::process::id()))
}

#[test]
fn tiny_llama_gguf_matches_transformers() {
    let p = write(&tmp(), "llama_theta.gguf", &llama_theta_gguf(None, None));
    let lm = load_gguf(&p, Device::Cpu, Kind::Float).unwrap();
    assert!(lm.tokenizer.is_none());
    let exp = SafetensorsFile::open(fixtures().join("llama_theta/expected.safetensors")).unwrap();
    let (out, logits) = lm.lm.forward(&exp.get("plain.input_ids").unwrap(), None).unwrap();
    for (i, h) in out.hidden_states.iter().enumerate() {
        let err = (h - exp.get(&format!("plain.hidden_states.{i}")).unwrap()).abs().max().double_value(&[]);
        assert!(err <= 1e-4, "hidden_states.{i}: {err:e}");
    }
    let err = (logits - exp.get("plain.logits").unwrap()).abs().max().double_value(&[]);
    assert!(err <= 1e-4, "logits: {err:e}");
}

fn err_of(bytes: &[u8], name: &str) -> String {
    let p = write(&tmp(), name, bytes);
    let e = load_gguf(&p, Device::Cpu, Kind::Float).err().expect("load must fail").to_string();
    assert!(e.contains(&p.display().to_string()) && !e.contains('\n'), "{e}");
    e
}

#[test]
fn bad_gguf_files_give_one_line_errors() {
    let e = err_of(&llama_theta_gguf(Some("blk.1.ffn_up.weight"), None), "missing.gguf");
    assert!(e.contains("blk.1.ffn_up.weight") && e.contains("missing"), "{e}");
    let e = err_of(&llama_theta_gguf(None, Some("blk.2.attn_output.weight")), "shape.gguf");
    assert!(e.contains("blk.2.attn_output.weight") && e.contains("shape"), "{e}");
    let full = llama_theta_gguf(None, None);
    let e = err_of(&full[..full.len() - 100], "truncated.gguf");
    assert!(e.contains("truncated") && e.contains("tensor `"), "{e}");
    let e = err_of(&full[..40], "header.gguf");
    assert!(e.contains("truncated header"), "{e}");
    let e = err_of(&gguf_bytes(&[("general.architecture", Val::Str("gptneox"))], &[]), "arch.gguf");
    assert!(e.contains("unknown architecture `gptneox`"), "{e}");
    let e = err_of(b"PK\x03\x04 not a gguf at all", "zip.gguf");
    assert!(e.contains("not a GGUF file"), "{e}");
}

#[test]
fn smollm2_gguf_greedy_matches_transformers() {
    let reference: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixtures().join("smollm2_gguf.json")).unwrap()).unwrap();
    let ids =
        |v: &serde_json::Value| -> Vec<i64> { v.as_array().unwrap().iter().map(|x| x.as_i64().unwrap()).collect() };
    let path = find_smollm2_gguf().unwrap();
    assert_eq!(path.file_name().unwrap().to_str().unwrap(), reference["gguf_file"].as_str().unwrap());
    let lm = load_gguf(&path, Device::Cpu, Kind::Float).unwrap();
    assert_eq!(lm.config.num_params(), reference["num_params"].as_u64().unwrap());
    assert_eq!(lm.config.rope_theta, 100000.0);
    let tok = lm.tokenizer.as_ref().unwrap();
    for case in reference["tokenize"].as_array().unwrap() {
        let text = case["text"].as_str().unwrap();
        assert_eq!(tok.encode(text).unwrap(), ids(&case["ids"]), "tokenizer ids of {text:?}");
    }
    assert_eq!(tok.bos_id(), reference["bos_token_id"].as_i64());
    assert_eq!(tok.eos_id(), reference["eos_token_id"].as_i64());
    let prompt = ids(&reference["prompt_ids"]);
    let input = Tensor::from_slice(&prompt).unsqueeze(0);
    // First-step logits: same top-5 tokens, values within 1e-3 (30 layers of f32 after identical dequantisation).
    let (_, logits) = lm.lm.forward(&input, None).unwrap();
    let last = logits.get(0).get(prompt.len() as i64 - 1);
    let (vals, idx) = last.topk(5, -1, true, true);
    let fl = &reference["first_logits"];
    assert_eq!(Vec::<i64>::try_from(idx).unwrap(), ids(&fl["top5_ids"]));
    for (g, e) in Vec::<f32>::try_from(vals).unwrap().iter().zip(fl["top5_values"].as_array().unwrap()) {
        assert!((*g as f64 - e.as_f64().unwrap()).abs() < 1e-3, "top-5 logit {g} vs {e}");
    }
    let want = ids(&reference["greedy_new_ids"]);
    let got = lm.lm.generate_greedy(&input, None, want.len(), &[]).unwrap();
    assert_eq!(got[0], want, "greedy continuation");
    assert_eq!(tok.decode(&got[0]).unwrap(), reference["greedy_text"].as_str().unwrap());
}
