//! Fused element-wise and normalisation ops that show up hot in ASOR's
//! training step: leaky ReLU and training-mode batch normalisation.
//!
//! Stock candle builds leaky ReLU from five tensor ops and batch norm from a
//! dozen, each a single-threaded pass over memory with its own backward; these
//! fused versions make one (threaded) pass forward and one backward.

use candle_core::{CpuStorage, CustomOp1, CustomOp3, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use crate::KernelError;

/// Runs `f` compiled for the best vector ISA the CPU has (the crate itself
/// targets baseline x86-64, i.e. SSE2).
///
/// `f` must be an `#[inline(always)]` closure: it is then inlined into
/// pulp's `#[target_feature]` entry points. It is called through `FnMut`
/// on purpose: handing a closure to pulp as `FnOnce` routes the call through
/// rustc's `FnOnce::call_once` shim, which is *not* always-inline, has one
/// call site per ISA and so stayed an out-of-line, SSE2-only function (im2col,
/// col2im and the batch-norm loops all ran as scalar SSE code).
#[inline(always)]
pub(crate) fn simd<R>(f: impl FnMut() -> R) -> R {
    pulp::Arch::new().dispatch(ViaFnMut(f))
}

/// See [`simd`].
struct ViaFnMut<F>(F);

impl<R, F: FnMut() -> R> pulp::WithSimd for ViaFnMut<F> {
    type Output = R;
    #[inline(always)]
    fn with_simd<S: pulp::Simd>(mut self, _simd: S) -> R {
        (self.0)()
    }
}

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
                    simd(
                        #[inline(always)]
                        || {
                            for (y, &x) in y.iter_mut().zip(x) {
                                *y = if x > 0.0 { x } else { a * x };
                            }
                        },
                    )
                })
        });
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }
    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let g = grad.contiguous()?;
        Ok(Some(x.apply_op2_no_bwd(&g, &LeakyReluBwd(self.0))?))
    }
}

/// `grad ⊙ (x > 0 ? 1 : slope)`; arguments (x or the activation's output, grad).
pub(crate) struct LeakyReluBwd(pub(crate) f32);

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
                simd(
                    #[inline(always)]
                    || {
                        for ((d, &x), &g) in d.iter_mut().zip(x).zip(g) {
                            *d = if x > 0.0 { g } else { a * g };
                        }
                    },
                )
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

/// Σ f(a[i], b[i]) with 16 independent f32 lanes per 1024-element block
/// (so it vectorises; a single f64 chain was latency-bound and showed up in
/// profiles) and f64 across blocks (so long sums keep their precision).
#[inline(always)]
fn lane_sum(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32) -> f64 {
    let mut total = 0f64;
    for (ab, bb) in a.chunks(1024).zip(b.chunks(1024)) {
        let mut acc = [0f32; 16];
        let (ca, cb) = (ab.chunks_exact(16), bb.chunks_exact(16));
        let (ra, rb) = (ca.remainder(), cb.remainder());
        for (x, y) in ca.zip(cb) {
            for j in 0..16 {
                acc[j] += f(x[j], y[j]);
            }
        }
        let tail: f32 = ra.iter().zip(rb).map(|(&x, &y)| f(x, y)).sum();
        total += acc.iter().map(|&v| v as f64).sum::<f64>() + tail as f64;
    }
    total
}

/// Per-channel mean and 1/sqrt(var + eps) over `(n, p)`; two passes (mean,
/// then squared deviations) so the variance does not cancel.
fn channel_stats(n: usize, c: usize, p: usize, x: &[f32], eps: f64) -> (Vec<f32>, Vec<f32>) {
    let m = (n * p) as f64;
    let stats: Vec<(f32, f32)> = (0..c)
        .into_par_iter()
        .map(|ci| {
            let plane = |b: usize| &x[(b * c + ci) * p..(b * c + ci + 1) * p];
            let s: f64 = simd(
                #[inline(always)]
                || (0..n).map(|b| lane_sum(plane(b), plane(b), |v, _| v)).sum(),
            );
            let mean = (s / m) as f32;
            let s2: f64 = simd(
                #[inline(always)]
                || {
                    (0..n)
                        .map(|b| lane_sum(plane(b), plane(b), |v, _| (v - mean) * (v - mean)))
                        .sum()
                },
            );
            let var = s2 / m;
            (mean, (1.0 / (var + eps).sqrt()) as f32)
        })
        .collect();
    stats.into_iter().unzip()
}

struct BatchNorm {
    eps: f64,
    /// Slope of a fused leaky ReLU after the normalisation (0 = ReLU).
    act: Option<f32>,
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
        let act = self.act;
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(p)
            .zip(x.par_chunks(p))
            .enumerate()
            .for_each(|(i, (y, x))| {
                let ci = i % c;
                let scale = rstd[ci] * gamma[ci];
                let shift = beta[ci] - mean[ci] * scale;
                simd(
                    #[inline(always)]
                    || {
                        for (y, &x) in y.iter_mut().zip(x) {
                            *y = x * scale + shift;
                        }
                    },
                );
                if let Some(a) = act {
                    crate::cpu::leaky_relu_inplace(y, a);
                }
            });
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }
    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        _beta: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (_, c, _) = ncp(x.dims()).map_err(candle_core::Error::wrap)?;
        let g = grad.contiguous()?;
        // Through the fused activation first: the output's sign is the
        // pre-activation's for slope ≥ 0.
        let g = match self.act {
            Some(a) => res.apply_op2_no_bwd(&g, &LeakyReluBwd(a))?,
            None => g,
        };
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
                let (mu, rs) = (mean[ci], rstd[ci]);
                let (sd, sdx) = simd(
                    #[inline(always)]
                    || {
                        let (mut sd, mut sdx) = (0f64, 0f64);
                        for b in 0..n {
                            let r = (b * c + ci) * p..(b * c + ci + 1) * p;
                            sd += lane_sum(&dy[r.clone()], &dy[r.clone()], |d, _| d);
                            sdx += lane_sum(&dy[r.clone()], &x[r], |d, v| d * (v - mu));
                        }
                        (sd, sdx)
                    },
                );
                (sd, sdx * rs as f64)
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
                simd(
                    #[inline(always)]
                    || {
                        for ((dx, &x), &dy) in dx.iter_mut().zip(x).zip(dy) {
                            let xh = (x - mean[ci]) * rstd[ci];
                            *dx = k * (dy - mdy - xh * mdyx);
                        }
                    },
                )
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
    batch_norm_act(x, gamma, beta, eps, None)
}

/// [`batch_norm`] followed by a leaky ReLU of slope `act` (0 = ReLU), fused
/// into one op (ASOR's conv → BN → leaky ReLU and deconv → BN → ReLU blocks).
pub fn batch_norm_act(
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    eps: f64,
    act: Option<f64>,
) -> Result<Tensor> {
    if fast(x) && fast(gamma) && fast(beta) {
        let op = BatchNorm {
            eps,
            act: act.map(|a| a as f32),
        };
        return x
            .contiguous()?
            .apply_op3(&gamma.contiguous()?, &beta.contiguous()?, op);
    }
    let y = batch_norm_candle(x, gamma, beta, eps)?;
    match act {
        Some(a) => candle_nn::ops::leaky_relu(&y, a),
        None => Ok(y),
    }
}

/// Batch norm from candle ops (the non-CPU path).
fn batch_norm_candle(x: &Tensor, gamma: &Tensor, beta: &Tensor, eps: f64) -> Result<Tensor> {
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
