//! The ASOR networks, shared by the trainer and the services.
//!
//! * [`ModelConfig`] / [`Method`]: which of the paper's four methods and
//!   how big (`paper` at 128², `cpu` at 64²).
//! * [`AsorModel::new`]`(&cfg, vb)` builds the networks from a `VarBuilder`:
//!   a `VarMap` for training, a checkpoint's tensors for inference.
//! * [`AsorModel::losses`]: the paper's losses with the authors' weights.
//! * [`checkpoint`]: `config.json` + `model.safetensors`.
//! * [`Runner`]: step-wise inference with the motor state carried along.
//!
//! Convolutions run on `asor-kernels` (fast on the CPU, candle's own ops on
//! other devices); the weights are the same either way.

pub mod checkpoint;
mod confidence;
mod config;
pub mod layers;
mod model;
pub mod nets;
mod runner;

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};

use asor_proto::{Colour, Shape, TaskSpec};

pub use confidence::{CALIBRATION_FILE, Calibration, quantile};
pub use config::{Method, ModelConfig};
pub use layers::Mode;
pub use model::{
    ATT_PREFIX, AsorModel, DIS_PREFIX, LossOptions, Losses, RcTwins, Stream, StreamNegatives,
    TrainBatch, Vision, streams_for, weights,
};
pub use nets::MaskGrad;
pub use runner::{AttentionStep, Runner, StepOutput, TaskCode, VisionStep};

/// Errors of the model library.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A bad configuration.
    #[error("model configuration: {0}")]
    Config(String),
    /// A bad input to a network.
    #[error("model input: {0}")]
    Input(String),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A weights file did not load (truncated, corrupt, a tensor missing).
    #[error("{path}: {source}")]
    Weights {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: candle_core::Error,
    },
    /// A tensor operation failed (shapes, missing weights, …).
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

impl ModelError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> ModelError {
        ModelError::Io {
            path: path.to_owned(),
            source,
        }
    }

    pub(crate) fn weights(path: &Path, source: candle_core::Error) -> ModelError {
        ModelError::Weights {
            path: path.to_owned(),
            source,
        }
    }
}

/// The `[n, 13]` (shape + colour) and `[n, 17]` (action + shape + colour)
/// one-hot codes of `tasks`.
pub fn task_tensors(tasks: &[TaskSpec], dev: &Device) -> Result<(Tensor, Tensor), ModelError> {
    let n = tasks.len();
    let mut t17 = Vec::with_capacity(n * 17);
    let mut t13 = Vec::with_capacity(n * 13);
    for t in tasks {
        let h = t.one_hot();
        t17.extend_from_slice(&h);
        t13.extend_from_slice(&h[4..]);
    }
    Ok((
        Tensor::from_vec(t13, (n, 13), dev)?,
        Tensor::from_vec(t17, (n, 17), dev)?,
    ))
}

/// Shape and colour class labels (1-based; 0 is "fake/none") of `tasks`.
pub fn class_labels(tasks: &[TaskSpec], dev: &Device) -> Result<(Tensor, Tensor), ModelError> {
    let shape: Vec<u32> = tasks.iter().map(|t| t.shape.index() as u32 + 1).collect();
    let colour: Vec<u32> = tasks.iter().map(|t| t.colour.index() as u32 + 1).collect();
    Ok((
        Tensor::from_vec(shape, tasks.len(), dev)?,
        Tensor::from_vec(colour, tasks.len(), dev)?,
    ))
}

/// For each task, a task that names an object absent from a clean frame of
/// it: another of the paper tasks' objects, differing in shape and colour,
/// chosen by rotating through them with the element's index. The codes are
/// ones the positives use too, so the attention network cannot tell a
/// negative from the code alone.
pub fn negative_tasks(tasks: &[TaskSpec]) -> Vec<TaskSpec> {
    let objects = paper_objects();
    tasks
        .iter()
        .enumerate()
        .map(|(i, t)| {
            let others: Vec<&TaskSpec> = objects
                .iter()
                .filter(|o| o.shape != t.shape && o.colour != t.colour)
                .collect();
            let o = others[i % others.len()];
            TaskSpec::new(t.action, o.shape, o.colour)
        })
        .collect()
}

/// The distinct objects of the paper tasks, in [`TaskSpec::PAPER`] order.
fn paper_objects() -> Vec<TaskSpec> {
    let mut objects: Vec<TaskSpec> = Vec::new();
    for t in TaskSpec::PAPER {
        if !objects
            .iter()
            .any(|o| o.shape == t.shape && o.colour == t.colour)
        {
            objects.push(t);
        }
    }
    objects
}

/// A task naming a paper object that is *not* among `present` (the objects
/// a cluttered frame shows, the target among them) — the `i`-th such
/// object, rotating — or `None` when the frame holds every paper object.
/// Unlike [`negative_tasks`] it may share the target's shape or colour: a
/// frame with a red bowl, asked for a red plate, must answer "not here".
pub fn absent_paper_task(
    task: TaskSpec,
    present: &[(Shape, Colour)],
    i: usize,
) -> Option<TaskSpec> {
    let absent: Vec<TaskSpec> = paper_objects()
        .into_iter()
        .filter(|o| (o.shape, o.colour) != (task.shape, task.colour))
        .filter(|o| !present.contains(&(o.shape, o.colour)))
        .collect();
    (!absent.is_empty()).then(|| {
        let o = absent[i % absent.len()];
        TaskSpec::new(task.action, o.shape, o.colour)
    })
}

#[cfg(test)]
mod tests;
