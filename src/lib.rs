//! cac-serve: offline-RL passenger seeking with the Conservative Actor-Critic.
//!
//! One definition of each shared thing (DESIGN.md): [`city`] maps positions and times to states, [`action`]
//! fixes the 10 moves, [`features`] builds a state's tensor.
/// jemalloc for every binary, test and bench of the crate. Its unprefixed `malloc` also serves libtorch, which
/// allocates for every tensor op: glibc's malloc was a fifth of the request path's CPU under load.
#[global_allocator]
static ALLOCATOR: tikv_jemallocator::Jemalloc = tikv_jemallocator::Jemalloc;

pub mod action;
pub mod checkpoint;
pub mod city;
pub mod dataset;
pub mod features;
pub mod mdp;
pub mod nn;
pub mod plot;
pub mod policy;
pub mod prepare;
pub mod rl;
pub mod serve;
pub mod sim;
pub mod synth;

/// Generated gRPC types and services of `proto/cac/v1/policy.proto`.
pub mod proto {
    tonic::include_proto!("cac.v1");
    pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("cac_descriptor");
}
