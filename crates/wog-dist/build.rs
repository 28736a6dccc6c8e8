//! Compiles csrc/shim.cpp (TCPStore + ProcessGroupGloo) against the libtorch that torch-sys links, found the
//! way torch-sys finds it: `LIBTORCH_USE_PYTORCH` + the active Python (`python` under `VIRTUAL_ENV`, else
//! `python3`), or `LIBTORCH` (+ `LIBTORCH_INCLUDE` / `LIBTORCH_LIB`). csrc/shim_nccl.cpp (ProcessGroupNCCL)
//! is added when libtorch_cuda.so and the CUDA + NCCL headers (the wheel's nvidia-* packages, or the
//! colon-separated dirs in `WOG_DIST_CUDA_INCLUDE`) are all present; `WOG_DIST_NCCL=0` turns it off and
//! `WOG_DIST_NCCL=1` makes missing headers a build error.
use std::env;
use std::path::PathBuf;
use wog_torch_build::{base_build, find_torch, rerun_env, Torch};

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
    if nccl {
        println!("cargo:rustc-link-search=native={}", torch.lib.display());
        println!("cargo:rustc-link-lib=dylib=torch_cuda");
    }
    wog_torch_build::link(&torch);
}
