//! Parity with the reference implementations on the fixtures of tools/fixtures/gen_vision.py
//! (transformers 5.27.1, timm 1.0.31, diffusers 0.43.0, torch 2.13.0). Tolerance: max abs error ≤ 1e-4 in f32.

mod common;
use common::{assert_close, fixture, get, io, sizes, TOL};
use wog_nn::{no_grad, Device, Tensor};
use wog_vision::{Dinov2Model, FeatureLayer, PrismaticVision, SiglipVisionModel, VisionEncoder, WanVaeEncoder};

fn check_dinov2(case: &str) {
    let m = Dinov2Model::from_pretrained(fixture(case), Device::Cpu).unwrap();
    let f = io(case);
    let sz = sizes(&f, "pixels_");
    assert!(sz.len() >= 2, "{case}: expected several input sizes");
    no_grad(|| {
        for s in &sz {
            let x = get(&f, &format!("pixels_{s}"));
            let last = m.forward(&x, FeatureLayer::Last).unwrap();
            assert_close(&format!("{case} {s} last_hidden_state"), &last.tokens, &get(&f, &format!("last_{s}")), TOL);
            let pooled = last.cls_token().unwrap();
            assert_close(&format!("{case} {s} pooler_output"), &pooled, &get(&f, &format!("pooled_{s}")), TOL);
            let pen = m.forward(&x, FeatureLayer::Penultimate).unwrap();
            assert_close(&format!("{case} {s} hidden_states[-2]"), &pen.tokens, &get(&f, &format!("penult_{s}")), TOL);
        }
    });
}

#[test]
fn dinov2_matches_transformers() {
    check_dinov2("dinov2");
}

#[test]
fn dinov2_swiglu_matches_transformers() {
    check_dinov2("dinov2_swiglu");
}

#[test]
fn dinov2_with_registers_matches_transformers() {
    check_dinov2("dinov2_reg");
}

/// `encode` of [0, 1] pixels = the HF forward of the ImageNet-normalised pixels, patch tokens only.
#[test]
fn dinov2_encode_applies_imagenet_norm_and_drops_prefix() {
    let m = Dinov2Model::from_pretrained(fixture("dinov2_reg"), Device::Cpu).unwrap();
    let f = io("dinov2_reg");
    no_grad(|| {
        let x = get(&f, "pixels_48x40");
        let mean = Tensor::from_slice(&[0.485f32, 0.456, 0.406]).view([1, 3, 1, 1]);
        let std = Tensor::from_slice(&[0.229f32, 0.224, 0.225]).view([1, 3, 1, 1]);
        let x01 = &x * &std + &mean;
        let tokens = m.encode(&x01);
        assert_eq!(tokens.size(), vec![2, m.num_tokens(48, 40), 32]);
        let want = get(&f, "last_48x40").narrow(1, 3, 30);
        assert_close("dinov2_reg encode", &tokens, &want, TOL);
    });
}

fn check_siglip(case: &str, head: bool) {
    let m = SiglipVisionModel::from_pretrained(fixture(case), Device::Cpu).unwrap();
    assert_eq!(m.has_head(), head, "{case}: head presence");
    let f = io(case);
    let native = m.cfg.image_size;
    no_grad(|| {
        for s in &sizes(&f, "pixels_") {
            let x = get(&f, &format!("pixels_{s}"));
            let interp = x.size()[2] != native || x.size()[3] != native;
            let last = m.forward(&x, FeatureLayer::Last, interp).unwrap();
            assert_close(&format!("{case} {s} last_hidden_state"), &last.tokens, &get(&f, &format!("last_{s}")), TOL);
            let pen = m.forward(&x, FeatureLayer::Penultimate, interp).unwrap();
            assert_close(&format!("{case} {s} hidden_states[-2]"), &pen.tokens, &get(&f, &format!("penult_{s}")), TOL);
            if head {
                let pooled = m.pool(&last.tokens).unwrap();
                assert_close(&format!("{case} {s} pooler_output"), &pooled, &get(&f, &format!("pooled_{s}")), TOL);
            }
        }
    });
}

#[test]
fn siglip_transformers5_layout_matches() {
    check_siglip("siglip", true);
}

#[test]
fn siglip_vision_model_prefix_layout_matches() {
    check_siglip("siglip_prefixed", true);
}

#[test]
fn siglip_without_head_matches() {
    check_siglip("siglip_nohead", false);
}

#[test]
fn prismatic_fused_towers_match_timm() {
    let m = PrismaticVision::from_pretrained(fixture("prismatic"), Device::Cpu).unwrap();
    let f = io("prismatic");
    no_grad(|| {
        let x = get(&f, "pixels6");
        let fused = m.forward(&x).unwrap();
        assert_close("prismatic dino penultimate", &fused.narrow(2, 0, 32), &get(&f, "dino_penult"), TOL);
        assert_close("prismatic siglip penultimate", &fused.narrow(2, 32, 48), &get(&f, "siglip_penult"), TOL);
        assert_close("prismatic fused", &fused, &get(&f, "fused"), TOL);
        assert_eq!(fused.size(), vec![2, m.num_patches(), m.dim()]);
        // the final-norm path of the DINO tower (timm forward_features)
        let last = m.featurizer.forward(&x.narrow(1, 0, 3), FeatureLayer::Last).unwrap();
        assert_close("prismatic dino forward_features", &last.tokens, &get(&f, "dino_last_normed"), TOL);
    });
}

#[test]
fn wan_vae_encoder_matches_diffusers() {
    let m = WanVaeEncoder::from_pretrained(fixture("wan_vae"), Device::Cpu).unwrap();
    let f = io("wan_vae");
    let sz = sizes(&f, "frames_");
    assert!(sz.len() >= 3);
    no_grad(|| {
        for s in &sz {
            let x = get(&f, &format!("frames_{s}"));
            let want = get(&f, &format!("mean_{s}"));
            let got = m.forward(&x).unwrap();
            assert_close(&format!("wan_vae {s} latent mean"), &got, &want, TOL);
        }
        // encode_clip: [B, T, 3, H, W] in [0, 1] -> latent positions flattened
        let x = get(&f, "frames_5x32x32");
        let tokens = m.encode_clip(&((x.permute([0, 2, 1, 3, 4]) + 1.0) / 2.0)).unwrap();
        assert_eq!(tokens.size(), vec![2, m.num_clip_tokens(5, 32, 32), 16]);
        assert_eq!(m.num_clip_tokens(5, 32, 32), 2 * 4 * 4);
        let want = get(&f, "mean_5x32x32").permute([0, 2, 3, 4, 1]).reshape([2, -1, 16]);
        assert_close("wan_vae encode_clip", &tokens, &want, TOL);
    });
}
