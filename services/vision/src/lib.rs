//! The vision service: the encoder and generator of the VAE. The attention
//! stage's masked frame (or the frame, for methods without explicit
//! attention) → latent z and reconstruction.
//!
//! [`Core`] is the pure part (no bus, no clock); [`run`] the shell.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use asor_augment::chw_to_rgb;
use asor_model::{AsorModel, TaskCode, checkpoint};
use asor_proto::keys::{ATTENTION_MAP, TASK_SPEC, VISION_LATENT, VISION_RECONSTRUCTION};
use asor_proto::{Attention, Header, Latent, Reconstruction, TaskMsg, Tensor};
use asor_runtime::{
    Delivery, Dropped, Node, RuntimeConfig, Shutdown, TaskChange, TaskTracker, Viz, VizArgs,
};

/// The service's name on the bus.
pub const SERVICE: &str = "vision";

/// Flags of `asor-vision`.
#[derive(Debug, Clone, clap::Parser)]
#[command(
    name = "asor-vision",
    about = "VAE encoder and generator over the attended stream"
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

/// What the stage publishes for one input.
#[derive(Debug, Clone)]
pub struct Output {
    /// The latent (z is the mean at run time).
    pub latent: Latent,
    /// The reconstruction.
    pub reconstruction: Reconstruction,
}

/// The stage's state: the model and the current task (ASOR-IA's encoder
/// reads the task).
pub struct Core {
    model: AsorModel,
    tracker: TaskTracker,
    code: Option<TaskCode>,
    seq: u64,
}

impl Core {
    /// A stage around a loaded model.
    pub fn new(model: AsorModel) -> Core {
        Core {
            model,
            tracker: TaskTracker::new(),
            code: None,
            seq: 0,
        }
    }

    /// The model's input side.
    pub fn size(&self) -> u32 {
        self.model.config().size as u32
    }

    /// Takes in a task message.
    pub fn on_task(&mut self, m: &TaskMsg) -> Result<TaskChange, Dropped> {
        let change = self.tracker.update(m);
        if let TaskChange::Started(_, task) = change {
            self.code = Some(
                TaskCode::new(task, self.model.device())
                    .map_err(|e| Dropped::Model(e.to_string()))?,
            );
        }
        Ok(change)
    }

    /// One attention message → latent and reconstruction.
    pub fn on_attention(&mut self, a: &Attention) -> Result<Output, Dropped> {
        let (Some((episode, _)), Some(code)) = (self.tracker.current(), &self.code) else {
            return Err(Dropped::NoTask);
        };
        if !self.tracker.accepts(&a.header) {
            return Err(Dropped::OtherEpisode {
                got: a.header.episode_id,
                current: episode,
            });
        }
        let s = self.size();
        if a.masked.shape != [3, s, s] {
            return Err(Dropped::Mismatch(format!(
                "masked frame of shape {:?}, the model takes [3, {s}, {s}]",
                a.masked.shape
            )));
        }
        let input = a
            .masked
            .to_f32_vec()
            .ok_or_else(|| Dropped::Mismatch("masked frame is not F32".into()))?;
        let v = self
            .model
            .vision_step(&input, code)
            .map_err(|e| Dropped::Model(e.to_string()))?;
        let header = Header::derived(&a.header, SERVICE, self.seq);
        self.seq += 1;
        Ok(Output {
            latent: Latent {
                header: header.clone(),
                z: v.mean.clone(),
                mean: v.mean,
                logstd: v.log_std,
            },
            reconstruction: Reconstruction {
                header,
                image: Tensor::from_f32(&[3, s, s], &v.reconstruction),
            },
        })
    }
}

/// Mean |μ| and mean σ of a latent, the statistics logged per frame.
pub fn latent_stats(l: &Latent) -> (f64, f64) {
    let n = l.mean.len().max(1) as f64;
    let mean_abs = l.mean.iter().map(|v| f64::from(v.abs())).sum::<f64>() / n;
    let std = l.logstd.iter().map(|v| f64::from(v.exp())).sum::<f64>() / n;
    (mean_abs, std)
}

fn log(viz: &Viz, o: &Output, s: u32) {
    let h = &o.latent.header;
    let (mean_abs, std) = latent_stats(&o.latent);
    viz.scalars(h, "vision/latent", &[("mean_abs", mean_abs), ("std", std)]);
    if viz.image_due(h)
        && let Some(v) = o.reconstruction.image.to_f32_vec()
    {
        viz.rgb(
            h,
            "vision/reconstruction",
            s,
            s,
            &chw_to_rgb(&v, s as usize),
        );
    }
}

/// Runs the service until `shutdown`.
pub async fn run(args: Args, mut shutdown: Shutdown) -> anyhow::Result<()> {
    let model = checkpoint::load(&args.checkpoint, &candle_core::Device::Cpu)
        .with_context(|| format!("loading the checkpoint {}", args.checkpoint.display()))?;
    tracing::info!(method = %model.config().method, dz = model.config().dz, "checkpoint loaded");
    let mut core = Core::new(model);
    let viz = Viz::open(&args.viz, SERVICE)?;
    let node = Arc::new(Node::open(&args.bus, SERVICE).await?);
    let inputs = node.subscriber(ATTENTION_MAP).await?;
    let tasks = node.subscriber(TASK_SPEC).await?;
    let latents = node.publisher(VISION_LATENT, Delivery::Reliable).await?;
    let recons = node
        .publisher(VISION_RECONSTRUCTION, Delivery::Latest)
        .await?;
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
                    Ok(TaskChange::Started(episode, task)) => tracing::info!(episode, %task, "new episode"),
                    Ok(TaskChange::Same) => {}
                    Err(d) => d.count(&stats),
                }
            }
            a = inputs.recv() => {
                let a = match a { Ok(a) => a, Err(e) => break Err(e.into()) };
                match tokio::task::block_in_place(|| core.on_attention(&a)) {
                    Ok(o) => {
                        if let Err(e) = latents.put(&o.latent).await { break Err(e.into()); }
                        if let Err(e) = recons.put(&o.reconstruction).await { break Err(e.into()); }
                        log(&viz, &o, core.size());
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
