//! Thin adapters from the wire to the serving core: public HTTP (axum) and gRPC (tonic), the error bodies
//! and route table they share, and per-call gRPC metrics. No policy logic lives here.
pub mod api;
pub mod grpc;
pub mod grpc_metrics;
pub mod http;
