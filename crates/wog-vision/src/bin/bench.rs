//! Load time and first-forward time of each loader on its parity fixture (and on any extra HF DINOv2 folder
//! given with `--dinov2 DIR`). Usage: `wog-vision-bench [--fixtures DIR] [--dinov2 DIR] [--out FILE.md]`.

use anyhow::{Context, Result};
use std::path::PathBuf;
use std::time::Instant;
use wog_nn::{no_grad, Device, Kind, Tensor};
use wog_vision::*;

struct Row {
    name: String,
    params: u64,
    input: String,
    load_ms: f64,
    first_ms: f64,
    next_ms: f64,
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

fn time_forward(f: impl Fn() -> Tensor) -> (f64, f64) {
    let t = Instant::now();
    let _ = f();
    let first = ms(t);
    let mut v: Vec<f64> = (0..5)
        .map(|_| {
            let t = Instant::now();
            let _ = f();
            ms(t)
        })
        .collect();
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    (first, v[2])
}

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let mut fixtures = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/vision");
    let mut out: Option<PathBuf> = None;
    let mut extra_dino: Option<PathBuf> = None;
    while let Some(a) = args.next() {
        match a.as_str() {
            "--fixtures" => fixtures = args.next().context("--fixtures DIR")?.into(),
            "--out" => out = Some(args.next().context("--out FILE")?.into()),
            "--dinov2" => extra_dino = Some(args.next().context("--dinov2 DIR")?.into()),
            _ => anyhow::bail!(
                "unknown argument `{a}`; usage: wog-vision-bench [--fixtures DIR] [--dinov2 DIR] [--out FILE]"
            ),
        }
    }
    let threads = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let dev = Device::Cpu;
    let mut rows = Vec::new();
    let img = |b, h, w| Tensor::rand([b, 3, h, w], (Kind::Float, dev));
    no_grad(|| -> Result<()> {
        let mut dinos = vec![("dinov2", fixtures.join("dinov2")), ("dinov2_reg", fixtures.join("dinov2_reg"))];
        if let Some(d) = &extra_dino {
            dinos.push(("dinov2 (--dinov2)", d.clone()));
        }
        for (name, dir) in dinos {
            let t = Instant::now();
            let m = Dinov2Model::from_pretrained(&dir, dev)?;
            let load_ms = ms(t);
            let s = m.cfg.image_size.min(224);
            let x = img(1, s, s);
            let (first_ms, next_ms) = time_forward(|| m.encode(&x));
            rows.push(Row {
                name: name.into(),
                params: wog_nn::params::count(&m.vs),
                input: format!("1x3x{s}x{s}"),
                load_ms,
                first_ms,
                next_ms,
            });
        }
        for name in ["siglip", "siglip_prefixed"] {
            let t = Instant::now();
            let m = SiglipVisionModel::from_pretrained(fixtures.join(name), dev)?;
            let load_ms = ms(t);
            let s = m.cfg.image_size;
            let x = img(1, s, s);
            let (first_ms, next_ms) = time_forward(|| m.encode(&x));
            rows.push(Row {
                name: name.into(),
                params: wog_nn::params::count(&m.vs),
                input: format!("1x3x{s}x{s}"),
                load_ms,
                first_ms,
                next_ms,
            });
        }
        let t = Instant::now();
        let m = PrismaticVision::from_pretrained(fixtures.join("prismatic"), dev)?;
        let load_ms = ms(t);
        let s = m.cfg.featurizer.img_size;
        let x = Tensor::randn([1, 6, s, s], (Kind::Float, dev));
        let (first_ms, next_ms) = time_forward(|| m.forward(&x).expect("forward"));
        rows.push(Row {
            name: "prismatic (fused)".into(),
            params: wog_nn::params::count(&m.vs),
            input: format!("1x6x{s}x{s}"),
            load_ms,
            first_ms,
            next_ms,
        });
        let t = Instant::now();
        let m = WanVaeEncoder::from_pretrained(fixtures.join("wan_vae"), dev)?;
        let load_ms = ms(t);
        let x = Tensor::rand([1, 5, 3, 32, 32], (Kind::Float, dev));
        let (first_ms, next_ms) = time_forward(|| m.encode_clip(&x).expect("encode"));
        rows.push(Row {
            name: "wan_vae encoder".into(),
            params: wog_nn::params::count(&m.vs),
            input: "1x5x3x32x32".into(),
            load_ms,
            first_ms,
            next_ms,
        });
        Ok(())
    })?;
    let mut md = String::from("| loader | params | input | load (ms) | first forward (ms) | median of next 5 (ms) |\n|---|---:|---|---:|---:|---:|\n");
    for r in &rows {
        md += &format!(
            "| {} | {} | {} | {:.1} | {:.1} | {:.2} |\n",
            r.name, r.params, r.input, r.load_ms, r.first_ms, r.next_ms
        );
    }
    println!("threads: {threads}\n{md}");
    if let Some(p) = out {
        std::fs::write(&p, md).with_context(|| format!("{}", p.display()))?;
    }
    Ok(())
}
