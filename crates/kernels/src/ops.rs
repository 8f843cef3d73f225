//! Fused element-wise and normalisation ops that show up hot in ASOR's
//! training step: leaky ReLU and training-mode batch normalisation.
//!
//! Stock candle builds leaky ReLU from five tensor ops and batch norm from a
//! dozen, each a single-threaded pass over memory with its own backward; these
//! fused versions make one (threaded) pass forward and one backward.

use candle_core::{CpuStorage, CustomOp1, CustomOp3, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use crate::KernelError;

/// Elements per parallel chunk for element-wise maps: large enough to amortise
/// rayon's scheduling, small enough to split a 64 KiB tensor over two cores.
const CHUNK: usize = 16 * 1024;

fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
    let data = s.as_slice::<f32>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => Err(candle_core::Error::wrap(KernelError::Shape(
            "asor-kernels ops need contiguous inputs",
        ))),
    }
}

fn fast(t: &Tensor) -> bool {
    crate::enabled() && t.device().is_cpu() && t.dtype() == DType::F32
}

struct LeakyRelu(f32);

impl CustomOp1 for LeakyRelu {
    fn name(&self) -> &'static str {
        "asor-leaky-relu"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l)?;
        let a = self.0;
        let mut y = vec![0f32; x.len()];
        crate::cpu::profile::time(5, || {
            y.par_chunks_mut(CHUNK)
                .zip(x.par_chunks(CHUNK))
                .for_each(|(y, x)| {
                    for (y, &x) in y.iter_mut().zip(x) {
                        *y = if x > 0.0 { x } else { a * x };
                    }
                })
        });
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }
    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let g = grad.contiguous()?;
        Ok(Some(x.apply_op2_no_bwd(&g, &LeakyReluBwd(self.0))?))
    }
}

struct LeakyReluBwd(f32);

impl candle_core::CustomOp2 for LeakyReluBwd {
    fn name(&self) -> &'static str {
        "asor-leaky-relu-bwd"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1)?;
        let g = f32_slice(s2, l2)?;
        if x.len() != g.len() {
            return Err(candle_core::Error::wrap(KernelError::Shape(
                "leaky relu grad",
            )));
        }
        let a = self.0;
        let mut d = vec![0f32; x.len()];
        d.par_chunks_mut(CHUNK)
            .zip(x.par_chunks(CHUNK).zip(g.par_chunks(CHUNK)))
            .for_each(|(d, (x, g))| {
                for ((d, &x), &g) in d.iter_mut().zip(x).zip(g) {
                    *d = if x > 0.0 { g } else { a * g };
                }
            });
        Ok((CpuStorage::F32(d), l1.shape().clone()))
    }
}

/// Leaky ReLU, `x > 0 ? x : slope · x` (ASOR uses slope 0.2), with autograd.
/// Fused on the CPU for f32, candle ops elsewhere.
pub fn leaky_relu(x: &Tensor, slope: f64) -> Result<Tensor> {
    if fast(x) {
        return x.contiguous()?.apply_op1(LeakyRelu(slope as f32));
    }
    candle_nn::ops::leaky_relu(x, slope)
}

/// Splits a `[n, c, ...]` shape into `(n, c, p)`.
fn ncp(dims: &[usize]) -> std::result::Result<(usize, usize, usize), KernelError> {
    match dims {
        [n, c, rest @ ..] => Ok((*n, *c, rest.iter().product())),
        _ => Err(KernelError::Shape("batch norm needs at least [n, c]")),
    }
}

/// Per-channel mean and 1/sqrt(var + eps) over `(n, p)`, in f64.
fn channel_stats(n: usize, c: usize, p: usize, x: &[f32], eps: f64) -> (Vec<f32>, Vec<f32>) {
    let m = (n * p) as f64;
    let stats: Vec<(f32, f32)> = (0..c)
        .into_par_iter()
        .map(|ci| {
            let (mut s, mut s2) = (0f64, 0f64);
            for b in 0..n {
                for &v in &x[(b * c + ci) * p..(b * c + ci + 1) * p] {
                    let v = v as f64;
                    s += v;
                    s2 += v * v;
                }
            }
            let mean = s / m;
            let var = (s2 / m - mean * mean).max(0.0);
            (mean as f32, (1.0 / (var + eps).sqrt()) as f32)
        })
        .collect();
    stats.into_iter().unzip()
}

struct BatchNorm {
    eps: f64,
}

impl CustomOp3 for BatchNorm {
    fn name(&self) -> &'static str {
        "asor-batch-norm"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (n, c, p) = ncp(l1.dims()).map_err(candle_core::Error::wrap)?;
        let x = f32_slice(s1, l1)?;
        let gamma = f32_slice(s2, l2)?;
        let beta = f32_slice(s3, l3)?;
        if gamma.len() != c || beta.len() != c {
            return Err(candle_core::Error::wrap(KernelError::Shape(
                "batch norm gamma/beta length",
            )));
        }
        let (mean, rstd) = channel_stats(n, c, p, x, self.eps);
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(p)
            .zip(x.par_chunks(p))
            .enumerate()
            .for_each(|(i, (y, x))| {
                let ci = i % c;
                let scale = rstd[ci] * gamma[ci];
                let shift = beta[ci] - mean[ci] * scale;
                for (y, &x) in y.iter_mut().zip(x) {
                    *y = x * scale + shift;
                }
            });
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }
    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        _beta: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (_, c, _) = ncp(x.dims()).map_err(candle_core::Error::wrap)?;
        let g = grad.contiguous()?;
        // One op returns [dx (flattened), dgamma, dbeta] so the reductions are
        // shared; the pieces are views of it.
        let all = x.apply_op3_no_bwd(gamma, &g, &BatchNormBwd { eps: self.eps })?;
        let len = x.elem_count();
        let dx = all.narrow(0, 0, len)?.reshape(x.shape())?;
        let dgamma = all.narrow(0, len, c)?;
        let dbeta = all.narrow(0, len + c, c)?;
        Ok((Some(dx), Some(dgamma), Some(dbeta)))
    }
}

struct BatchNormBwd {
    eps: f64,
}

impl CustomOp3 for BatchNormBwd {
    fn name(&self) -> &'static str {
        "asor-batch-norm-bwd"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (n, c, p) = ncp(l1.dims()).map_err(candle_core::Error::wrap)?;
        let x = f32_slice(s1, l1)?;
        let gamma = f32_slice(s2, l2)?;
        let dy = f32_slice(s3, l3)?;
        if dy.len() != x.len() || gamma.len() != c {
            return Err(candle_core::Error::wrap(KernelError::Shape(
                "batch norm grad",
            )));
        }
        let (mean, rstd) = channel_stats(n, c, p, x, self.eps);
        // Σ dy and Σ dy·x̂ per channel.
        let sums: Vec<(f64, f64)> = (0..c)
            .into_par_iter()
            .map(|ci| {
                let (mut sd, mut sdx) = (0f64, 0f64);
                for b in 0..n {
                    let r = (b * c + ci) * p..(b * c + ci + 1) * p;
                    for (&d, &v) in dy[r.clone()].iter().zip(&x[r]) {
                        sd += d as f64;
                        sdx += d as f64 * ((v - mean[ci]) * rstd[ci]) as f64;
                    }
                }
                (sd, sdx)
            })
            .collect();
        let m = (n * p) as f32;
        let len = x.len();
        let mut out = vec![0f32; len + 2 * c];
        let (dx, tail) = out.split_at_mut(len);
        dx.par_chunks_mut(p)
            .zip(x.par_chunks(p).zip(dy.par_chunks(p)))
            .enumerate()
            .for_each(|(i, (dx, (x, dy)))| {
                let ci = i % c;
                let k = gamma[ci] * rstd[ci];
                let mdy = sums[ci].0 as f32 / m;
                let mdyx = sums[ci].1 as f32 / m;
                for ((dx, &x), &dy) in dx.iter_mut().zip(x).zip(dy) {
                    let xh = (x - mean[ci]) * rstd[ci];
                    *dx = k * (dy - mdy - xh * mdyx);
                }
            });
        for ci in 0..c {
            tail[ci] = sums[ci].1 as f32;
            tail[c + ci] = sums[ci].0 as f32;
        }
        Ok((CpuStorage::F32(out), Shape::from(len + 2 * c)))
    }
}

/// Training-mode batch normalisation over every axis but 1: `x` is `[n, c, ...]`,
/// `gamma`/`beta` are `[c]`; statistics are the biased batch statistics (as in
/// Chainer and PyTorch's training mode). Running averages are the caller's
/// business. Fused on the CPU for f32, candle ops elsewhere.
pub fn batch_norm(x: &Tensor, gamma: &Tensor, beta: &Tensor, eps: f64) -> Result<Tensor> {
    if fast(x) && fast(gamma) && fast(beta) {
        return x.contiguous()?.apply_op3(
            &gamma.contiguous()?,
            &beta.contiguous()?,
            BatchNorm { eps },
        );
    }
    let dims = x.dims().to_vec();
    let (n, c, p) = ncp(&dims).map_err(candle_core::Error::wrap)?;
    let x3 = x.reshape((n, c, p))?;
    let mean = x3.mean_keepdim(2)?.mean_keepdim(0)?;
    let xc = x3.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(2)?.mean_keepdim(0)?;
    let xh = xc.broadcast_div(&(var + eps)?.sqrt()?)?;
    let y = xh
        .broadcast_mul(&gamma.reshape((1, c, 1))?)?
        .broadcast_add(&beta.reshape((1, c, 1))?)?;
    y.reshape(dims)
}
