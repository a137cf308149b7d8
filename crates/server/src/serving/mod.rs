//! The request core every transport calls: state validation, features, masking, inference (inline or
//! batched), candidate models, the model registry, traffic ingestion and the decision log.
pub mod candidate;
pub mod core;
pub mod decisions;
pub mod error;
pub mod export;
pub mod fleet_claims;
pub mod inference;
pub mod ingest;
pub mod memo;
pub mod models;
pub mod outcomes;
