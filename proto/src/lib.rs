//! The wire contract of ASOR.
//!
//! This crate owns every type that crosses a process or file boundary: task
//! specifications and their vocabulary, the message types of the pipeline,
//! their one binary codec ([`codec`]) and every key expression ([`keys`]).
//! It depends on neither candle nor tokio nor zenoh, so the camera, motor and
//! arm bridge build without them.
//!
//! Which service publishes what:
//! - `camera` / `sim` / `augmentor`: [`Frame`];
//! - `task` driver: [`TaskMsg`];
//! - `attention`: [`Attention`];
//! - `vision`: [`Latent`], [`Reconstruction`];
//! - `motor`: [`MotorCommand`];
//! - `arm` bridge / `sim`: [`ArmState`];
//! - every service: [`Health`];
//! - the launcher: [`Handover`], [`ReplaceReport`]; an operator: [`ReplaceRequest`].
#![deny(missing_docs)]

pub mod acl;
pub mod arm;
pub mod attention;
pub mod camera;
pub mod codec;
pub mod control;
pub mod episode;
pub mod header;
pub mod health;
pub mod keys;
pub mod motor;
pub mod task;
pub mod tensor;
pub mod vision;

#[cfg(test)]
mod tests;

pub use arm::{ArmState, WatchdogState};
pub use attention::Attention;
pub use camera::Frame;
pub use codec::{DecodeError, Kind, Message, decode, decode_segments, encode, peek};
pub use control::{Handover, HandoverStage, ReplaceReport, ReplaceRequest};
pub use episode::{Episode, Outcome};
pub use header::{Header, Origin, model_id};
pub use health::{Counters, Health};
pub use motor::{Confidence, ConfidenceGate, MotorCommand};
pub use task::{Action, Colour, ParseTaskError, Shape, TaskMsg, TaskSpec};
pub use tensor::{DType, Tensor, TensorView};
pub use vision::{Latent, Reconstruction};

/// Version of the wire and on-disk protocol. Bumped with any incompatible
/// change, together with the `@v3` chunk of [`keys::PREFIX`].
pub const PROTOCOL_VERSION: u16 = 3;
