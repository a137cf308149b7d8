//! The one place that links libtorch into the workspace's binaries and test executables: it embeds libtorch's
//! library folder as an rpath so they run without `LD_LIBRARY_PATH`. Every package whose targets link tch
//! uses it from its build script (`build/link.rs`, or `#[path]` from a build script of its own).
use std::env;

pub fn link_libtorch() {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    println!("cargo:rerun-if-env-changed=LIBTORCH_USE_PYTORCH");
    println!("cargo:rerun-if-env-changed=CAC_TORCH_CUDA");
    println!("cargo:rerun-if-env-changed=CAC_TORCH_LIB");
    // The folder holding libtorch_cpu.so: $LIBTORCH/lib, or the torch package's lib folder on the GPU path.
    let lib_dir = env::var("CAC_TORCH_LIB")
        .ok()
        .or_else(|| env::var("LIBTORCH").ok().map(|p| format!("{p}/lib")));
    if let Some(dir) = lib_dir {
        // DT_RPATH (not RUNPATH) so libtorch_cpu.so's own dependencies (libc10, libgomp) resolve from there too.
        println!("cargo:rustc-link-arg=-Wl,--disable-new-dtags,-rpath,{dir}");
    }
    if env::var("CAC_TORCH_CUDA").is_ok_and(|v| v == "1") {
        // rustc links with --as-needed; nothing references libtorch_cuda's symbols directly, so keep it explicitly.
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed");
        println!("cargo:rustc-link-arg=-ltorch_cuda");
        println!("cargo:rustc-link-arg=-Wl,--as-needed");
    }
}
