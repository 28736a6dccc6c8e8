//! Loader benchmark (not a test): load time, first-forward time, the median of the next 5 forwards and the
//! peak RSS of every pretrained loader, each in a fresh child process so that its VmHWM is its own:
//! the vision towers, the causal LMs, and the whole VLM as the policy config builds it (OpenVLA-layout
//! checkpoint; SmolLM2-135M GGUF + its tokenizer behind a tiny tower).
//!
//!     cargo run -p wog-model --example loader_bench -- [--out bench/results/loaders.md]

use std::path::PathBuf;
use std::time::Instant;
use wog_model::config::{PolicyConfig, VlmConfig};
use wog_model::encoders;
use wog_nn::{Device, Kind, Tensor, VarStore};
use wog_vision::{Dinov2Model, PrismaticVision, SiglipVisionModel, VisionEncoder, WanVaeEncoder};

type Res<T> = std::result::Result<T, Box<dyn std::error::Error>>;

const CASES: &[&str] = &[
    "baseline",
    "dinov2",
    "dinov2_reg",
    "siglip",
    "siglip_prefixed",
    "prismatic",
    "wan_vae",
    "llama_theta",
    "qwen2_params",
    "llama3_scaled",
    "smollm2-gguf",
    "vlm-openvla_tiny",
    "vlm-smollm2",
];

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn peak_rss_mib() -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find(|l| l.starts_with("VmHWM:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse::<f64>().ok())
        .map(|kb| kb / 1024.0)
        .unwrap_or(f64::NAN)
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// (what, params, input, forward closure) after loading.
type Loaded = (String, u64, String, Box<dyn Fn()>);

fn load(case: &str) -> Res<Loaded> {
    let v = root().join("fixtures/vision");
    let lm = root().join("fixtures/lm");
    let dev = Device::Cpu;
    let img = |b: i64, s: i64| Tensor::rand([b, 3, s, s], (Kind::Float, dev));
    Ok(match case {
        "baseline" => {
            let x = Tensor::zeros([1], (Kind::Float, dev));
            ("libtorch only (no model)".into(), 0, "-".into(), Box::new(move || drop(&x + 1.0)))
        }
        "dinov2" | "dinov2_reg" => {
            let m = Dinov2Model::from_pretrained(v.join(case), dev)?;
            let x = img(1, 32);
            let n = wog_nn::params::count(&m.vs);
            ("HF Dinov2Model safetensors".into(), n, "1x3x32x32".into(), Box::new(move || drop(m.encode(&x))))
        }
        "siglip" | "siglip_prefixed" => {
            let m = SiglipVisionModel::from_pretrained(v.join(case), dev)?;
            let x = img(1, 32);
            let n = wog_nn::params::count(&m.vs);
            ("HF SiglipVisionModel safetensors".into(), n, "1x3x32x32".into(), Box::new(move || drop(m.encode(&x))))
        }
        "prismatic" => {
            let m = PrismaticVision::from_pretrained(v.join(case), dev)?;
            let x = Tensor::randn([1, 6, 32, 32], (Kind::Float, dev));
            let n = wog_nn::params::count(&m.vs);
            let f = move || drop(m.forward(&x).expect("forward"));
            ("OpenVLA timm towers (fused)".into(), n, "1x6x32x32".into(), Box::new(f))
        }
        "wan_vae" => {
            let m = WanVaeEncoder::from_pretrained(v.join(case), dev)?;
            let x = Tensor::rand([1, 5, 3, 32, 32], (Kind::Float, dev));
            let n = wog_nn::params::count(&m.vs);
            let f = move || drop(m.encode_clip(&x).expect("encode"));
            ("diffusers AutoencoderKLWan encoder".into(), n, "1x5x3x32x32".into(), Box::new(f))
        }
        "llama_theta" | "qwen2_params" | "llama3_scaled" => {
            let m = wog_lm::load_hf_dir(lm.join(case), dev, Kind::Float)?;
            let ids = Tensor::arange(16, (Kind::Int64, dev)).remainder(m.config.vocab_size).unsqueeze(0);
            let n = m.config.num_params();
            let f = move || drop(m.lm.forward(&ids, None).expect("forward"));
            ("HF causal LM safetensors".into(), n, "1x16 ids".into(), Box::new(f))
        }
        "smollm2-gguf" => {
            let m = wog_lm::load_gguf(wog_lm::find_smollm2_gguf()?, dev, Kind::Float)?;
            let ids = Tensor::arange(64, (Kind::Int64, dev)).unsqueeze(0);
            let n = m.config.num_params();
            let f = move || drop(m.lm.forward(&ids, None).expect("forward"));
            ("GGUF Q4_1/Q8_0 → f32 + tokenizer".into(), n, "1x64 ids".into(), Box::new(f))
        }
        "vlm-openvla_tiny" | "vlm-smollm2" => {
            let vlm_cfg: VlmConfig = if case == "vlm-smollm2" {
                PolicyConfig::from_file(&root().join("configs/models/smollm2.toml"))?.vlm
            } else {
                let p = root().join("fixtures/vlm/openvla_tiny");
                toml::from_str(&format!(
                    "image_size = 32\nprojector = \"fused-gelu-mlp\"\n[[vision]]\nname = \"dinosiglip\"\narch = \"prismatic-hf\"\nweights = \"{0}\"\n[lm]\nsource = \"openvla\"\npath = \"{0}\"\n",
                    p.display()
                ))?
            };
            let vs = VarStore::new(dev);
            let (vlm, w) = encoders::build_vlm(&vs.root() / "vlm", &vlm_cfg)?;
            encoders::load_vlm_weights(&vs, &vlm_cfg, w)?;
            let n = wog_nn::params::count(&vs);
            let x = img(1, vlm_cfg.image_size);
            let what = if case == "vlm-smollm2" {
                "whole VLM: dinov2-tiny + SmolLM2 GGUF + GGUF tokenizer"
            } else {
                "whole VLM from one OpenVLA-layout file"
            };
            let instr = vec!["pick up the red block and place it in the bowl".to_string()];
            let f = move || drop(vlm.forward(&x, &instr, 4).expect("forward"));
            (what.into(), n, "1x3x32x32 + prompt".into(), Box::new(f))
        }
        other => return Err(format!("unknown case `{other}`").into()),
    })
}

fn run_case(case: &str) -> Res<()> {
    let _g = wog_nn::no_grad_guard();
    let t0 = Instant::now();
    let (what, params, input, fwd) = load(case)?;
    let load_ms = ms(t0);
    let t1 = Instant::now();
    fwd();
    let first = ms(t1);
    let mut later: Vec<f64> = (0..5)
        .map(|_| {
            let t = Instant::now();
            fwd();
            ms(t)
        })
        .collect();
    later.sort_by(|a, b| a.total_cmp(b));
    println!(
        "| {case} | {what} | {params} | {input} | {load_ms:.1} | {first:.1} | {:.1} | {:.0} |",
        later[2],
        peak_rss_mib()
    );
    Ok(())
}

fn main() -> Res<()> {
    let args: Vec<String> = std::env::args().collect();
    if let Some(i) = args.iter().position(|a| a == "--case") {
        wog_nn::set_num_threads(2);
        return run_case(args.get(i + 1).ok_or("--case needs a name")?);
    }
    let out = args.iter().position(|a| a == "--out").and_then(|i| args.get(i + 1)).cloned();
    let exe = std::env::current_exe()?;
    let mut rows = vec![];
    for case in CASES {
        let o = std::process::Command::new(&exe).args(["--case", case]).output()?;
        let row = if o.status.success() {
            String::from_utf8_lossy(&o.stdout).trim().to_string()
        } else {
            let err = String::from_utf8_lossy(&o.stderr).trim().lines().last().unwrap_or("").to_string();
            format!("| {case} | FAILED: {err} | | | | | | |")
        };
        println!("{row}");
        rows.push(row);
    }
    let table = format!(
        "| case | loader | params | input | load ms | first forward ms | next 5 forwards, median ms | peak RSS MiB |\n|---|---|---:|---|---:|---:|---:|---:|\n{}\n",
        rows.join("\n")
    );
    if let Some(path) = out {
        std::fs::write(&path, table)?;
    }
    Ok(())
}
