//! cac-core: what training, evaluation and serving share, written once (docs/design.md).
//!
//! [`city`] maps positions and times to states, [`action`] fixes the 10 moves, [`mdp`] says where a move leads
//! and what it earns, [`features`] builds a state's tensor, [`nn`] holds the networks, [`checkpoint`] the
//! on-disk format of a trained model, [`policy`] loads and runs a served actor, [`tables`] the state-indexed
//! tables the trainer writes and the server imports, [`files`] hashing and atomic folder writes, [`device`]
//! the `--device` flag, [`crowding`] the rule that keeps a fleet's vehicles from piling into one cell, [`live`] the live events and
//! their causal windows, [`decision_log`] the served decisions as exported (JSON lines, CSV, Parquet by day).
pub mod action;
pub mod checkpoint;
pub mod city;
pub mod crowding;
pub mod decision_log;
pub mod device;
pub mod features;
pub mod files;
pub mod live;
pub mod mdp;
pub mod nn;
pub mod policy;
pub mod tables;
#[cfg(any(test, feature = "fixtures"))]
pub mod testing;
