//! The motor service: the LSTM-MDN. Latent and task → the next joint
//! command, the authors' row `[gripper, joint1..joint6]`. The recurrent
//! state lives here and starts afresh with every new episode or task.
//!
//! [`Core`] is the pure part (no bus, no clock); its [`Stage`] declaration
//! is the rest, which [`asor_runtime::serve`] runs.

use asor_model::{AsorModel, Calibration, TaskCode, checkpoint, nets::MotorState};
use asor_proto::keys::{self, MOTOR_COMMAND, Service, VISION_LATENT};
use asor_proto::{Confidence, Header, Latent, MotorCommand, TaskSpec};
use asor_runtime::{
    CheckpointArgs, Delivery, Dropped, Node, Now, Pipe, Shutdown, Stage, Stats, Viz,
};
use candle_core::Device;

#[cfg(test)]
mod tests;

/// The service's names.
pub const SERVICE: Service = keys::MOTOR;
/// What `--help` says the binary does.
pub const ABOUT: &str = "LSTM-MDN motor network: latent to joint command";

/// Names of the command row's entries, as the dataset's CSV columns.
pub const CHANNELS: [&str; 7] = [
    "gripper", "joint1", "joint2", "joint3", "joint4", "joint5", "joint6",
];

/// The stage's state: the model (with its confidence calibration, if the
/// checkpoint has one), the task and the recurrent state.
pub struct Core {
    model: AsorModel,
    calibration: Option<Calibration>,
    episode: Option<(TaskCode, MotorState)>,
    steps: u64,
    resets: u64,
    seq: u64,
    /// The checkpoint's id, stamped in every command (0: none, the latent's
    /// is kept).
    model_id: u64,
}

impl Core {
    /// A stage around a loaded model; without a calibration its commands
    /// carry no confidence margin (the arm bridge's gate lets them pass).
    pub fn new(model: AsorModel, calibration: Option<Calibration>) -> Core {
        Core {
            model,
            calibration,
            episode: None,
            steps: 0,
            resets: 0,
            seq: 0,
            model_id: 0,
        }
    }

    /// The stage of checkpoint `id` ([`asor_runtime::model_id_of`]): its
    /// commands carry the id, and latents of another checkpoint are dropped.
    pub fn with_model(mut self, id: u64) -> Core {
        self.model_id = id;
        self
    }

    /// Steps taken in the current episode.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Times the state was reset (one per episode or task).
    pub fn resets(&self) -> u64 {
        self.resets
    }

    /// A new episode or task: a fresh recurrent state.
    pub fn start(&mut self, task: TaskSpec) -> Result<(), Dropped> {
        let fail = |e: asor_model::ModelError| Dropped::Model(e.to_string());
        let code = TaskCode::new(task, self.model.device()).map_err(fail)?;
        let state = self.model.motor_state().map_err(fail)?;
        self.episode = Some((code, state));
        self.steps = 0;
        self.resets += 1;
        Ok(())
    }

    /// One latent of the current episode → the next command (header
    /// derived from the latent's).
    pub fn on_latent(&mut self, l: &Latent) -> Result<MotorCommand, Dropped> {
        let (code, state) = self.episode.as_mut().ok_or(Dropped::NoTask)?;
        let dz = self.model.config().dz;
        if l.z.len() != dz {
            return Err(Dropped::Mismatch(format!(
                "latent of {} values, the model takes {dz}",
                l.z.len()
            )));
        }
        let (row, spread) = self
            .model
            .motor_row_spread(&l.z, code, state)
            .map_err(|e| Dropped::Model(e.to_string()))?;
        self.steps += 1;
        let mut header = Header::derived(&l.header, SERVICE.name, self.seq);
        if self.model_id != 0 {
            header.model = self.model_id;
        }
        self.seq += 1;
        let confidence = match &self.calibration {
            Some(c) => c.confidence(spread, l.input_error),
            None => Confidence {
                spread,
                input_error: l.input_error,
                margin: None,
            },
        };
        Ok(MotorCommand {
            header,
            row,
            confidence,
        })
    }
}

impl Stage for Core {
    const SERVICE: Service = SERVICE;
    type Ports = Pipe<Latent, MotorCommand>;

    fn model(&self) -> u64 {
        self.model_id
    }

    async fn ports(&mut self, node: &Node) -> anyhow::Result<Self::Ports> {
        Ok(Pipe::every(node, VISION_LATENT, MOTOR_COMMAND, Delivery::Reliable).await?)
    }

    fn on_task(&mut self, _: Now, _: u64, task: TaskSpec) -> Result<Option<MotorCommand>, Dropped> {
        self.start(task).map(|()| None)
    }

    fn on_input(&mut self, _: Now, l: Latent) -> Result<Option<MotorCommand>, Dropped> {
        self.on_latent(&l).map(Some)
    }

    fn log(&self, viz: &Viz, c: &MotorCommand) {
        let values: Vec<(&str, f64)> = CHANNELS
            .iter()
            .zip(c.row)
            .map(|(n, v)| (*n, f64::from(v)))
            .collect();
        viz.scalars(&c.header, "motor/command", &values);
        let k = &c.confidence;
        let mut conf = vec![
            ("spread", f64::from(k.spread)),
            ("input_error", f64::from(k.input_error)),
        ];
        if let Some(m) = k.margin {
            conf.push(("margin", f64::from(m)));
        }
        viz.scalars(&c.header, "motor/confidence", &conf);
    }

    fn report(&self, stats: &Stats) {
        stats.set_extra("state_resets", self.resets);
    }
}

/// Runs the service until `shutdown`.
pub async fn run(args: CheckpointArgs, shutdown: Shutdown) -> anyhow::Result<()> {
    args.serve(
        |d| {
            let model = checkpoint::load(d, &Device::Cpu)?;
            let calibration = Calibration::load(d)?;
            if calibration.is_none() {
                tracing::warn!(
                    checkpoint = %d.display(),
                    "no confidence.json: commands carry no confidence margin \
                     (asor calibrate writes one)"
                );
            }
            Ok::<_, asor_model::ModelError>((model, calibration))
        },
        |(model, calibration), id| Core::new(model, calibration).with_model(id),
        shutdown,
    )
    .await
}
