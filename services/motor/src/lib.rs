//! The motor service: the LSTM-MDN. Latent and task → the next joint
//! command, the authors' row `[gripper, joint1..joint6]`. The recurrent
//! state lives here and starts afresh with every new episode or task.
//!
//! [`Core`] is the pure part (no bus, no clock); [`run`] the shell.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use asor_model::{AsorModel, TaskCode, checkpoint, nets::MotorState};
use asor_proto::keys::{MOTOR_COMMAND, TASK_SPEC, VISION_LATENT};
use asor_proto::{Header, Latent, MotorCommand, TaskMsg};
use asor_runtime::{
    Delivery, Dropped, Node, RuntimeConfig, Shutdown, TaskChange, TaskTracker, Viz, VizArgs,
};

/// The service's name on the bus.
pub const SERVICE: &str = "motor";

/// Names of the command row's entries, as the dataset's CSV columns.
pub const CHANNELS: [&str; 7] = [
    "gripper", "joint1", "joint2", "joint3", "joint4", "joint5", "joint6",
];

/// Flags of `asor-motor`.
#[derive(Debug, Clone, clap::Parser)]
#[command(
    name = "asor-motor",
    about = "LSTM-MDN motor network: latent to joint command"
)]
pub struct Args {
    /// Zenoh session.
    #[command(flatten)]
    pub bus: RuntimeConfig,
    /// Rerun logging.
    #[command(flatten)]
    pub viz: VizArgs,
    /// Checkpoint directory (`config.json` + `model.safetensors`).
    #[arg(long)]
    pub checkpoint: PathBuf,
}

/// The stage's state: the model, the task and the recurrent state.
pub struct Core {
    model: AsorModel,
    tracker: TaskTracker,
    episode: Option<(TaskCode, MotorState)>,
    steps: u64,
    resets: u64,
    seq: u64,
}

impl Core {
    /// A stage around a loaded model.
    pub fn new(model: AsorModel) -> Core {
        Core {
            model,
            tracker: TaskTracker::new(),
            episode: None,
            steps: 0,
            resets: 0,
            seq: 0,
        }
    }

    /// Steps taken in the current episode.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Times the state was reset (one per episode or task).
    pub fn resets(&self) -> u64 {
        self.resets
    }

    /// Takes in a task message; a new episode or task resets the state.
    pub fn on_task(&mut self, m: &TaskMsg) -> Result<TaskChange, Dropped> {
        let change = self.tracker.update(m);
        if let TaskChange::Started(_, task) = change {
            let fail = |e: asor_model::ModelError| Dropped::Model(e.to_string());
            let code = TaskCode::new(task, self.model.device()).map_err(fail)?;
            let state = self.model.motor_state().map_err(fail)?;
            self.episode = Some((code, state));
            self.steps = 0;
            self.resets += 1;
        }
        Ok(change)
    }

    /// One latent → the next command (header derived from the latent's).
    pub fn on_latent(&mut self, l: &Latent) -> Result<MotorCommand, Dropped> {
        let (Some((current, _)), Some((code, state))) =
            (self.tracker.current(), self.episode.as_mut())
        else {
            return Err(Dropped::NoTask);
        };
        if !self.tracker.accepts(&l.header) {
            return Err(Dropped::OtherEpisode {
                got: l.header.episode_id,
                current,
            });
        }
        let dz = self.model.config().dz;
        if l.z.len() != dz {
            return Err(Dropped::Mismatch(format!(
                "latent of {} values, the model takes {dz}",
                l.z.len()
            )));
        }
        let row = self
            .model
            .motor_row(&l.z, code, state)
            .map_err(|e| Dropped::Model(e.to_string()))?;
        self.steps += 1;
        let header = Header::derived(&l.header, SERVICE, self.seq);
        self.seq += 1;
        Ok(MotorCommand { header, row })
    }
}

/// Runs the service until `shutdown`.
pub async fn run(args: Args, mut shutdown: Shutdown) -> anyhow::Result<()> {
    let model = checkpoint::load(&args.checkpoint, &candle_core::Device::Cpu)
        .with_context(|| format!("loading the checkpoint {}", args.checkpoint.display()))?;
    tracing::info!(method = %model.config().method, "checkpoint loaded");
    let mut core = Core::new(model);
    let viz = Viz::open(&args.viz, SERVICE)?;
    let node = Arc::new(Node::open(&args.bus, SERVICE).await?);
    let latents = node.subscriber(VISION_LATENT).await?;
    let tasks = node.subscriber(TASK_SPEC).await?;
    let commands = node.publisher(MOTOR_COMMAND, Delivery::Reliable).await?;
    let health = node
        .spawn_health(Duration::from_secs(1), shutdown.clone())
        .await?;
    let stats = node.stats().clone();
    let result: anyhow::Result<()> = loop {
        tokio::select! {
            () = shutdown.wait() => break Ok(()),
            t = tasks.recv() => {
                let t = match t { Ok(t) => t, Err(e) => break Err(e.into()) };
                match core.on_task(&t) {
                    Ok(TaskChange::Started(episode, task)) => {
                        tracing::info!(episode, %task, "new episode: motor state reset");
                        stats.set_extra("state_resets", core.resets());
                    }
                    Ok(TaskChange::Same) => {}
                    Err(d) => d.count(&stats),
                }
            }
            l = latents.recv() => {
                let l = match l { Ok(l) => l, Err(e) => break Err(e.into()) };
                match tokio::task::block_in_place(|| core.on_latent(&l)) {
                    Ok(c) => {
                        if let Err(e) = commands.put(&c).await { break Err(e.into()); }
                        let values: Vec<(&str, f64)> =
                            CHANNELS.iter().zip(c.row).map(|(n, v)| (*n, f64::from(v))).collect();
                        viz.scalars(&c.header, "motor/command", &values);
                    }
                    Err(d) => d.count(&stats),
                }
            }
        }
    };
    health.abort();
    viz.flush();
    node.close_shared().await?;
    result
}

#[cfg(test)]
mod tests;
