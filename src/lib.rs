//! The workspace facade for the integration tests, benches and load generator: the three crates' modules
//! under one path (`cac_serve::city`, `cac_serve::rl`, `cac_serve::serve`, ...). The binaries live in their
//! crates (`crates/train`, `crates/server`); nothing here adds behaviour.
/// jemalloc for the tests and benches too, as in the binaries (libtorch allocates for every tensor op).
#[global_allocator]
static ALLOCATOR: tikv_jemallocator::Jemalloc = tikv_jemallocator::Jemalloc;

pub use cac_core::{
    action, checkpoint, city, crowding, decision_log, features, files, live, mdp, nn, policy,
    tables,
};
pub use cac_loop as closed_loop;
pub use cac_server as serve;
pub use cac_server::proto;
pub use cac_train::{dataset, live_events, plot, prepare, rl, sim, synth};
