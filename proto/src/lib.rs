//! The wire contract of ASOR.
//!
//! This crate owns every type that crosses a process or file boundary: task
//! specifications and their vocabulary today, message types and key
//! expressions as the distributed pipeline lands. It depends on neither candle
//! nor tokio, so the camera, motor and arm bridge build without either.
#![deny(missing_docs)]

pub mod task;

pub use task::{Action, Colour, ParseTaskError, Shape, TaskSpec};

/// Version of the wire and on-disk protocol. Bumped with any incompatible change.
pub const PROTOCOL_VERSION: u16 = 1;
