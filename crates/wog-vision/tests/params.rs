//! Analytic parameter counts equal the allocated ones (tiny configs), and the paper-size presets have the
//! published sizes (counted without allocating).

use wog_nn::{params, Device, VarStore};
use wog_vision::*;

fn allocated<M>(build: impl FnOnce(wog_nn::Path) -> Result<M>) -> u64 {
    let vs = VarStore::new(Device::Cpu);
    build(vs.root()).unwrap();
    params::count(&vs)
}

#[test]
fn analytic_counts_equal_allocated_counts() {
    for cfg in [
        Dinov2Config::tiny(),
        Dinov2Config::tiny_reg(),
        Dinov2Config { use_swiglu_ffn: true, use_mask_token: false, ..Dinov2Config::tiny() },
    ] {
        assert_eq!(cfg.num_params(), allocated(|vs| Dinov2Model::new(vs, &cfg)), "{cfg:?}");
    }
    for cfg in [SiglipVisionConfig::tiny(), SiglipVisionConfig { vision_use_head: true, ..SiglipVisionConfig::tiny() }]
    {
        assert_eq!(cfg.num_params(), allocated(|vs| SiglipVisionModel::new(vs, &cfg)), "{cfg:?}");
    }
    for cfg in [TimmVitConfig::tiny_dino(), TimmVitConfig::tiny_siglip()] {
        assert_eq!(cfg.num_params(), allocated(|vs| TimmVit::new(vs, &cfg)), "{cfg:?}");
    }
    let p = PrismaticVisionConfig::tiny();
    assert_eq!(p.num_params(), allocated(|vs| PrismaticVision::new(vs, &p)));
    for cfg in [WanVaeConfig::tiny(), WanVaeConfig { base_dim: 8, num_res_blocks: 1, ..WanVaeConfig::tiny() }] {
        assert_eq!(cfg.num_params(), allocated(|vs| WanVaeEncoder::new(vs, &cfg)), "{cfg:?}");
    }
}

fn within(what: &str, n: u64, lo: f64, hi: f64) {
    let m = n as f64 / 1e6;
    eprintln!("{what}: {m:.1}M parameters");
    assert!(m >= lo && m <= hi, "{what}: {m:.2}M not in [{lo}, {hi}]M");
}

#[test]
fn paper_presets_have_published_sizes() {
    within("DINOv2 ViT-S/14", Dinov2Config::vit_s14().num_params(), 21.5, 22.5);
    within("DINOv2 ViT-B/14", Dinov2Config::vit_b14().num_params(), 85.5, 87.5);
    within("DINOv2 ViT-L/14 reg4", Dinov2Config::vit_l14_reg4().num_params(), 303.0, 306.0);
    within("DINOv2 ViT-g/14", Dinov2Config::vit_g14().num_params(), 1130.0, 1140.0);
    let so = SiglipVisionConfig::so400m_patch14_224();
    within(
        "SigLIP So400m/14 trunk",
        SiglipVisionConfig { vision_use_head: false, ..so.clone() }.num_params(),
        400.0,
        415.0,
    );
    within("SigLIP So400m/14 with head", so.num_params(), 420.0, 430.0);
    within("timm DINOv2-L reg4 @224", TimmVitConfig::vit_large_patch14_reg4_dinov2(224).num_params(), 303.0, 305.0);
    within("timm So400m @224", TimmVitConfig::vit_so400m_patch14_siglip(224).num_params(), 400.0, 415.0);
    let p = PrismaticVisionConfig::dinosiglip_224();
    assert_eq!(p.dim(), 1024 + 1152);
    within("Prismatic dinosiglip-224 vision", p.num_params(), 705.0, 720.0);
    within("Wan 2.1 VAE encoder", WanVaeConfig::wan21().num_params(), 10.0, 120.0);
}
