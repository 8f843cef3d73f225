//! The real training step: `asor-model`'s networks as `asor train` builds
//! them (`checkpoint::trainable`, one `VarMap`), a batch of fixed content in
//! the trainer's layout (`TrainBatch`), the model's losses, the trainer's
//! gradient split (`Losses::net_grads`, the discriminator apart) and AdamW.
//! Nothing here defines a network.

use asor_model::{
    AsorModel, LossOptions, MaskGrad, Method, ModelConfig, TrainBatch, checkpoint, class_labels,
    negative_tasks, streams_for, task_tensors,
};
use asor_proto::TaskSpec;
use candle_core::{Device, Result, Var};
use candle_nn::VarMap;

use crate::fixtures::filled;

/// One method's networks and a batch for them.
pub struct RealStep {
    /// The model's configuration.
    pub cfg: ModelConfig,
    varmap: VarMap,
    model: AsorModel,
    batch: TrainBatch,
    seqs: usize,
}

/// Wraps a model error for candle's `Result`.
fn wrap(e: asor_model::ModelError) -> candle_core::Error {
    candle_core::Error::wrap(e)
}

impl RealStep {
    /// `method` at the `cpu` preset with the given width and latent size,
    /// `seqs` sequences a stream (as `asor train --seqs`).
    pub fn new(method: Method, width: usize, dz: usize, seqs: usize) -> Result<RealStep> {
        let dev = Device::Cpu;
        let mut cfg = ModelConfig::cpu(method);
        cfg.width = width;
        cfg.dz = dz;
        let (varmap, model) = checkpoint::trainable(&cfg, None, &dev).map_err(wrap)?;
        let batch = batch(&cfg, seqs, &dev)?;
        Ok(RealStep {
            cfg,
            varmap,
            model,
            batch,
            seqs,
        })
    }

    /// The trainable variables, sorted by name: (everything but D, D), as
    /// the trainer splits them.
    pub fn vars(&self) -> (Vec<(String, Var)>, Vec<Var>) {
        checkpoint::split_vars(&self.varmap)
    }

    /// Trainable parameters: (everything but D, D).
    pub fn params(&self) -> (usize, usize) {
        let (net, dis) = self.vars();
        (
            net.iter().map(|(_, v)| v.elem_count()).sum(),
            dis.iter().map(|v| v.elem_count()).sum(),
        )
    }

    /// The losses of one step: the shipped ASOR-EA recipe's gradient
    /// (straight-through mask, masked-frame term cut from the attention),
    /// every term at full weight; `split`: the cut's split backward
    /// ([`LossOptions::cut_split`], as `asor train` runs it since
    /// 2026-12-22), else the cut term through every network.
    pub fn losses(&self, split: bool) -> Result<asor_model::Losses> {
        let opts = LossOptions {
            mask_grad: MaskGrad::StraightThrough,
            cut_rec_att: true,
            cut_split: split,
            ..LossOptions::default()
        };
        self.model.losses(&self.batch, &opts)
    }

    /// Shape description for the benchmark output.
    pub fn describe(&self) -> String {
        let c = &self.cfg;
        let streams = streams_for(c).len();
        let (net, dis) = self.params();
        format!(
            "{} training step of asor-model (asor train's networks, losses and gradient split): \
             {streams} stream(s) x {} images ({} seqs x {} frames) of 3x{s}x{s}; width {}, d_z {}, \
             LSTM {} x {} mixtures; {:.2} M parameters + D {:.2} M",
            c.method,
            self.seqs * c.seq_len,
            self.seqs,
            c.seq_len,
            c.width,
            c.dz,
            c.hidden,
            c.mixtures,
            net as f64 / 1e6,
            dis as f64 / 1e6,
            s = c.size,
        )
    }
}

/// A batch in the trainer's layout, of fixed content: frames spread over
/// [-1, 1), the paper's tasks in turn, commands in [0, 1).
fn batch(cfg: &ModelConfig, seqs: usize, dev: &Device) -> Result<TrainBatch> {
    let n = seqs * cfg.seq_len;
    let s = cfg.size;
    let tasks: Vec<TaskSpec> = (0..n)
        .map(|i| TaskSpec::PAPER[(i / cfg.seq_len) % TaskSpec::PAPER.len()])
        .collect();
    let (task13, task17) = task_tensors(&tasks, dev).map_err(wrap)?;
    let (shape, colour) = class_labels(&tasks, dev).map_err(wrap)?;
    let (negative13, _) = task_tensors(&negative_tasks(&tasks), dev).map_err(wrap)?;
    let streams = streams_for(cfg);
    let images = streams
        .iter()
        .enumerate()
        .map(|(k, st)| Ok((*st, filled(-1.0 + 0.01 * k as f64, 1.0, (n, 3, s, s), dev)?)))
        .collect::<Result<Vec<_>>>()?;
    Ok(TrainBatch {
        images,
        task13,
        negative13,
        clutter_negatives: Vec::new(),
        task17,
        shape,
        colour,
        joints: filled(0.0, 1.0, (seqs, cfg.seq_len, 7), dev)?,
        noise: filled(-1.0, 1.0, (streams.len() * n, cfg.dz), dev)?,
        prior_z: filled(-1.0, 1.0, (n, cfg.dz), dev)?,
        rc_twins: None,
    })
}

/// `Method::AsorEa` or `Method::NoAttention` by the benchmark's row name
/// (`ea-unsplit`: ASOR-EA without the cut's split backward).
pub fn method(name: &str) -> Option<Method> {
    match name {
        "ea" | "ea-unsplit" => Some(Method::AsorEa),
        "na" => Some(Method::NoAttention),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The benchmark's step is a real training step: finite losses, and
    /// every trainable variable of the model's networks in one of the two
    /// optimisers' lists.
    #[test]
    fn the_real_step_trains_the_models_own_networks() {
        for name in ["ea", "na"] {
            let step = RealStep::new(method(name).unwrap(), 4, 8, 1).unwrap();
            let l = step.losses(true).unwrap();
            let v: f32 = l.net.to_scalar().unwrap();
            assert!(v.is_finite(), "{name}: loss {v}");
            let (net, dis) = step.vars();
            let grads = l.net_grads(&net).unwrap();
            assert!(net.iter().all(|(_, v)| grads.get(v.as_tensor()).is_some()));
            assert!(!dis.is_empty());
            let all = step.varmap.all_vars().len();
            let stats = step
                .varmap
                .data()
                .lock()
                .unwrap()
                .keys()
                .filter(|k| k.contains("running_"))
                .count();
            assert_eq!(net.len() + dis.len() + stats, all);
        }
    }
}
