//! The traffic features the request path reads: the in-memory snapshot of the store's profile, live
//! observations and live events, a live schema's profile planes kept per time, its copy on local disk, and the plausible bounds of each traffic channel.
pub mod bounds;
pub mod events;
pub mod persist;
pub mod snapshot;
pub mod static_rows;
