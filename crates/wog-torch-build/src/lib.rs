//! For build scripts of crates with a C++ shim over libtorch (wog-dist's c10d, wog-nn's oneDNN linear): finds the
//! libtorch that torch-sys links, the way torch-sys finds it — `LIBTORCH_USE_PYTORCH` + the active Python
//! (`python` under `VIRTUAL_ENV`, else `python3`), or `LIBTORCH` (+ `LIBTORCH_INCLUDE` / `LIBTORCH_LIB`) — and
//! sets up a `cc` build against its headers and ABI.
use std::env;
use std::path::PathBuf;
use std::process::Command;

const PY_DETAILS: &str = r"
import os, torch
from torch.utils import cpp_extension
print('CXX11:', torch._C._GLIBCXX_USE_CXX11_ABI)
for p in cpp_extension.include_paths():
    print('INCLUDE:', p)
for p in cpp_extension.library_paths():
    print('LIB:', p)
print('SITE:', os.path.dirname(os.path.dirname(torch.__file__)))
";

/// Where libtorch is.
pub struct Torch {
    pub includes: Vec<PathBuf>,
    pub lib: PathBuf,
    pub cxx11: String,
    /// The wheel's site-packages (with `LIBTORCH_USE_PYTORCH`).
    pub site_packages: Option<PathBuf>,
}

/// An environment variable, and a note to cargo to rerun the build script when it changes.
pub fn rerun_env(name: &str) -> Option<String> {
    println!("cargo:rerun-if-env-changed={name}");
    env::var(name).ok()
}

/// libtorch as torch-sys finds it (see the crate docs); panics with what to set when it cannot.
pub fn find_torch() -> Torch {
    if rerun_env("LIBTORCH_USE_PYTORCH").is_some() {
        let python = if env::var_os("VIRTUAL_ENV").is_some() { "python" } else { "python3" };
        let out = Command::new(python)
            .arg("-c")
            .arg(PY_DETAILS)
            .output()
            .unwrap_or_else(|e| panic!("wog-torch-build: cannot run `{python}` to locate torch: {e}"));
        if !out.status.success() {
            panic!("wog-torch-build: `{python} -c 'import torch'` failed: {}", String::from_utf8_lossy(&out.stderr));
        }
        let text = String::from_utf8_lossy(&out.stdout).to_string();
        let (mut includes, mut lib, mut cxx11, mut site) = (vec![], None, None, None);
        for line in text.lines() {
            if let Some(v) = line.strip_prefix("CXX11: ") {
                cxx11 = Some(if v == "True" { "1" } else { "0" }.to_string());
            } else if let Some(v) = line.strip_prefix("INCLUDE: ") {
                includes.push(PathBuf::from(v));
            } else if let Some(v) = line.strip_prefix("LIB: ") {
                lib = Some(PathBuf::from(v));
            } else if let Some(v) = line.strip_prefix("SITE: ") {
                site = Some(PathBuf::from(v));
            }
        }
        Torch {
            includes,
            lib: lib.expect("wog-torch-build: torch printed no library path"),
            cxx11: cxx11.expect("wog-torch-build: torch printed no _GLIBCXX_USE_CXX11_ABI"),
            site_packages: site,
        }
    } else {
        let root = rerun_env("LIBTORCH").map(PathBuf::from).unwrap_or_else(|| {
            panic!("wog-torch-build: set LIBTORCH_USE_PYTORCH=1 (source scripts/env.sh) or LIBTORCH to a libtorch dir")
        });
        let inc = rerun_env("LIBTORCH_INCLUDE").map(PathBuf::from).unwrap_or_else(|| root.clone());
        let lib = rerun_env("LIBTORCH_LIB").map(PathBuf::from).unwrap_or_else(|| root.clone());
        Torch {
            includes: vec![inc.join("include"), inc.join("include/torch/csrc/api/include")],
            lib: lib.join("lib"),
            cxx11: rerun_env("LIBTORCH_CXX11_ABI").unwrap_or_else(|| "1".to_string()),
            site_packages: None,
        }
    }
}

/// A C++17 `cc` build against `torch`'s headers and C++ ABI.
pub fn base_build(torch: &Torch) -> cc::Build {
    let mut b = cc::Build::new();
    b.cpp(true)
        .std("c++17")
        .define("_GLIBCXX_USE_CXX11_ABI", torch.cxx11.as_str())
        .define("GLOG_USE_GLOG_EXPORT", None)
        .flag_if_supported("-Wno-unused-parameter")
        .flag_if_supported("-Wno-deprecated-declarations")
        .warnings(false);
    for inc in &torch.includes {
        b.include(inc);
    }
    // wog_shim_guard.h: the shims' shared error convention.
    let own = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("include");
    println!("cargo:rerun-if-changed={}", own.join("wog_shim_guard.h").display());
    b.include(own);
    b
}

/// Links the compiled shim's users to libtorch's CPU libraries.
pub fn link(torch: &Torch) {
    println!("cargo:rustc-link-search=native={}", torch.lib.display());
    for lib in ["torch_cpu", "torch", "c10"] {
        println!("cargo:rustc-link-lib=dylib={lib}");
    }
}
