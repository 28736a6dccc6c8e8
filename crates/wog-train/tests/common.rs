#![allow(dead_code)]
use std::path::{Path, PathBuf};
use wog_train::TrainConfig;

pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").canonicalize().unwrap()
}

/// A preset from configs/train with test-sized overrides and its own temp out_dir.
pub fn preset(name: &str, out: &Path, extra: &[&str]) -> TrainConfig {
    std::env::set_var("WOG_NO_PROGRESS", "1");
    let mut sets =
        vec![format!("run.out_dir=\"{}\"", out.display()), "run.threads=2".to_string(), "run.eval_every=0".to_string()];
    sets.extend(extra.iter().map(|s| s.to_string()));
    TrainConfig::load(&repo().join("configs/train").join(format!("{name}.toml")), &sets).unwrap()
}

pub fn tmp(name: &str) -> PathBuf {
    let p = std::env::temp_dir().join(format!("wog-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&p);
    p
}

pub fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

/// A recursive copy (a fixture dataset copied where a test may write its cache).
pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let t = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &t);
        } else {
            std::fs::copy(e.path(), &t).unwrap();
        }
    }
}
