//! The scripted expert as a [`Policy`]: the ceiling of the simulated tasks
//! and the harness's own check.

use crate::{EvalError, Observation, Policy, PolicyAction, PolicyViz};
use asor_proto::TaskSpec;
use asor_world::Expert;

/// The scripted demonstrator of `asor-world` as a policy. It is privileged:
/// it reads the true object poses from `obs.sim` and ignores the frame. It
/// commands every control step (10 Hz, like the recordings) and its commands
/// go through the same dataset row → pulses conversion as a learned
/// policy's, so its success rate also checks that path.
#[derive(Debug, Clone)]
pub struct ExpertPolicy {
    input_size: u32,
    expert: Option<Expert>,
}

impl ExpertPolicy {
    /// An expert whose (unused) frames are rendered at `input_size`²; keep it
    /// small, rendering is most of the harness's cost for this policy.
    pub fn new(input_size: u32) -> ExpertPolicy {
        ExpertPolicy {
            input_size: input_size.max(1),
            expert: None,
        }
    }
}

impl Default for ExpertPolicy {
    /// Frames at 64².
    fn default() -> ExpertPolicy {
        ExpertPolicy::new(64)
    }
}

impl Policy for ExpertPolicy {
    fn name(&self) -> String {
        "expert".to_owned()
    }

    fn input_size(&self) -> u32 {
        self.input_size
    }

    fn period_steps(&self) -> u32 {
        1
    }

    fn reset(&mut self, task: TaskSpec, trial_seed: u64) -> Result<(), EvalError> {
        self.expert = Some(Expert::new(task, trial_seed));
        Ok(())
    }

    fn act(&mut self, obs: &Observation) -> Result<PolicyAction, EvalError> {
        let expert = self
            .expert
            .as_mut()
            .ok_or_else(|| EvalError::Policy("expert: act before reset".to_owned()))?;
        let a = expert.act(obs.sim);
        Ok(PolicyAction {
            row: a.pulses.to_dataset_row(a.open),
            viz: PolicyViz::default(),
            ..PolicyAction::default()
        })
    }
}
