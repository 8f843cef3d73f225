//! Step-wise inference: one frame in, the next command out, with the
//! motor network's state carried between steps. The same calls, split by
//! stage, are what the attention, vision and motor services run.

use candle_core::{Device, Tensor};

use asor_proto::{Confidence, TaskSpec};

use crate::layers::Mode;
use crate::model::AsorModel;
use crate::nets::MotorState;
use crate::{ModelError, task_tensors};

/// What one policy step produced.
#[derive(Debug, Clone)]
pub struct StepOutput {
    /// The next command, the authors' row `[gripper, joint1..joint6]`.
    pub row: [f32; 7],
    /// The attention map, `a × a` row-major in [0, 1] (explicit attention).
    pub attention: Option<Vec<f32>>,
    /// The masked frame, CHW in [-1, 1] (explicit attention).
    pub masked: Option<Vec<f32>>,
    /// The reconstruction of the frame, CHW in [-1, 1].
    pub reconstruction: Vec<f32>,
    /// The latent mean.
    pub latent: Vec<f32>,
    /// The mixture's spread and the generator's error on its input
    /// (uncalibrated [`Confidence`]: see [`crate::Calibration`]).
    pub confidence: Confidence,
}

/// A task's one-hot codes on the model's device, made once per episode.
#[derive(Debug, Clone)]
pub struct TaskCode {
    spec: TaskSpec,
    t13: Tensor,
    t17: Tensor,
}

impl TaskCode {
    /// The codes of `spec` on `dev`.
    pub fn new(spec: TaskSpec, dev: &Device) -> Result<TaskCode, ModelError> {
        let (t13, t17) = task_tensors(&[spec], dev)?;
        Ok(TaskCode { spec, t13, t17 })
    }

    /// The task.
    pub fn spec(&self) -> TaskSpec {
        self.spec
    }
}

/// The attention stage's output for one frame.
#[derive(Debug, Clone)]
pub struct AttentionStep {
    /// The map, `side × side` row-major in [0, 1].
    pub map: Vec<f32>,
    /// The map's side (the model's `size / 8`).
    pub side: usize,
    /// The masked frame, CHW in [-1, 1].
    pub masked: Vec<f32>,
}

/// The vision stage's output for one frame.
#[derive(Debug, Clone)]
pub struct VisionStep {
    /// The latent mean (what the motor network reads at run time).
    pub mean: Vec<f32>,
    /// The latent log standard deviation.
    pub log_std: Vec<f32>,
    /// The reconstruction of the frame, CHW in [-1, 1].
    pub reconstruction: Vec<f32>,
    /// The generator's mean squared error on `input` ([`AsorModel::input_error`]).
    pub input_error: f32,
}

fn check_values(what: &str, v: &[f32], want: usize) -> Result<(), ModelError> {
    if v.len() != want {
        return Err(ModelError::Input(format!(
            "{what} has {} values, the model takes {want}",
            v.len()
        )));
    }
    if let Some(bad) = v.iter().find(|x| !x.is_finite()) {
        return Err(ModelError::Input(format!(
            "{what} holds a non-finite value {bad}"
        )));
    }
    Ok(())
}

impl AsorModel {
    /// The attention stage on one preprocessed frame (CHW, `3·s·s` values
    /// in [-1, 1]); `None` for methods without explicit attention.
    pub fn attention_step(
        &self,
        chw: &[f32],
        task: &TaskCode,
    ) -> Result<Option<AttentionStep>, ModelError> {
        let s = self.config().size;
        check_values("frame", chw, 3 * s * s)?;
        let x = Tensor::from_slice(chw, (1, 3, s, s), self.device())?;
        let Some((out, masked)) = self.attend(&x, &task.t13, Mode::Eval)? else {
            return Ok(None);
        };
        Ok(Some(AttentionStep {
            map: out.mask.flatten_all()?.to_vec1()?,
            side: self.config().att_side(),
            masked: masked.flatten_all()?.to_vec1()?,
        }))
    }

    /// The vision stage (encoder and generator) on the encoder's input: the
    /// masked frame with explicit attention, else the preprocessed frame.
    pub fn vision_step(&self, input: &[f32], task: &TaskCode) -> Result<VisionStep, ModelError> {
        let cfg = self.config();
        let s = cfg.size;
        check_values("encoder input", input, 3 * s * s)?;
        let dev = self.device();
        let x = Tensor::from_slice(input, (1, 3, s, s), dev)?;
        let zeros = Tensor::zeros((1, cfg.dz), candle_core::DType::F32, dev)?;
        let e = self.encode(&x, &task.t13, &zeros, Mode::Eval)?;
        let generated = self.generator.fwd(&e.z, Mode::Eval)?;
        let input_error = self.input_error(&x, &generated)?.to_vec1::<f32>()?[0];
        Ok(VisionStep {
            mean: e.mean.flatten_all()?.to_vec1()?,
            log_std: e.log_std.flatten_all()?.to_vec1()?,
            reconstruction: generated.narrow(1, 0, 3)?.flatten_all()?.to_vec1()?,
            input_error,
        })
    }

    /// A fresh motor state (start of an episode).
    pub fn motor_state(&self) -> Result<MotorState, ModelError> {
        Ok(self.motor.zero_state(1, self.device())?)
    }

    /// The motor stage: latent `z` (`dz` values) → the next command row
    /// `[gripper, joint1..joint6]`, advancing `state`.
    pub fn motor_row(
        &self,
        z: &[f32],
        task: &TaskCode,
        state: &mut MotorState,
    ) -> Result<[f32; 7], ModelError> {
        Ok(self.motor_row_spread(z, task, state)?.0)
    }

    /// [`AsorModel::motor_row`] with the mixture's spread.
    pub fn motor_row_spread(
        &self,
        z: &[f32],
        task: &TaskCode,
        state: &mut MotorState,
    ) -> Result<([f32; 7], f32), ModelError> {
        check_values("latent", z, self.config().dz)?;
        let z = Tensor::from_slice(z, (1, z.len()), self.device())?;
        let (row, spread) = self.motor_step_spread(&task.t17, &z, state)?;
        let row: Vec<f32> = row.flatten_all()?.to_vec1()?;
        let mut out = [0f32; 7];
        out.copy_from_slice(&row);
        Ok((out, spread.to_vec1::<f32>()?[0]))
    }
}

/// A trained policy run one frame at a time (batch 1, batch norm with its
/// running statistics, the latent's mean rather than a sample): the three
/// stages of the services, chained in one process.
pub struct Runner {
    model: AsorModel,
    task: Option<TaskCode>,
    state: Option<MotorState>,
}

impl Runner {
    /// Wraps a loaded model.
    pub fn new(model: AsorModel) -> Runner {
        Runner {
            model,
            task: None,
            state: None,
        }
    }

    /// The model.
    pub fn model(&self) -> &AsorModel {
        &self.model
    }

    /// Starts a new episode for `task`: the motor state is reset.
    pub fn reset(&mut self, task: TaskSpec) -> Result<(), ModelError> {
        self.task = Some(TaskCode::new(task, self.model.device())?);
        self.state = Some(self.model.motor_state()?);
        Ok(())
    }

    /// The current task.
    pub fn task(&self) -> Option<TaskSpec> {
        self.task.as_ref().map(TaskCode::spec)
    }

    /// One step on a preprocessed frame (CHW, `3·s·s` values in [-1, 1]).
    pub fn step(&mut self, chw: &[f32]) -> Result<StepOutput, ModelError> {
        let (Some(task), Some(state)) = (&self.task, self.state.as_mut()) else {
            return Err(ModelError::Input("no task: call reset first".into()));
        };
        let att = self.model.attention_step(chw, task)?;
        let input = att.as_ref().map_or(chw, |a| &a.masked[..]);
        let v = self.model.vision_step(input, task)?;
        let (row, spread) = self.model.motor_row_spread(&v.mean, task, state)?;
        Ok(StepOutput {
            row,
            confidence: Confidence {
                spread,
                input_error: v.input_error,
                margin: None,
            },
            attention: att.as_ref().map(|a| a.map.clone()),
            masked: att.map(|a| a.masked),
            reconstruction: v.reconstruction,
            latent: v.mean,
        })
    }
}
