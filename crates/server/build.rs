//! Build script: generates the gRPC code from the workspace's `proto/` and links libtorch (`build/libtorch.rs`).
use std::{env, path::PathBuf};

#[path = "../../build/libtorch.rs"]
mod libtorch;

fn main() {
    // protoc comes from the protoc-bin-vendored crate (a registry package), never from a download site.
    let protoc = protoc_bin_vendored::protoc_bin_path()
        .expect("protoc-bin-vendored ships protoc for this platform");
    // SAFETY: build scripts are single-threaded; setting PROTOC before invoking prost-build is the documented way.
    unsafe { env::set_var("PROTOC", protoc) };

    let out = PathBuf::from(env::var("OUT_DIR").unwrap());
    tonic_prost_build::configure()
        .file_descriptor_set_path(out.join("cac_descriptor.bin"))
        .compile_protos(&["../../proto/cac/v1/policy.proto"], &["../../proto"])
        .expect("compile proto/cac/v1/policy.proto");
    println!("cargo:rerun-if-changed=../../proto/cac/v1/policy.proto");
    // sqlx::migrate! embeds these at compile time.
    println!("cargo:rerun-if-changed=../../migrations");

    libtorch::link_libtorch();
}
