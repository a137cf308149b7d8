//! The control plane on the admin listener: model and deployment routes, the fleet follower that keeps a
//! replica on its deployment, and the operator console with its policy map.
pub mod admin;
pub mod clock;
pub mod console;
pub mod fleet;
pub mod map;
pub mod ope_gate;
