//! The policy server (docs/design.md). One core ([`core::PolicyCore`]) serves the HTTP ([`http`]), gRPC
//! ([`grpc`]) and admin ([`admin`]) adapters; an inference thread ([`inference`]) owns the models and batches
//! requests; features come from an in-memory snapshot ([`snapshot`]) of the traffic store ([`store`]).
//! The operator console ([`console`]) draws the policy's [`map`] and serving [`stats`] on the admin listener.
//! [`server::Server::start`] wires it all from a [`config::ServeConfig`].
pub mod admin;
pub mod api;
pub mod auth;
pub mod bounds;
pub mod candidate;
pub mod cli;
pub mod config;
pub mod console;
pub mod core;
pub mod decisions;
pub mod error;
pub mod fleet;
pub mod grpc;
pub mod grpc_metrics;
pub mod http;
pub mod inference;
pub mod ingest;
pub mod listen;
pub mod map;
pub mod metrics;
pub mod models;
pub mod openapi;
pub mod persist;
pub mod server;
pub mod shutdown;
pub mod snapshot;
pub mod stats;
pub mod store;
pub mod types;

/// Generated gRPC types and services of `proto/cac/v1/policy.proto`.
pub mod proto {
    tonic::include_proto!("cac.v1");
    pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("cac_descriptor");
}

pub use config::ServeConfig;
pub use server::{Server, ServerHandle};
