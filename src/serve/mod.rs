//! The policy server: one core ([`core::PolicyCore`]) that HTTP and gRPC adapters call, an inference thread
//! that owns the model, and the traffic snapshot that feature building reads.
pub mod core;
pub mod http;
pub mod inference;
pub mod snapshot;
