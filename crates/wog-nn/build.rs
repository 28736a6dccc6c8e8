//! Compiles csrc/linear.cpp (oneDNN's prepacked f32 linear, see `crate::onednn`) against the libtorch that
//! torch-sys links.
fn main() {
    println!("cargo:rerun-if-changed=csrc/linear.cpp");
    let torch = wog_torch_build::find_torch();
    wog_torch_build::base_build(&torch).file("csrc/linear.cpp").compile("wog_nn_shim");
    wog_torch_build::link(&torch);
}
