//! cac-serve: offline-RL passenger seeking with the Conservative Actor-Critic.
//!
//! One definition of each shared thing (DESIGN.md): [`city`] maps positions and times to states, [`action`]
//! fixes the 10 moves, [`features`] builds a state's tensor.
pub mod action;
pub mod checkpoint;
pub mod city;
pub mod features;
pub mod nn;
pub mod policy;
pub mod rl;
pub mod serve;
pub mod sim;

/// Generated gRPC types and services of `proto/cac/v1/policy.proto`.
pub mod proto {
    tonic::include_proto!("cac.v1");
    pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("cac_descriptor");
}
