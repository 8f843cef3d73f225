//! The vision service: the encoder and generator of the VAE. The attention
//! stage's masked frame (or the frame, for methods without explicit
//! attention) → latent z and reconstruction.
//!
//! [`Core`] is the pure part (no bus, no clock); its [`Stage`] declaration
//! is the rest, which [`asor_runtime::serve`] runs.

use asor_augment::chw_to_rgb;
use asor_model::{AsorModel, TaskCode, checkpoint};
use asor_proto::keys::{self, ATTENTION_MAP, Service, VISION_LATENT, VISION_RECONSTRUCTION};
use asor_proto::{Attention, Header, Latent, Reconstruction, TaskSpec, Tensor};
use asor_runtime::{
    CheckpointArgs, Delivery, Dropped, Node, Now, Ports, Publisher, RuntimeError, Shutdown, Stage,
    Subscriber, Viz,
};
use candle_core::Device;

#[cfg(test)]
mod tests;

/// The service's names.
pub const SERVICE: Service = keys::VISION;
/// What `--help` says the binary does.
pub const ABOUT: &str = "VAE encoder and generator over the attended stream";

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
    code: Option<TaskCode>,
    seq: u64,
    /// The checkpoint's id, stamped in every output header (0: none, the
    /// input's is kept).
    model_id: u64,
}

impl Core {
    /// A stage around a loaded model.
    pub fn new(model: AsorModel) -> Core {
        Core {
            model,
            code: None,
            seq: 0,
            model_id: 0,
        }
    }

    /// The stage of checkpoint `id` ([`asor_runtime::model_id_of`]): its
    /// outputs carry the id, and inputs of another checkpoint are dropped.
    pub fn with_model(mut self, id: u64) -> Core {
        self.model_id = id;
        self
    }

    /// The model's input side.
    pub fn size(&self) -> u32 {
        self.model.config().size as u32
    }

    /// A new episode's task.
    pub fn start(&mut self, task: TaskSpec) -> Result<(), Dropped> {
        let code = TaskCode::new(task, self.model.device());
        self.code = Some(code.map_err(|e| Dropped::Model(e.to_string()))?);
        Ok(())
    }

    /// One attention message of the current episode → latent and reconstruction.
    pub fn on_attention(&mut self, a: &Attention) -> Result<Output, Dropped> {
        let code = self.code.as_ref().ok_or(Dropped::NoTask)?;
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
        let mut header = Header::derived(&a.header, SERVICE.name, self.seq);
        if self.model_id != 0 {
            header.model = self.model_id;
        }
        self.seq += 1;
        Ok(Output {
            latent: Latent {
                header: header.clone(),
                z: v.mean.clone(),
                mean: v.mean,
                logstd: v.log_std,
                input_error: v.input_error,
            },
            reconstruction: Reconstruction {
                header,
                image: Tensor::from_f32(&[3, s, s], &v.reconstruction),
            },
        })
    }
}

/// The stage's ports: attention in, latents and reconstructions out.
pub struct Bus {
    inputs: Subscriber<Attention>,
    latents: Publisher<Latent>,
    recons: Publisher<Reconstruction>,
}

impl Ports for Bus {
    type Input = Attention;
    type Output = Output;

    fn episode(a: &Attention) -> Option<u64> {
        Some(a.header.episode_id)
    }

    fn header(a: &Attention) -> Option<&asor_proto::Header> {
        Some(&a.header)
    }

    async fn recv(&mut self) -> Result<Attention, RuntimeError> {
        self.inputs.recv().await
    }

    async fn send(&mut self, o: &Output) -> Result<(), RuntimeError> {
        self.latents.put(&o.latent).await?;
        self.recons.put(&o.reconstruction).await
    }
}

impl Stage for Core {
    const SERVICE: Service = SERVICE;
    type Ports = Bus;

    fn model(&self) -> u64 {
        self.model_id
    }

    async fn ports(&mut self, node: &Node) -> anyhow::Result<Bus> {
        Ok(Bus {
            inputs: node.subscriber(ATTENTION_MAP).await?,
            latents: node.publisher(VISION_LATENT, Delivery::Reliable).await?,
            recons: node
                .publisher(VISION_RECONSTRUCTION, Delivery::Latest)
                .await?,
        })
    }

    fn on_task(&mut self, _: Now, _: u64, task: TaskSpec) -> Result<Option<Output>, Dropped> {
        self.start(task).map(|()| None)
    }

    fn on_input(&mut self, _: Now, a: Attention) -> Result<Option<Output>, Dropped> {
        self.on_attention(&a).map(Some)
    }

    fn log(&self, viz: &Viz, o: &Output) {
        log(viz, o, self.size());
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
pub async fn run(args: CheckpointArgs, shutdown: Shutdown) -> anyhow::Result<()> {
    args.serve(
        |d| checkpoint::load(d, &Device::Cpu),
        |m, id| Core::new(m).with_model(id),
        shutdown,
    )
    .await
}
