//! Step-wise inference: one frame in, the next command out, with the
//! motor network's state carried between steps. The same calls, split by
//! stage, are what the attention, vision and motor services run.

use candle_core::{Device, Tensor};

use asor_proto::TaskSpec;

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
}

/// A trained policy run one frame at a time (batch 1, batch norm with its
/// running statistics, the latent's mean rather than a sample).
pub struct Runner {
    model: AsorModel,
    task: Option<(TaskSpec, Tensor, Tensor)>,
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
        let (t13, t17) = task_tensors(&[task], self.model.device())?;
        self.task = Some((task, t13, t17));
        self.state = Some(self.model.motor.zero_state(1, self.model.device())?);
        Ok(())
    }

    /// The current task.
    pub fn task(&self) -> Option<TaskSpec> {
        self.task.as_ref().map(|t| t.0)
    }

    /// One step on a preprocessed frame (CHW, `3·s·s` values in [-1, 1]).
    pub fn step(&mut self, chw: &[f32]) -> Result<StepOutput, ModelError> {
        let cfg = self.model.config();
        let s = cfg.size;
        if chw.len() != 3 * s * s {
            return Err(ModelError::Input(format!(
                "frame has {} values, the model takes 3 x {s} x {s}",
                chw.len()
            )));
        }
        if let Some(bad) = chw.iter().find(|v| !v.is_finite()) {
            return Err(ModelError::Input(format!(
                "frame holds a non-finite value {bad}"
            )));
        }
        let Some((_, t13, t17)) = &self.task else {
            return Err(ModelError::Input("no task: call reset first".into()));
        };
        let dev: &Device = self.model.device();
        let x = Tensor::from_slice(chw, (1, 3, s, s), dev)?;
        let zeros = Tensor::zeros((1, cfg.dz), candle_core::DType::F32, dev)?;
        let v = self.model.vision(&x, t13, &zeros, Mode::Eval)?;
        let state = self
            .state
            .as_mut()
            .expect("reset sets the state with the task");
        let row = self.model.motor_step(t17, &v.encoded.mean, state)?;
        let row: Vec<f32> = row.flatten_all()?.to_vec1()?;
        let mut out = [0f32; 7];
        out.copy_from_slice(&row);
        Ok(StepOutput {
            row: out,
            attention: v
                .attention
                .as_ref()
                .map(|a| a.mask.flatten_all().and_then(|t| t.to_vec1()))
                .transpose()?,
            masked: v
                .masked
                .as_ref()
                .map(|m| m.flatten_all().and_then(|t| t.to_vec1()))
                .transpose()?,
            reconstruction: v.generated.narrow(1, 0, 3)?.flatten_all()?.to_vec1()?,
            latent: v.encoded.mean.flatten_all()?.to_vec1()?,
        })
    }
}
