//! Bad files and inputs: one error line naming the file (or input) and the tensor; never a panic.

mod common;
use common::{fixture, scratch};
use std::collections::BTreeMap;
use wog_nn::io::{save_safetensors, SafetensorsFile};
use wog_nn::{Device, Kind, Tensor};
use wog_vision::{Dinov2Model, SiglipVisionModel, VisionEncoder, WanVaeEncoder};

/// Copies the dinov2 fixture into a scratch folder, rewriting its tensors with `edit`.
fn broken_copy(name: &str, edit: impl Fn(&mut Vec<(String, Tensor)>)) -> std::path::PathBuf {
    let src = fixture("dinov2");
    let dir = scratch(name);
    std::fs::copy(src.join("config.json"), dir.join("config.json")).unwrap();
    let f = SafetensorsFile::open(src.join("model.safetensors")).unwrap();
    let mut tensors: Vec<(String, Tensor)> = f.names().into_iter().map(|n| (n.clone(), f.get(&n).unwrap())).collect();
    edit(&mut tensors);
    save_safetensors(dir.join("model.safetensors"), &tensors, BTreeMap::new()).unwrap();
    dir
}

fn one_line(e: &impl std::fmt::Display) -> String {
    let s = e.to_string();
    assert!(!s.contains('\n'), "error is not one line: {s}");
    eprintln!("error line: {s}");
    s
}

#[test]
fn missing_tensor_names_file_and_tensor() {
    let dir = broken_copy("missing", |t| t.retain(|(n, _)| n != "encoder.layer.1.norm2.weight"));
    let e = Dinov2Model::from_pretrained(&dir, Device::Cpu).err().expect("must fail");
    let s = one_line(&e);
    assert!(
        s.contains("model.safetensors") && s.contains("encoder.layer.1.norm2.weight") && s.contains("missing"),
        "{s}"
    );
}

#[test]
fn wrong_shape_names_file_tensor_and_shapes() {
    let dir = broken_copy("shape", |t| {
        for (n, v) in t.iter_mut() {
            if n == "layernorm.weight" {
                *v = Tensor::zeros([31], (Kind::Float, Device::Cpu));
            }
        }
    });
    let e = Dinov2Model::from_pretrained(&dir, Device::Cpu).err().expect("must fail");
    let s = one_line(&e);
    assert!(
        s.contains("model.safetensors") && s.contains("layernorm.weight") && s.contains("[31]") && s.contains("[32]"),
        "{s}"
    );
}

#[test]
fn truncated_file_names_file_and_tensor() {
    let dir = scratch("truncated");
    let src = fixture("siglip");
    std::fs::copy(src.join("config.json"), dir.join("config.json")).unwrap();
    let bytes = std::fs::read(src.join("model.safetensors")).unwrap();
    std::fs::write(dir.join("model.safetensors"), &bytes[..bytes.len() * 2 / 3]).unwrap();
    let e = SiglipVisionModel::from_pretrained(&dir, Device::Cpu).err().expect("must fail");
    let s = one_line(&e);
    assert!(s.contains("model.safetensors") && s.contains("truncated") && s.contains("tensor `"), "{s}");
}

#[test]
fn wrong_architecture_and_missing_config() {
    let dir = scratch("arch");
    std::fs::copy(fixture("dinov2").join("model.safetensors"), dir.join("model.safetensors")).unwrap();
    let e = Dinov2Model::from_pretrained(&dir, Device::Cpu).err().expect("no config");
    assert!(one_line(&e).contains("config.json"));
    std::fs::write(dir.join("config.json"), r#"{"model_type": "vit", "hidden_size": 32}"#).unwrap();
    let e = Dinov2Model::from_pretrained(&dir, Device::Cpu).err().expect("wrong model_type");
    let s = one_line(&e);
    assert!(s.contains("config.json") && s.contains("`vit`"), "{s}");
    // a DINOv2 file is not a SigLIP file
    std::fs::copy(fixture("dinov2").join("config.json"), dir.join("config.json")).unwrap();
    let e = SiglipVisionModel::from_pretrained(&dir, Device::Cpu).err().expect("not siglip");
    let s = one_line(&e);
    assert!(s.contains("model.safetensors") && s.contains("patch_embedding"), "{s}");
}

#[test]
fn bad_inputs_say_what_was_expected() {
    let m = Dinov2Model::from_pretrained(fixture("dinov2"), Device::Cpu).unwrap();
    let gray = Tensor::zeros([1, 1, 32, 32], (Kind::Float, Device::Cpu));
    let s = one_line(&m.try_encode(&gray).err().unwrap());
    assert!(s.contains("pixels01") && s.contains("[batch, 3, H, W]"), "{s}");
    let tiny = Tensor::zeros([1, 3, 4, 4], (Kind::Float, Device::Cpu));
    assert!(one_line(&m.try_encode(&tiny).err().unwrap()).contains("≥ 8"));
    let vae = WanVaeEncoder::from_pretrained(fixture("wan_vae"), Device::Cpu).unwrap();
    let clip = Tensor::zeros([1, 4, 3, 16, 16], (Kind::Float, Device::Cpu));
    let s = one_line(&vae.encode_clip(&clip).err().unwrap());
    assert!(s.contains("frames01") && s.contains("1 + 4k"), "{s}");
}
