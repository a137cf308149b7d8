//! The policy server (docs/design.md), in folders by layer, each importing only the layers below it
//! (`scripts/check-layers.py` enforces the order):
//!
//! 1. [`ops`]: metrics, credentials, shutdown, listener limits: process plumbing.
//! 2. [`store`]: the traffic store, model versions, deployments and the decision log's tables (sqlx).
//! 3. [`features`]: the in-memory traffic snapshot the request path reads, its disk copy and bounds.
//! 4. [`serving`]: the one request core ([`serving::core::PolicyCore`]), inference, models, ingestion and
//!    the decision log.
//! 5. [`transport`]: the HTTP ([`transport::http`]) and gRPC ([`transport::grpc`]) adapters.
//! 6. [`control`]: the admin listener, the fleet follower and the operator console.
//! 7. The wiring at the top: [`openapi`], [`config`], [`server::Server::start`] and the [`cli`].
pub mod ops;

pub mod store;

pub mod features;

pub mod serving;

pub mod transport;

pub mod control;

pub mod cli;
pub mod config;
pub mod openapi;
pub mod server;

/// Generated gRPC types and services of `proto/cac/v1/policy.proto`.
pub mod proto {
    tonic::include_proto!("cac.v1");
    pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("cac_descriptor");
}

pub use config::ServeConfig;
pub use server::{Server, ServerHandle};
