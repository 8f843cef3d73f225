//! The attention service: frame and task → attention map and masked frame.
//!
//! With explicit attention (ASOR-EA, TFA) the checkpoint's attention network
//! runs; for the other methods the stage passes the frame through with a
//! 1 × 1 map of ones, so the vision stage always reads [`ATTENTION_MAP`].
//!
//! [`Core`] is the pure part (no bus, no clock); [`run`] the shell.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use asor_augment::{Preprocess, chw_to_rgb};
use asor_model::{AsorModel, TaskCode, checkpoint};
use asor_proto::keys::{ATTENTION_MAP, AUGMENTOR_FRAME, TASK_SPEC};
use asor_proto::{Attention, Frame, Header, TaskMsg, Tensor};
use asor_runtime::{
    Delivery, Dropped, Node, RuntimeConfig, Shutdown, TaskChange, TaskTracker, Viz, VizArgs,
};
use image::RgbImage;

/// The service's name on the bus.
pub const SERVICE: &str = "attention";

/// Flags of `asor-attention`.
#[derive(Debug, Clone, clap::Parser)]
#[command(
    name = "asor-attention",
    about = "Task-conditioned attention over the camera stream"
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

/// The stage's state: the model, the preprocessing and the current task.
pub struct Core {
    model: AsorModel,
    pre: Preprocess,
    tracker: TaskTracker,
    code: Option<TaskCode>,
    seq: u64,
}

impl Core {
    /// A stage around a loaded model.
    pub fn new(model: AsorModel) -> Core {
        let size = model.config().size as u32;
        Core {
            model,
            pre: Preprocess { size },
            tracker: TaskTracker::new(),
            code: None,
            seq: 0,
        }
    }

    /// The model's input side.
    pub fn size(&self) -> u32 {
        self.pre.size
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

    /// One frame → its attention message (header derived from the frame's,
    /// so frame id, episode and capture time travel on).
    pub fn on_frame(&mut self, f: &Frame) -> Result<Attention, Dropped> {
        let (Some((episode, _)), Some(code)) = (self.tracker.current(), &self.code) else {
            return Err(Dropped::NoTask);
        };
        if !self.tracker.accepts(&f.header) {
            return Err(Dropped::OtherEpisode {
                got: f.header.episode_id,
                current: episode,
            });
        }
        let img = RgbImage::from_raw(f.width, f.height, f.rgb.clone())
            .ok_or_else(|| Dropped::Mismatch("frame bytes do not fill width x height".into()))?;
        let chw = self.pre.chw(&img, (0, 0));
        let s = self.pre.size;
        let (map, side, masked) = match self
            .model
            .attention_step(&chw, code)
            .map_err(|e| Dropped::Model(e.to_string()))?
        {
            Some(a) => (a.map, a.side as u32, a.masked),
            None => (vec![1.0], 1, chw),
        };
        let header = Header::derived(&f.header, SERVICE, self.seq);
        self.seq += 1;
        Ok(Attention {
            header,
            map: Tensor::from_f32(&[side, side], &map),
            masked: Tensor::from_f32(&[3, s, s], &masked),
        })
    }
}

/// The map over the frame: `s × s` RGBA, warm colour with opacity growing
/// with attention (nearest-neighbour upsampling, as the map is blocky).
pub fn overlay(map: &[f32], side: usize, s: usize) -> Vec<u8> {
    let mut out = vec![0u8; s * s * 4];
    if side == 0 || map.len() != side * side {
        return out;
    }
    for y in 0..s {
        for x in 0..s {
            let a = map[(y * side / s) * side + x * side / s].clamp(0.0, 1.0);
            let o = (y * s + x) * 4;
            out[o] = 255;
            out[o + 1] = (200.0 * a) as u8;
            out[o + 2] = 0;
            out[o + 3] = (170.0 * a) as u8;
        }
    }
    out
}

fn log(viz: &Viz, f: &Frame, a: &Attention, s: u32) {
    if !viz.image_due(&f.header) {
        return;
    }
    let h = &a.header;
    viz.rgb(h, "attention/overlay/frame", f.width, f.height, &f.rgb);
    if let (Some(map), Some(masked)) = (a.map.to_f32_vec(), a.masked.to_f32_vec()) {
        let side = a.map.shape[0] as usize;
        // The overlay is drawn at the frame's resolution so it lines up.
        let w = f.width as usize;
        if f.width == f.height {
            viz.rgba(
                h,
                "attention/overlay/map",
                f.width,
                f.height,
                &overlay(&map, side, w),
            );
        }
        viz.rgb(
            h,
            "attention/masked",
            s,
            s,
            &chw_to_rgb(&masked, s as usize),
        );
    }
}

/// Runs the service until `shutdown`.
pub async fn run(args: Args, mut shutdown: Shutdown) -> anyhow::Result<()> {
    let model = checkpoint::load(&args.checkpoint, &candle_core::Device::Cpu)
        .with_context(|| format!("loading the checkpoint {}", args.checkpoint.display()))?;
    tracing::info!(method = %model.config().method, size = model.config().size, "checkpoint loaded");
    let mut core = Core::new(model);
    let viz = Viz::open(&args.viz, SERVICE)?;
    let node = Arc::new(Node::open(&args.bus, SERVICE).await?);
    let frames = node.latest(AUGMENTOR_FRAME).await?;
    let tasks = node.subscriber(TASK_SPEC).await?;
    let out = node.publisher(ATTENTION_MAP, Delivery::Reliable).await?;
    let health = node
        .spawn_health(Duration::from_secs(1), shutdown.clone())
        .await?;
    let stats = node.stats().clone();
    let result = loop {
        tokio::select! {
            () = shutdown.wait() => break Ok(()),
            t = tasks.recv() => {
                let t = match t { Ok(t) => t, Err(e) => break Err(e.into()) };
                match core.on_task(&t) {
                    Ok(TaskChange::Started(episode, task)) => {
                        tracing::info!(episode, %task, "new episode");
                        viz.text(&t.header, "task", &format!("**{task}** (episode {episode})"));
                    }
                    Ok(TaskChange::Same) => {}
                    Err(d) => d.count(&stats),
                }
            }
            f = frames.recv() => {
                match tokio::task::block_in_place(|| core.on_frame(&f)) {
                    Ok(a) => {
                        if let Err(e) = out.put(&a).await { break Err(e.into()); }
                        log(&viz, &f, &a, core.size());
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
