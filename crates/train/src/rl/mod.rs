//! Learning: the static buffer, the shared losses and optimiser, the offline algorithms (CAC, CQL, SAC, BC),
//! the imitation learners (GAIL, cGAIL, TrajGAIL), the one `Learner` trait and the training loop.
pub mod adam;
pub mod algos;
pub mod buffer;
pub mod config;
pub mod fit;
pub mod from_dataset;
pub mod imitation;
pub mod learner;
pub mod losses;
pub mod sweep;
pub mod trainer;
