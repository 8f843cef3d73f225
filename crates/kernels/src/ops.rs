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
        let mut y = crate::cpu::zeroed(x.len(), 0);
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
        let a = self.0;
        zip_map((s1, l1), (s2, l2), "leaky relu grad", move |x, g| {
            if x > 0.0 { g } else { a * g }
        })
    }
}

/// `out[i] = f(a[i], b[i])` over two same-length contiguous f32 storages,
/// threaded, collected straight into the output (no zeroing); `what` names
/// the op in the length error.
fn zip_map(
    (s1, l1): (&CpuStorage, &Layout),
    (s2, l2): (&CpuStorage, &Layout),
    what: &'static str,
    f: impl Fn(f32, f32) -> f32 + Sync + Send,
) -> Result<(CpuStorage, Shape)> {
    let (a, b) = (f32_slice(s1, l1)?, f32_slice(s2, l2)?);
    if a.len() != b.len() {
        return Err(candle_core::Error::wrap(KernelError::Shape(what)));
    }
    let mut d = Vec::with_capacity(a.len());
    crate::cpu::profile::time(5, || {
        a.par_iter()
            .with_min_len(CHUNK / 4)
            .zip(b)
            .map(|(&x, &y)| f(x, y))
            .collect_into_vec(&mut d)
    });
    Ok((CpuStorage::F32(d), l1.shape().clone()))
}

/// `grad ⊙ (1 − y²)`, tanh's backward from its output `y`; arguments (y, grad).
pub(crate) struct TanhBwd;

impl candle_core::CustomOp2 for TanhBwd {
    fn name(&self) -> &'static str {
        "asor-tanh-bwd"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        zip_map((s1, l1), (s2, l2), "tanh grad", |y, g| g * (1.0 - y * y))
    }
}

struct Tanh;

impl CustomOp1 for Tanh {
    fn name(&self) -> &'static str {
        "asor-tanh"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l)?;
        let mut y = Vec::with_capacity(x.len());
        crate::cpu::profile::time(5, || {
            x.par_iter()
                .with_min_len(CHUNK / 4)
                .map(|v| v.tanh())
                .collect_into_vec(&mut y)
        });
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }
    fn bwd(&self, _x: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let g = grad.contiguous()?;
        Ok(Some(res.apply_op2_no_bwd(&g, &TanhBwd)?))
    }
}

/// `tanh(x)` with autograd: threaded on the CPU for f32 (candle's runs on
/// one thread, and its backward is four tensor ops), candle's op elsewhere.
pub fn tanh(x: &Tensor) -> Result<Tensor> {
    if fast(x) {
        return x.contiguous()?.apply_op1(Tanh);
    }
    x.tanh()
}

/// Mean squared error of two same-shape tensors, a scalar.
struct Mse;

impl candle_core::CustomOp2 for Mse {
    fn name(&self) -> &'static str {
        "asor-mse"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (a, b) = (f32_slice(s1, l1)?, f32_slice(s2, l2)?);
        if a.len() != b.len() || a.is_empty() {
            return Err(candle_core::Error::wrap(KernelError::Shape("mse operands")));
        }
        // f64 partial sums: an image batch is 10^5–10^6 terms.
        let sum: f64 = a
            .par_chunks(CHUNK)
            .zip(b.par_chunks(CHUNK))
            .map(|(a, b)| {
                a.iter()
                    .zip(b)
                    .map(|(&x, &y)| {
                        let d = (x - y) as f64;
                        d * d
                    })
                    .sum::<f64>()
            })
            .sum();
        Ok((
            CpuStorage::F32(vec![(sum / a.len() as f64) as f32]),
            Shape::from(()),
        ))
    }
    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let scale = 2.0 * grad.to_dtype(DType::F32)?.to_scalar::<f32>()? / a.elem_count() as f32;
        let da = a.apply_op2_no_bwd(b, &ScaledDiff(scale))?;
        let db = if b.track_op() { Some(da.neg()?) } else { None };
        let da = if a.track_op() { Some(da) } else { None };
        Ok((da, db))
    }
}

/// `scale · (a − b)`; arguments (a, b).
struct ScaledDiff(f32);

impl candle_core::CustomOp2 for ScaledDiff {
    fn name(&self) -> &'static str {
        "asor-scaled-diff"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let k = self.0;
        zip_map((s1, l1), (s2, l2), "mse grad", move |x, y| k * (x - y))
    }
}

/// Mean squared error `mean((a − b)²)` as one fused, threaded op with its
/// own backward (candle's is five single-threaded tensor ops each way) on
/// the CPU for f32; candle's ops elsewhere.
pub fn mse(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    if fast(a) && fast(b) && a.shape() == b.shape() {
        return a.contiguous()?.apply_op2(&b.contiguous()?, Mse);
    }
    (a - b)?.sqr()?.mean_all()
}

/// `a + b` for same-shape tensors.
struct Add;

impl candle_core::CustomOp2 for Add {
    fn name(&self) -> &'static str {
        "asor-add"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        zip_map((s1, l1), (s2, l2), "add operands", |x, y| x + y)
    }
    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let keep = |t: &Tensor| t.track_op().then(|| grad.clone());
        Ok((keep(a), keep(b)))
    }
}

/// `a + b` (same shapes; residual connections), threaded on the CPU for f32
/// (candle's add runs on one thread); candle's add elsewhere.
pub fn add(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    if fast(a) && fast(b) && a.shape() == b.shape() {
        return a.contiguous()?.apply_op2(&b.contiguous()?, Add);
    }
    a + b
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
    if p == 1 {
        // A batch-normed linear, `[n, c]`: reduce down the columns (a task
        // per channel would sum n single elements each).
        let mut s = vec![0f64; c];
        for row in x.chunks_exact(c.max(1)) {
            for (a, &v) in s.iter_mut().zip(row) {
                *a += v as f64;
            }
        }
        let mean: Vec<f32> = s.iter().map(|&v| (v / m) as f32).collect();
        let mut s2 = vec![0f64; c];
        for row in x.chunks_exact(c.max(1)) {
            for ((a, &v), &mu) in s2.iter_mut().zip(row).zip(&mean) {
                let d = (v - mu) as f64;
                *a += d * d;
            }
        }
        let rstd = s2
            .iter()
            .map(|&v| (1.0 / (v / m + eps).sqrt()) as f32)
            .collect();
        return (mean, rstd);
    }
    let stats: Vec<(f32, f32)> = (0..c)
        .into_par_iter()
        .map(|ci| {
            let plane = |b: usize| &x[(b * c + ci) * p..(b * c + ci + 1) * p];
            let s: f64 = simd(
                #[inline(always)]
                || {
                    (0..n)
                        .map(|b| {
                            lane_sum(
                                plane(b),
                                plane(b),
                                #[inline(always)]
                                |v, _| v,
                            )
                        })
                        .sum()
                },
            );
            let mean = (s / m) as f32;
            let s2: f64 = simd(
                #[inline(always)]
                || {
                    (0..n)
                        .map(|b| {
                            lane_sum(
                                plane(b),
                                plane(b),
                                #[inline(always)]
                                |v, _| (v - mean) * (v - mean),
                            )
                        })
                        .sum()
                },
            );
            let var = s2 / m;
            (mean, (1.0 / (var + eps).sqrt()) as f32)
        })
        .collect();
    stats.into_iter().unzip()
}

/// Per-channel affine map of a batch norm: `y = x · scale + shift`, with the
/// statistics it came from.
#[derive(Clone)]
struct BnStats {
    mean: Vec<f32>,
    rstd: Vec<f32>,
    scale: Vec<f32>,
    shift: Vec<f32>,
}

struct BatchNorm {
    eps: f64,
    /// Slope of a fused leaky ReLU after the normalisation (0 = ReLU).
    act: Option<f32>,
    /// The forward pass's statistics, kept for the backward pass (which then
    /// needs no statistics passes of its own).
    stats: std::sync::Arc<std::sync::Mutex<Option<BnStats>>>,
}

/// Applies `f(sample, channel, plane_in, plane_out)` to every `p`-long plane
/// of two `[n, c, p]` tensors, one parallel task per sample (a task per
/// plane is one per *element* for the `p` = 1 of a batch-normed linear).
fn per_plane<F>(c: usize, p: usize, out: &mut [f32], f: F)
where
    F: Fn(usize, usize, &mut [f32]) + Sync,
{
    out.par_chunks_mut((c * p).max(1))
        .enumerate()
        .for_each(|(b, o)| {
            for (ci, plane) in o.chunks_mut(p.max(1)).enumerate() {
                f(b, ci, plane);
            }
        });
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
        crate::cpu::profile::time(7, || self.fwd(s1, l1, s2, l2, s3, l3))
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
        let stats = self
            .stats
            .lock()
            .map_err(|_| candle_core::Error::wrap(KernelError::Internal("batch norm stats")))?
            .clone()
            .ok_or_else(|| {
                candle_core::Error::wrap(KernelError::Internal(
                    "batch norm backward before forward",
                ))
            })?;
        // One op returns [dx (flattened), dgamma, dbeta] so the reductions are
        // shared; the pieces are views of it. The fused activation's
        // derivative is applied inside it, from the sign of the
        // pre-activation `x · scale + shift` (recomputed exactly as forward).
        let op = BatchNormBwd {
            stats,
            act: self.act,
        };
        let all = x.apply_op3_no_bwd(gamma, &g, &op)?;
        let len = x.elem_count();
        let dx = all.narrow(0, 0, len)?.reshape(x.shape())?;
        let dgamma = all.narrow(0, len, c)?;
        let dbeta = all.narrow(0, len + c, c)?;
        Ok((Some(dx), Some(dgamma), Some(dbeta)))
    }
}

impl BatchNorm {
    fn fwd(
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
        let scale: Vec<f32> = (0..c).map(|ci| rstd[ci] * gamma[ci]).collect();
        let shift: Vec<f32> = (0..c).map(|ci| beta[ci] - mean[ci] * scale[ci]).collect();
        let act = self.act;
        let mut y = crate::cpu::zeroed(x.len(), 0);
        per_plane(c, p, &mut y, |b, ci, y| {
            let x = &x[(b * c + ci) * p..(b * c + ci + 1) * p];
            let (sc, sh) = (scale[ci], shift[ci]);
            simd(
                #[inline(always)]
                || match act {
                    Some(a) => {
                        for (y, &x) in y.iter_mut().zip(x) {
                            let z = x * sc + sh;
                            *y = if z > 0.0 { z } else { a * z };
                        }
                    }
                    None => {
                        for (y, &x) in y.iter_mut().zip(x) {
                            *y = x * sc + sh;
                        }
                    }
                },
            );
        });
        if let Ok(mut st) = self.stats.lock() {
            *st = Some(BnStats {
                mean,
                rstd,
                scale,
                shift,
            });
        }
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }
}

/// Σ f(a[i], b[i]) and Σ g(a[i], b[i]) in one pass, like [`lane_sum`].
#[inline(always)]
fn lane_sum2(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> (f32, f32)) -> (f64, f64) {
    let (mut t0, mut t1) = (0f64, 0f64);
    for (ab, bb) in a.chunks(1024).zip(b.chunks(1024)) {
        let mut acc0 = [0f32; 16];
        let mut acc1 = [0f32; 16];
        let (ca, cb) = (ab.chunks_exact(16), bb.chunks_exact(16));
        let (ra, rb) = (ca.remainder(), cb.remainder());
        for (x, y) in ca.zip(cb) {
            for j in 0..16 {
                let (u, v) = f(x[j], y[j]);
                acc0[j] += u;
                acc1[j] += v;
            }
        }
        let (mut r0, mut r1) = (0f32, 0f32);
        for (&x, &y) in ra.iter().zip(rb) {
            let (u, v) = f(x, y);
            r0 += u;
            r1 += v;
        }
        t0 += acc0.iter().map(|&v| v as f64).sum::<f64>() + r0 as f64;
        t1 += acc1.iter().map(|&v| v as f64).sum::<f64>() + r1 as f64;
    }
    (t0, t1)
}

struct BatchNormBwd {
    stats: BnStats,
    act: Option<f32>,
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
        crate::cpu::profile::time(7, || self.run(s1, l1, s2, l2, s3, l3))
    }
}

impl BatchNormBwd {
    /// Gradient before the fused activation, for pre-activation `z`.
    #[inline(always)]
    fn pre(act: Option<f32>, z: f32, d: f32) -> f32 {
        match act {
            Some(a) if z <= 0.0 => a * d,
            _ => d,
        }
    }

    fn run(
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
        let st = &self.stats;
        if dy.len() != x.len() || gamma.len() != c || st.mean.len() != c {
            return Err(candle_core::Error::wrap(KernelError::Shape(
                "batch norm grad",
            )));
        }
        let act = self.act;
        // Σ g and Σ g·(x − μ) per channel (g: the gradient before the
        // activation), in one pass.
        let sums: Vec<(f64, f64)> = if p == 1 {
            // `[n, c]`: down the columns, as in `channel_stats`.
            let mut acc = vec![(0f64, 0f64); c];
            for (row, drow) in x.chunks_exact(c.max(1)).zip(dy.chunks_exact(c.max(1))) {
                for (ci, (a, (&v, &d))) in acc.iter_mut().zip(row.iter().zip(drow)).enumerate() {
                    let g = Self::pre(act, v * st.scale[ci] + st.shift[ci], d);
                    a.0 += g as f64;
                    a.1 += (g * (v - st.mean[ci])) as f64;
                }
            }
            acc.into_iter()
                .zip(&st.rstd)
                .map(|((sd, sdx), &rs)| (sd, sdx * rs as f64))
                .collect()
        } else {
            (0..c)
                .into_par_iter()
                .map(|ci| {
                    let (mu, rs, sc, sh) = (st.mean[ci], st.rstd[ci], st.scale[ci], st.shift[ci]);
                    let (sd, sdx) = simd(
                        #[inline(always)]
                        || {
                            let (mut sd, mut sdx) = (0f64, 0f64);
                            for b in 0..n {
                                let r = (b * c + ci) * p..(b * c + ci + 1) * p;
                                let (u, v) = lane_sum2(
                                    &dy[r.clone()],
                                    &x[r],
                                    #[inline(always)]
                                    |d, v| {
                                        let g = Self::pre(act, v * sc + sh, d);
                                        (g, g * (v - mu))
                                    },
                                );
                                sd += u;
                                sdx += v;
                            }
                            (sd, sdx)
                        },
                    );
                    (sd, sdx * rs as f64)
                })
                .collect()
        };
        let m = (n * p) as f32;
        let len = x.len();
        let mut out = crate::cpu::zeroed(len + 2 * c, 0);
        let (dx, tail) = out.split_at_mut(len);
        per_plane(c, p, dx, |b, ci, dx| {
            let r = (b * c + ci) * p..(b * c + ci + 1) * p;
            let (x, dy) = (&x[r.clone()], &dy[r]);
            let (mu, rs, sc, sh) = (st.mean[ci], st.rstd[ci], st.scale[ci], st.shift[ci]);
            let k = gamma[ci] * rs;
            let mdy = sums[ci].0 as f32 / m;
            let mdyx = sums[ci].1 as f32 / m;
            simd(
                #[inline(always)]
                || {
                    for ((dx, &x), &dy) in dx.iter_mut().zip(x).zip(dy) {
                        let g = Self::pre(act, x * sc + sh, dy);
                        let xh = (x - mu) * rs;
                        *dx = k * (g - mdy - xh * mdyx);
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
    Ok(batch_norm_act_stats(x, gamma, beta, eps, act)?.0)
}

/// A training-mode batch norm's batch statistics, per channel.
#[derive(Debug, Clone, PartialEq)]
pub struct BatchStats {
    /// The batch mean.
    pub mean: Vec<f32>,
    /// The batch variance (biased: divided by `count`).
    pub var: Vec<f32>,
    /// Elements per channel the statistics are over (`n · h · w`).
    pub count: usize,
}

/// [`batch_norm_act`], also returning the batch statistics it normalised
/// with when it ran the fused op (`None` on candle's path), so running
/// averages need no statistics passes of their own.
pub fn batch_norm_act_stats(
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    eps: f64,
    act: Option<f64>,
) -> Result<(Tensor, Option<BatchStats>)> {
    if fast(x) && fast(gamma) && fast(beta) {
        let stats = std::sync::Arc::new(std::sync::Mutex::new(None));
        let op = BatchNorm {
            eps,
            act: act.map(|a| a as f32),
            stats: stats.clone(),
        };
        let y = x
            .contiguous()?
            .apply_op3(&gamma.contiguous()?, &beta.contiguous()?, op)?;
        let (n, _, p) = ncp(x.dims()).map_err(candle_core::Error::wrap)?;
        let batch = stats.lock().ok().and_then(|st| {
            st.as_ref().map(|st: &BnStats| BatchStats {
                mean: st.mean.clone(),
                // rstd = 1/sqrt(var + eps), so var = 1/rstd² − eps.
                var: st
                    .rstd
                    .iter()
                    .map(|&r| ((1.0 / (r as f64 * r as f64)) - eps).max(0.0) as f32)
                    .collect(),
                count: n * p,
            })
        });
        return Ok((y, batch));
    }
    let y = batch_norm_candle(x, gamma, beta, eps)?;
    let y = match act {
        Some(a) => candle_nn::ops::leaky_relu(&y, a)?,
        None => y,
    };
    Ok((y, None))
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
