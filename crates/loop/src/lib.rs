//! The closed loop: the mixed world (`cac_train::sim::mixed_world`) whose robotaxis are driven by a real,
//! running `cac-server`, so that the served path (ingest API, store, snapshot, live windows, features, the
//! actor's host form, masking, the decision log) is what gets scored.
//!
//! The one crate that links both the trainer and the server: the trainer never compiles a transport and the
//! server never compiles a simulator (`scripts/check-layers.py`); this crate only joins them.
//! - [`timeline`]: where a simulated run lies on the server's clock;
//! - [`served`]: [`served::ServedPolicy`], an `EvalPolicy` that forwards the world's live events over the
//!   server's ingest API, sets the server's driven clock (`--driven-clock`, `PUT /admin/v1/clock`) and asks
//!   for every robotaxi's move on one gRPC `StreamActions` stream;
//! - [`compare`]: the same runs in process and through the server, side by side.
pub mod compare;
pub mod served;
pub mod timeline;
