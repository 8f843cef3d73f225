//! `asor calibrate`: a checkpoint's confidence calibration. The policy runs
//! step by step (as the services do, [`asor_model::Runner`]) over the frames
//! of held-out clean expert demonstrations; the 99th percentiles of the
//! motor mixture's spread and of the generator's input error become
//! `confidence.json` beside the weights, which the motor service and
//! `asor eval --confidence-gate` read.

use std::path::Path;

use anyhow::{Context, Result};
use asor_augment::Preprocess;
use asor_model::{Calibration, Runner, checkpoint};
use asor_proto::TaskSpec;
use asor_world::expert::{Expert, run_episode};
use asor_world::{Clutter, Rng, SceneSpec, Sim, SimConfig};
use candle_core::Device;

use crate::frames;

/// The held-out seed of the calibration scenes (never a training seed).
pub const SEED: u64 = 9001;

/// Calibrates the checkpoint in `ck` on `demos_per_task` held-out clean
/// demonstrations of every paper task (scenes from `seed`) and writes
/// `confidence.json` there.
pub fn calibrate(ck: &Path, seed: u64, demos_per_task: usize) -> Result<Calibration> {
    let model =
        checkpoint::load(ck, &Device::Cpu).with_context(|| format!("loading {}", ck.display()))?;
    let cfg = model.config().clone();
    let pre = Preprocess {
        size: cfg.size as u32,
    };
    let step = cfg.step_size.max(1);
    let mut runner = Runner::new(model);
    let (mut spreads, mut errors, mut episodes) = (Vec::new(), Vec::new(), 0);
    for (ti, task) in TaskSpec::PAPER.iter().enumerate() {
        for d in 0..demos_per_task {
            let s = Rng::derive(seed ^ 0x6361_6c69, (ti * 1000 + d) as u64).next_u64();
            let Ok(spec) = SceneSpec::for_task(*task, Clutter::NONE, s) else {
                continue;
            };
            let mut sim = Sim::new(&spec, SimConfig::default());
            let mut expert = Expert::new(*task, s);
            let mut images = Vec::new();
            let mut k = 0usize;
            run_episode(&mut sim, &mut expert, |sim, _| {
                if k.is_multiple_of(step) {
                    images.push(frames::rgb(&sim.render(cfg.size as u32)));
                }
                k += 1;
            });
            runner.reset(*task)?;
            for img in &images {
                let out = runner.step(&pre.chw(img, (0, 0)))?;
                spreads.push(out.confidence.spread);
                errors.push(out.confidence.input_error);
            }
            episodes += 1;
        }
    }
    let c = Calibration::from_samples(&spreads, &errors, episodes, seed)?;
    c.save(ck)?;
    Ok(c)
}
