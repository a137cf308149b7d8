//! Offline reinforcement learning: the static buffer, the shared losses and optimiser, the algorithms (CAC,
//! CQL, SAC, BC) and the training loop.
pub mod adam;
pub mod algos;
pub mod buffer;
pub mod config;
pub mod fit;
pub mod from_dataset;
pub mod imitation;
pub mod losses;
pub mod sweep;
pub mod trainer;
