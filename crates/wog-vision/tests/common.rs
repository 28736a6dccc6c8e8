//! Helpers shared by the parity and error tests.
#![allow(dead_code)]

use std::path::PathBuf;
use wog_nn::io::SafetensorsFile;
use wog_nn::Tensor;

/// Max abs error allowed between wog and the reference library, in f32 (the bound).
pub const TOL: f64 = 1e-4;

pub fn fixture(case: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/vision").join(case)
}

pub fn io(case: &str) -> SafetensorsFile {
    SafetensorsFile::open(fixture(case).join("io.safetensors"))
        .expect("fixture io.safetensors (run tools/fixtures/gen_vision.py)")
}

pub fn get(f: &SafetensorsFile, name: &str) -> Tensor {
    f.get(name).unwrap_or_else(|e| panic!("{e}"))
}

/// Sizes stored as `pixels_{H}x{W}` in the io file.
pub fn sizes(f: &SafetensorsFile, prefix: &str) -> Vec<String> {
    let mut v: Vec<String> = f.names().into_iter().filter_map(|n| n.strip_prefix(prefix).map(String::from)).collect();
    v.sort();
    v
}

pub fn max_abs(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.size(), b.size(), "shapes differ");
    (a.to_kind(wog_nn::Kind::Float) - b.to_kind(wog_nn::Kind::Float)).abs().max().double_value(&[])
}

pub fn assert_close(what: &str, got: &Tensor, want: &Tensor, tol: f64) {
    let e = max_abs(got, want);
    eprintln!("{what}: max abs err {e:.2e} (tolerance {tol:.0e})");
    assert!(e <= tol, "{what}: max abs err {e:.3e} > {tol:.0e}");
}

/// A scratch folder unique to this test process.
pub fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("wog-vision-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}
