//! Link libtorch_cuda for real when the libtorch we build against has it.
//!
//! rustc links with `--as-needed`, and no Rust symbol references
//! libtorch_cuda.so directly, so the linker drops it and
//! `tch::Cuda::is_available()` is false even on a GPU (tch-rs issues 907, 980).
//! With the CUDA build of libtorch (`deploy/setup.sh --cuda`) we force it in.
//! The CPU build (the default) has no libtorch_cuda.so and nothing changes.
//!
//! It also compiles `cpp/matmul_precision.cpp`, the one libtorch setting tch
//! does not wrap (the float32 matmul precision of oneDNN, `src/cpu.rs`).

use std::path::Path;

fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    let lib = std::env::var("DEP_TCH_LIBTORCH_LIB").expect("torch-sys reports libtorch's lib directory (DEP_TCH_LIBTORCH_LIB)");
    precision_shim(Path::new(&lib));
    let cuda = Path::new(&lib).join("libtorch_cuda.so");
    if cuda.is_file() {
        // Only a file that exists: cargo counts a missing one as changed and
        // would rerun this script, and rebuild the crate, on every command.
        // Another libtorch is another DEP_TCH_LIBTORCH_LIB, watched above.
        println!("cargo:rerun-if-changed={}", cuda.display());
        println!("cargo:rustc-link-search=native={lib}");
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed");
        println!("cargo:rustc-link-arg=-ltorch_cuda");
        println!("cargo:rustc-link-arg=-Wl,--as-needed");
        println!("cargo:rustc-cfg=cdp_torch_cuda");
    }
    println!("cargo::rustc-check-cfg=cfg(cdp_torch_cuda)");
}

/// Compile the matmul-precision setter against libtorch's headers (`LIB/../include`).
fn precision_shim(lib: &Path) {
    let source = "cpp/matmul_precision.cpp";
    println!("cargo:rerun-if-changed={source}");
    let include = lib.parent().expect("libtorch's lib has a parent").join("include");
    cc::Build::new()
        .cpp(true)
        .file(source)
        .include(&include)
        .flag_if_supported("-std=c++17")
        .warnings(false)
        .compile("cdp_matmul_precision");
}
