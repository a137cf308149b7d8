//! Process plumbing every layer may use and that knows nothing of policies: metrics and the serving
//! statistics read from them, bearer credentials, clients' deadlines, shutdown, the HTTP listener's limits,
//! shared value types.
pub mod auth;
pub mod clock;
pub mod deadline;
pub mod listen;
pub mod metrics;
pub mod shutdown;
pub mod stats;
pub mod types;
