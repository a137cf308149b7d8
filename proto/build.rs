//! Build script: generates the gRPC code from `proto/` and embeds libtorch's library folder as an rpath so the
//! binaries run without `LD_LIBRARY_PATH`.
use std::{env, path::PathBuf};

fn main() {
    // protoc comes from the protoc-bin-vendored crate (a registry package), never from a download site.
    let protoc = protoc_bin_vendored::protoc_bin_path()
        .expect("protoc-bin-vendored ships protoc for this platform");
    // SAFETY: build scripts are single-threaded; setting PROTOC before invoking prost-build is the documented way.
    unsafe { env::set_var("PROTOC", protoc) };

    let out = PathBuf::from(env::var("OUT_DIR").unwrap());
    tonic_prost_build::configure()
        .file_descriptor_set_path(out.join("cac_descriptor.bin"))
        .compile_protos(&["proto/cac/v1/policy.proto"], &["proto"])
        .expect("compile proto/cac/v1/policy.proto");
    println!("cargo:rerun-if-changed=proto/cac/v1/policy.proto");
    // sqlx::migrate! embeds these at compile time.
    println!("cargo:rerun-if-changed=migrations");

    link_libtorch();
}

fn link_libtorch() {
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
