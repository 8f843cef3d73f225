//! A trained checkpoint as an [`asor_eval::Policy`]: the frame goes
//! through the same preprocessing as training (`asor_augment::Preprocess`),
//! then the [`asor_model::Runner`].

use std::path::Path;

use asor_augment::Preprocess;
use asor_eval::{EvalError, Observation, Policy, PolicyAction, PolicyViz};
use asor_model::{Runner, checkpoint};
use asor_proto::TaskSpec;
use candle_core::Device;
use image::{GrayImage, RgbImage};

use crate::train::chw_to_rgb;

/// A checkpoint run one frame at a time.
pub struct ModelPolicy {
    runner: Runner,
    pre: Preprocess,
    name: String,
    viz: bool,
}

impl ModelPolicy {
    /// Loads the checkpoint in `dir`; `viz` asks for attention and
    /// reconstruction pictures each step (for recordings).
    pub fn load(dir: &Path, viz: bool) -> Result<ModelPolicy, EvalError> {
        let model = checkpoint::load(dir, &Device::Cpu)
            .map_err(|e| EvalError::Policy(format!("loading {}: {e}", dir.display())))?;
        let size = model.config().size as u32;
        let name = model.config().method.to_string();
        Ok(ModelPolicy {
            runner: Runner::new(model),
            pre: Preprocess { size },
            name,
            viz,
        })
    }
}

impl Policy for ModelPolicy {
    fn name(&self) -> String {
        self.name.clone()
    }

    fn input_size(&self) -> u32 {
        self.pre.size
    }

    fn period_steps(&self) -> u32 {
        self.runner.model().config().step_size as u32
    }

    fn reset(&mut self, task: TaskSpec, _trial_seed: u64) -> Result<(), EvalError> {
        self.runner
            .reset(task)
            .map_err(|e| EvalError::Policy(e.to_string()))
    }

    fn act(&mut self, obs: &Observation) -> Result<PolicyAction, EvalError> {
        let x = self.pre.chw(obs.frame, (0, 0));
        let out = self
            .runner
            .step(&x)
            .map_err(|e| EvalError::Policy(e.to_string()))?;
        let mut viz = PolicyViz::default();
        if self.viz {
            let s = self.pre.size as usize;
            let cfg = self.runner.model().config();
            viz.reconstruction =
                RgbImage::from_raw(s as u32, s as u32, chw_to_rgb(&out.reconstruction, s));
            viz.masked = out
                .masked
                .as_ref()
                .and_then(|m| RgbImage::from_raw(s as u32, s as u32, chw_to_rgb(m, s)));
            viz.attention = out.attention.as_ref().and_then(|a| {
                let side = cfg.att_side() as u32;
                GrayImage::from_raw(
                    side,
                    side,
                    a.iter()
                        .map(|v| (v.clamp(0.0, 1.0) * 255.0) as u8)
                        .collect(),
                )
            });
        }
        Ok(PolicyAction { row: out.row, viz })
    }
}
