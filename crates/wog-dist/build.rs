//! Compiles csrc/shim.cpp (TCPStore + ProcessGroupGloo) against the libtorch that torch-sys links, found the
//! way torch-sys finds it: `LIBTORCH_USE_PYTORCH` + the active Python (`python` under `VIRTUAL_ENV`, else
//! `python3`), or `LIBTORCH` (+ `LIBTORCH_INCLUDE` / `LIBTORCH_LIB`). csrc/shim_nccl.cpp (ProcessGroupNCCL)
//! is added when libtorch_cuda.so and the CUDA + NCCL headers (the wheel's nvidia-* packages, or the
//! colon-separated dirs in `WOG_DIST_CUDA_INCLUDE`) are all present; `WOG_DIST_NCCL=0` turns it off and
//! `WOG_DIST_NCCL=1` makes missing headers a build error.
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

struct Torch {
    includes: Vec<PathBuf>,
    lib: PathBuf,
    cxx11: String,
    site_packages: Option<PathBuf>,
}

fn rerun_env(name: &str) -> Option<String> {
    println!("cargo:rerun-if-env-changed={name}");
    env::var(name).ok()
}

fn find_torch() -> Torch {
    if rerun_env("LIBTORCH_USE_PYTORCH").is_some() {
        let python = if env::var_os("VIRTUAL_ENV").is_some() { "python" } else { "python3" };
        let out = Command::new(python)
            .arg("-c")
            .arg(PY_DETAILS)
            .output()
            .unwrap_or_else(|e| panic!("wog-dist: cannot run `{python}` to locate torch: {e}"));
        if !out.status.success() {
            panic!("wog-dist: `{python} -c 'import torch'` failed: {}", String::from_utf8_lossy(&out.stderr));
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
            lib: lib.expect("wog-dist: torch printed no library path"),
            cxx11: cxx11.expect("wog-dist: torch printed no _GLIBCXX_USE_CXX11_ABI"),
            site_packages: site,
        }
    } else {
        let root = rerun_env("LIBTORCH").map(PathBuf::from).unwrap_or_else(|| {
            panic!("wog-dist: set LIBTORCH_USE_PYTORCH=1 (source scripts/env.sh) or LIBTORCH to a libtorch dir")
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

/// Include dirs that together hold cuda_runtime.h, crt/host_config.h, nv/target and nccl.h, or None.
fn cuda_includes(torch: &Torch) -> Option<Vec<PathBuf>> {
    if rerun_env("WOG_DIST_NCCL").as_deref() == Some("0") || !torch.lib.join("libtorch_cuda.so").exists() {
        return None;
    }
    let mut dirs: Vec<PathBuf> = rerun_env("WOG_DIST_CUDA_INCLUDE")
        .map(|s| s.split(':').filter(|p| !p.is_empty()).map(PathBuf::from).collect())
        .unwrap_or_default();
    if let Some(site) = &torch.site_packages {
        if let Ok(entries) = std::fs::read_dir(site.join("nvidia")) {
            let mut found: Vec<PathBuf> = entries.flatten().map(|e| e.path().join("include")).collect();
            found.sort();
            dirs.extend(found.into_iter().filter(|p| p.is_dir()));
        }
    }
    let needed = ["cuda_runtime.h", "crt/host_config.h", "nv/target", "nccl.h"];
    let missing: Vec<&str> = needed.iter().copied().filter(|f| !dirs.iter().any(|d| d.join(f).exists())).collect();
    if missing.is_empty() {
        return Some(dirs);
    }
    let msg = format!(
        "wog-dist: NCCL backend not built: libtorch_cuda is present but {} is in neither the wheel's nvidia/*/include \
         nor WOG_DIST_CUDA_INCLUDE (pip install nvidia-cuda-crt nvidia-cuda-cccl matching the wheel's CUDA)",
        missing.join(", ")
    );
    if rerun_env("WOG_DIST_NCCL").as_deref() == Some("1") {
        panic!("{msg}; WOG_DIST_NCCL=1 asked for it");
    }
    // Gloo-only is the normal CPU build: say it only in the build log (cargo -vv), not as a warning.
    println!("{msg}");
    None
}

fn base_build(torch: &Torch) -> cc::Build {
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
    b
}

fn main() {
    for f in ["csrc/shim.cpp", "csrc/shim_nccl.cpp", "csrc/gloo_decls"] {
        println!("cargo:rerun-if-changed={f}");
    }
    let torch = find_torch();
    let manifest = PathBuf::from(env::var("CARGO_MANIFEST_DIR").unwrap());
    let mut build = base_build(&torch);
    build.define("USE_C10D_GLOO", None).include(manifest.join("csrc/gloo_decls")).file("csrc/shim.cpp");
    let mut nccl = false;
    if let Some(dirs) = cuda_includes(&torch) {
        build.define("WOG_DIST_HAVE_NCCL", None).define("USE_C10D_NCCL", None).define("USE_CUDA", None);
        for d in &dirs {
            build.include(d);
        }
        build.file("csrc/shim_nccl.cpp");
        nccl = true;
    }
    build.compile("wog_dist_shim");
    println!("cargo:rustc-link-search=native={}", torch.lib.display());
    if nccl {
        println!("cargo:rustc-link-lib=dylib=torch_cuda");
    }
    for lib in ["torch_cpu", "torch", "c10"] {
        println!("cargo:rustc-link-lib=dylib={lib}");
    }
}
