//! Link libtorch_cuda for real when the libtorch we build against has it.
//!
//! rustc links with `--as-needed`, and no Rust symbol references
//! libtorch_cuda.so directly, so the linker drops it and
//! `tch::Cuda::is_available()` is false even on a GPU (tch-rs issues 907, 980).
//! With the CUDA build of libtorch (`deploy/setup.sh --cuda`) we force it in.
//! The CPU build (the default) has no libtorch_cuda.so and nothing changes.

use std::path::Path;

fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") else {
        return;
    };
    let cuda = Path::new(&lib).join("libtorch_cuda.so");
    println!("cargo:rerun-if-changed={}", cuda.display());
    if cuda.is_file() {
        println!("cargo:rustc-link-search=native={lib}");
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed");
        println!("cargo:rustc-link-arg=-ltorch_cuda");
        println!("cargo:rustc-link-arg=-Wl,--as-needed");
        println!("cargo:rustc-cfg=cdp_torch_cuda");
    }
    println!("cargo::rustc-check-cfg=cfg(cdp_torch_cuda)");
}
