//! The attention service: frame and task → attention map and masked frame.
//!
//! With explicit attention (ASOR-EA, TFA) the checkpoint's attention network
//! runs; for the other methods the stage passes the frame through with a
//! 1 × 1 map of ones, so the vision stage always reads [`ATTENTION_MAP`].
//!
//! [`Core`] is the pure part (no bus, no clock); its [`Stage`] declaration
//! is the rest, which [`asor_runtime::serve`] runs.

use asor_augment::{Preprocess, chw_to_rgb};
use asor_model::{AsorModel, TaskCode, checkpoint};
use asor_proto::keys::{self, ATTENTION_MAP, AUGMENTOR_FRAME, Service};
use asor_proto::{Attention, Frame, Header, TaskSpec, Tensor};
use asor_runtime::{CheckpointArgs, Delivery, Dropped, Node, Now, Pipe, Shutdown, Stage, Viz};
use candle_core::Device;
use image::RgbImage;

#[cfg(test)]
mod tests;

/// The stage's state: the model, the preprocessing and the current task.
pub struct Core {
    model: AsorModel,
    pre: Preprocess,
    code: Option<TaskCode>,
    seq: u64,
    /// The frame of the last attention message.
    shown: Option<Frame>,
    /// The checkpoint's id, stamped in every output header (0: none, the
    /// input's is kept).
    model_id: u64,
}

impl Core {
    /// A stage around a loaded model.
    pub fn new(model: AsorModel) -> Core {
        let size = model.config().size as u32;
        Core {
            model,
            pre: Preprocess { size },
            code: None,
            seq: 0,
            shown: None,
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
        self.pre.size
    }

    /// A new episode's task.
    pub fn start(&mut self, task: TaskSpec) -> Result<(), Dropped> {
        let code = TaskCode::new(task, self.model.device());
        self.code = Some(code.map_err(|e| Dropped::Model(e.to_string()))?);
        Ok(())
    }

    /// One frame of the current episode → its attention message (header
    /// derived from the frame's, so frame id, episode and capture time
    /// travel on).
    pub fn on_frame(&mut self, f: &Frame) -> Result<Attention, Dropped> {
        let code = self.code.as_ref().ok_or(Dropped::NoTask)?;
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
        let mut header = Header::derived(&f.header, SERVICE.name, self.seq);
        if self.model_id != 0 {
            header.model = self.model_id;
        }
        self.seq += 1;
        Ok(Attention {
            header,
            map: Tensor::from_f32(&[side, side], &map),
            masked: Tensor::from_f32(&[3, s, s], &masked),
        })
    }
}

/// The service's names.
pub const SERVICE: Service = keys::ATTENTION;
/// What `--help` says the binary does.
pub const ABOUT: &str = "Task-conditioned attention over the camera stream";

impl Stage for Core {
    const SERVICE: Service = SERVICE;
    type Ports = Pipe<Frame, Attention>;

    fn model(&self) -> u64 {
        self.model_id
    }

    async fn ports(&mut self, node: &Node) -> anyhow::Result<Self::Ports> {
        Ok(Pipe::latest(node, AUGMENTOR_FRAME, ATTENTION_MAP, Delivery::Reliable).await?)
    }

    fn on_task(&mut self, _: Now, _: u64, task: TaskSpec) -> Result<Option<Attention>, Dropped> {
        self.start(task).map(|()| None)
    }

    fn on_input(&mut self, _: Now, frame: Frame) -> Result<Option<Attention>, Dropped> {
        let a = self.on_frame(&frame)?;
        // Kept for the overlay, which is drawn at the frame's resolution.
        self.shown = Some(frame);
        Ok(Some(a))
    }

    fn log(&self, viz: &Viz, a: &Attention) {
        if let Some(f) = &self.shown {
            log(viz, f, a, self.size());
        }
    }

    fn log_task(&self, viz: &Viz, h: &Header, episode: u64, task: TaskSpec) {
        viz.text(h, "task", &format!("**{task}** (episode {episode})"));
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
pub async fn run(args: CheckpointArgs, shutdown: Shutdown) -> anyhow::Result<()> {
    args.serve(
        |d| checkpoint::load(d, &Device::Cpu),
        |m, id| Core::new(m).with_model(id),
        shutdown,
    )
    .await
}
