//! The simulated AL5D tabletop that stands in for the robot and camera of the
//! paper.
//!
//! Everything here is pure and deterministic: no clock reads, no threads, no
//! I/O. A [`Sim`] is built from a [`SceneSpec`] and a seed, advanced with
//! [`Sim::step`], and observed with [`Sim::render`]; the same seed gives the
//! same bytes.

pub mod arm;
pub mod expert;
pub mod objects;
pub mod physics;
pub mod render;
pub mod rng;
pub mod scene;
pub mod sim;
pub mod view;

pub use arm::{Joints, Pulses, ToolPose};
pub use expert::Expert;
pub use objects::ObjectKind;
pub use rng::Rng;
pub use scene::{Clutter, SceneSpec};
pub use sim::{Outcome, Sim, SimConfig};

/// Version of the simulator; recorded in every dataset manifest. Bump it when
/// a seed no longer produces the same scene, physics or pixels.
pub const SIM_VERSION: &str = concat!("asor-world ", env!("CARGO_PKG_VERSION"), "/sim-1");
