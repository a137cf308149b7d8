//! The policy server (DESIGN.md §6). One core ([`core::PolicyCore`]) serves the HTTP ([`http`]), gRPC
//! ([`grpc`]) and admin ([`admin`]) adapters; an inference thread ([`inference`]) owns the models and batches
//! requests; features come from an in-memory snapshot ([`snapshot`]) of the traffic store ([`store`]).
//! [`server::Server::start`] wires it all from a [`config::ServeConfig`].
pub mod admin;
pub mod config;
pub mod core;
pub mod grpc;
pub mod http;
pub mod inference;
pub mod metrics;
pub mod models;
pub mod openapi;
pub mod server;
pub mod shutdown;
pub mod snapshot;
pub mod store;

pub use config::ServeConfig;
pub use server::{Server, ServerHandle};
