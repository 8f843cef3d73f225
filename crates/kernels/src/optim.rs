//! A fused AdamW: one threaded pass per variable updates the moments and the
//! weights in place, where candle_nn's AdamW runs about a dozen tensor ops
//! (each allocating) per variable per step. Same maths, same defaults
//! handling (weight decay is whatever the caller sets; set it explicitly).

use std::sync::Mutex;

use candle_core::backprop::GradStore;
use candle_core::{CpuStorage, DType, InplaceOp2, Layout, Result, Var};
use candle_nn::{Optimizer, ParamsAdamW};
use rayon::prelude::*;

use crate::KernelError;

/// Elements per parallel chunk of the update.
const CHUNK: usize = 32 * 1024;

/// AdamW (decoupled weight decay, as `candle_nn::AdamW` and `torch.optim.AdamW`).
///
/// f32 CPU variables take the fused in-place path; any other variable is
/// handed to an inner `candle_nn::AdamW`, so the optimizer works on every device.
pub struct AdamW {
    fast: Vec<(Var, Vec<f32>, Vec<f32>)>,
    slow: candle_nn::AdamW,
    params: ParamsAdamW,
    step_t: usize,
    slow_len: usize,
}

struct Step<'a> {
    m: Mutex<&'a mut [f32]>,
    v: Mutex<&'a mut [f32]>,
    lr: f32,
    decay: f32,
    b1: f32,
    b2: f32,
    c1: f32,
    c2: f32,
    eps: f32,
}

impl InplaceOp2 for Step<'_> {
    fn name(&self) -> &'static str {
        "asor-adamw"
    }
    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<()> {
        let bad = || {
            candle_core::Error::wrap(KernelError::Shape(
                "adamw needs contiguous f32 weights and grads",
            ))
        };
        let (a1, b1) = l1.contiguous_offsets().ok_or_else(bad)?;
        let (a2, b2) = l2.contiguous_offsets().ok_or_else(bad)?;
        let theta = match s1 {
            CpuStorage::F32(d) => &mut d[a1..b1],
            _ => return Err(bad()),
        };
        let g = &s2.as_slice::<f32>()?[a2..b2];
        let mut m = self.m.lock().map_err(|_| bad())?;
        let mut v = self.v.lock().map_err(|_| bad())?;
        if g.len() != theta.len() || m.len() != theta.len() || v.len() != theta.len() {
            return Err(bad());
        }
        let s = self;
        theta
            .par_chunks_mut(CHUNK)
            .zip(g.par_chunks(CHUNK))
            .zip(m.par_chunks_mut(CHUNK).zip(v.par_chunks_mut(CHUNK)))
            .for_each(|((t, g), (m, v))| {
                crate::ops::simd(
                    #[inline(always)]
                    || {
                        for i in 0..t.len() {
                            let gi = g[i];
                            let mi = s.b1 * m[i] + (1.0 - s.b1) * gi;
                            let vi = s.b2 * v[i] + (1.0 - s.b2) * gi * gi;
                            m[i] = mi;
                            v[i] = vi;
                            let upd = (mi / s.c1) / ((vi / s.c2).sqrt() + s.eps);
                            t[i] = t[i] * s.decay - s.lr * upd;
                        }
                    },
                )
            });
        Ok(())
    }
}

impl Optimizer for AdamW {
    type Config = ParamsAdamW;

    fn new(vars: Vec<Var>, params: ParamsAdamW) -> Result<Self> {
        let (fast, slow): (Vec<Var>, Vec<Var>) = vars
            .into_iter()
            .partition(|v| crate::enabled() && v.device().is_cpu() && v.dtype() == DType::F32);
        let fast = fast
            .into_iter()
            .map(|v| {
                let n = v.elem_count();
                (v, vec![0f32; n], vec![0f32; n])
            })
            .collect();
        let slow_len = slow.len();
        Ok(Self {
            fast,
            slow_len,
            slow: candle_nn::AdamW::new(slow, params.clone())?,
            params,
            step_t: 0,
        })
    }

    fn step(&mut self, grads: &GradStore) -> Result<()> {
        crate::cpu::profile::time(8, || self.step_inner(grads))
    }

    fn learning_rate(&self) -> f64 {
        self.params.lr
    }

    fn set_learning_rate(&mut self, lr: f64) {
        self.params.lr = lr;
        self.slow.set_learning_rate(lr);
    }
}

impl AdamW {
    fn step_inner(&mut self, grads: &GradStore) -> Result<()> {
        self.step_t += 1;
        let p = &self.params;
        let t = self.step_t as i32;
        for (var, m, v) in &mut self.fast {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let g = g.contiguous()?;
            let op = Step {
                m: Mutex::new(m.as_mut_slice()),
                v: Mutex::new(v.as_mut_slice()),
                lr: p.lr as f32,
                decay: (1.0 - p.lr * p.weight_decay) as f32,
                b1: p.beta1 as f32,
                b2: p.beta2 as f32,
                c1: (1.0 - p.beta1.powi(t)) as f32,
                c2: (1.0 - p.beta2.powi(t)) as f32,
                eps: p.eps as f32,
            };
            var.as_tensor().inplace_op2(&g, &op)?;
        }
        self.slow.step(grads)
    }
}

/// The optimiser's resumable state: the step count and, per fast
/// variable in construction order, the first and second moments.
#[derive(Debug, Clone, PartialEq)]
pub struct AdamWState {
    /// Steps taken.
    pub step: usize,
    /// `(m, v)` per variable, in the order the variables were given.
    pub moments: Vec<(Vec<f32>, Vec<f32>)>,
}

impl AdamW {
    /// The state needed to continue exactly where this optimiser is.
    /// Variables on other devices (the candle fallback) are not covered:
    /// that is an error.
    pub fn export_state(&self) -> Result<AdamWState> {
        if self.slow_len > 0 {
            return Err(candle_core::Error::wrap(KernelError::Internal(
                "optimizer state export covers CPU f32 variables only",
            )));
        }
        Ok(AdamWState {
            step: self.step_t,
            moments: self
                .fast
                .iter()
                .map(|(_, m, v)| (m.clone(), v.clone()))
                .collect(),
        })
    }

    /// Restores a state exported from an optimiser over the same variables
    /// (same order and sizes).
    pub fn import_state(&mut self, state: AdamWState) -> Result<()> {
        if state.moments.len() != self.fast.len()
            || state
                .moments
                .iter()
                .zip(&self.fast)
                .any(|((m, v), (_, m0, _))| m.len() != m0.len() || v.len() != m0.len())
        {
            return Err(candle_core::Error::wrap(KernelError::Shape(
                "optimizer state does not match the variables",
            )));
        }
        self.step_t = state.step;
        for ((m, v), (_, m0, v0)) in state.moments.into_iter().zip(&mut self.fast) {
            *m0 = m;
            *v0 = v;
        }
        Ok(())
    }
}
