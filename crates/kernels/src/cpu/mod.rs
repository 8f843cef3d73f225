//! Slice-level convolution kernels: im2col / col2im, layout transposes and
//! the three GEMM-based cores every convolution pass reduces to.
//!
//! Notation: a convolution maps an *image* `[n, c, h, w]` to an *output*
//! `[n, o, oh, ow]` with a weight `[o, c, kh, kw]`. A transposed convolution
//! is the adjoint of such a convolution (its input is the "output", its result
//! the "image", and its weight `[c_in, c_out, kh, kw]` is exactly the adjoint
//! convolution's `[o, c, kh, kw]`), so three cores cover all six passes:
//!
//! * [`conv_fwd`]: image → output (conv forward, transposed-conv input grad);
//! * [`conv_bwd_data`]: output → image (conv input grad, transposed-conv forward);
//! * [`conv_bwd_weight`]: (image, output grad) → weight grad (both weight grads).
//!
//! The parts: [`Geom`], [`Act`] and the entry points here; `plan` (a batch
//! cut into sample groups over the threads), `stacked` (the GEMM path of
//! stride-1 "same" convolutions, without im2col) and `grouped` (the im2col
//! GEMM path of a sample group, per sample or per group) under them;
//! `im2col` (im2col / col2im), `layout` (layout transposes, bias), `pool`
//! (the scratch buffers) and [`profile`] (time per kernel phase).

mod grouped;
mod im2col;
mod layout;
mod plan;
mod pool;
pub mod profile;
mod stacked;

pub use im2col::{col2im, im2col};
pub use layout::{add_bias, channel_sum, cnp_to_ncp, ncp_to_cnp};
pub(crate) use pool::zeroed;

use crate::KernelError;
use grouped::{
    bwd_data_group, bwd_weight_group, fwd_gemm, group_col, reduce_transpose_ko, weight_partials,
};
use plan::{Plan, sub};
use pool::Scratch;
use rayon::prelude::*;
use stacked::{
    stack_weights, stacked_applies, stacked_bwd_weight_group, stacked_fwd, unstack_weight_grad,
};

/// Shapes of one convolution in the "image → output" direction.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Geom {
    /// Batch size.
    pub n: usize,
    /// Image channels.
    pub c: usize,
    /// Image height.
    pub h: usize,
    /// Image width.
    pub w: usize,
    /// Output channels.
    pub o: usize,
    /// Kernel height.
    pub kh: usize,
    /// Kernel width.
    pub kw: usize,
    /// Output height.
    pub oh: usize,
    /// Output width.
    pub ow: usize,
    /// Stride (both axes).
    pub stride: usize,
    /// Zero padding (both axes).
    pub pad: usize,
    /// Dilation (both axes).
    pub dil: usize,
}

impl Geom {
    /// Rows of the column matrix: `c · kh · kw`.
    pub fn k(&self) -> usize {
        self.c * self.kh * self.kw
    }
    /// Output positions per sample.
    pub fn p(&self) -> usize {
        self.oh * self.ow
    }
    /// Columns of the column matrix: `n · oh · ow`.
    pub fn np(&self) -> usize {
        self.n * self.p()
    }
    /// Elements in the image tensor.
    pub fn image_len(&self) -> usize {
        self.n * self.c * self.h * self.w
    }
    /// Elements in the output tensor.
    pub fn out_len(&self) -> usize {
        self.n * self.o * self.p()
    }
    /// Elements in the weight tensor.
    pub fn weight_len(&self) -> usize {
        self.o * self.k()
    }
    /// True for a 1×1, stride-1, unpadded convolution, where the column matrix
    /// is the image itself and im2col can be skipped.
    fn is_pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.stride == 1 && self.pad == 0
    }

    /// Range of output columns `ow` whose input column `ow·s − p + j·d` lies in
    /// `[0, len)`, for kernel offset `j`.
    #[inline(always)]
    fn valid_range(&self, j: usize, len: usize, out: usize) -> (usize, usize) {
        let off = (j * self.dil) as isize - self.pad as isize;
        let s = self.stride as isize;
        // lo: smallest o with o*s + off >= 0
        let lo = if off >= 0 { 0 } else { ((-off) + s - 1) / s };
        // hi: one past the largest o with o*s + off <= len - 1
        let last = len as isize - 1 - off;
        let hi = if last < 0 { 0 } else { last / s + 1 };
        let lo = (lo as usize).min(out);
        let hi = (hi as usize).clamp(lo, out);
        (lo, hi)
    }
}

/// Kernel worker count: the crate's knob, at least 1.
fn threads() -> usize {
    crate::num_threads().max(1)
}

fn check(len: usize, want: usize, what: &'static str) -> Result<(), KernelError> {
    if len != want {
        return Err(KernelError::Shape(what));
    }
    Ok(())
}

/// An activation fused into a convolution, applied to its output in place
/// while the output is still in cache.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Act {
    /// Leaky ReLU with this slope (0 is ReLU).
    Leaky(f32),
    /// Hyperbolic tangent.
    Tanh,
}

impl Act {
    /// Applies the activation to `x` in place.
    pub fn apply(self, x: &mut [f32]) {
        match self {
            Act::Leaky(a) => leaky_relu_inplace(x, a),
            Act::Tanh => x.iter_mut().for_each(|v| *v = v.tanh()),
        }
    }
}

/// Leaky ReLU in place (`slope` 0 is ReLU).
pub fn leaky_relu_inplace(x: &mut [f32], slope: f32) {
    crate::ops::simd(
        #[inline(always)]
        || leaky_relu_impl(x, slope),
    )
}

#[inline(always)]
fn leaky_relu_impl(x: &mut [f32], slope: f32) {
    for v in x.iter_mut() {
        if *v < 0.0 {
            *v *= slope;
        }
    }
}

/// `out = conv(img, w) (+ bias)`; `img` is `[n,c,h,w]`, `w` is `[o,c,kh,kw]`.
pub fn conv_fwd(
    g: &Geom,
    img: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
) -> Result<Vec<f32>, KernelError> {
    conv_fwd_act(g, img, w, bias, None)
}

/// [`conv_fwd`] followed by the activation `act` (if given), applied to each
/// group's output while it is still in cache.
pub fn conv_fwd_act(
    g: &Geom,
    img: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    act: Option<Act>,
) -> Result<Vec<f32>, KernelError> {
    check(img.len(), g.image_len(), "conv image")?;
    check(w.len(), g.weight_len(), "conv weight")?;
    if stacked_applies(g) {
        return stacked_fwd(g, img, &stack_weights(g, w, false), bias, act, 0);
    }
    let plan = Plan::new(g);
    let k = g.k();
    let (isz, osz) = (g.c * g.h * g.w, g.o * g.p());
    let mut out = zeroed(g.out_len(), 0);
    plan.pieces_mut(&mut out, osz)
        .into_par_iter()
        .zip(plan.pieces(img, isz))
        .try_for_each(|(o, x)| {
            let sg = sub(g, x.len() / isz);
            let mut col_buf = Scratch::take(k * sg.np());
            let col = group_col(&sg, x, &mut col_buf);
            fwd_gemm(&sg, col, w, bias, o, plan.gemm_threads)?;
            if let Some(a) = act {
                profile::time(5, || a.apply(o));
            }
            Ok(())
        })?;
    Ok(out)
}

/// `img_grad = convᵀ(out_grad, w) (+ bias)`: the adjoint of [`conv_fwd`].
/// `bias` (length `c`) is only used by the transposed-convolution forward.
pub fn conv_bwd_data(
    g: &Geom,
    dout: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
) -> Result<Vec<f32>, KernelError> {
    conv_bwd_data_act(g, dout, w, bias, None)
}

/// [`conv_bwd_data`] followed by the activation `act` (if given): the fused
/// transposed-convolution forward.
pub fn conv_bwd_data_act(
    g: &Geom,
    dout: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    act: Option<Act>,
) -> Result<Vec<f32>, KernelError> {
    bwd_data(g, dout, w, bias, act, 0)
}

/// [`conv_bwd_data_act`] into a buffer with room for `extra` more elements.
fn bwd_data(
    g: &Geom,
    dout: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    act: Option<Act>,
    extra: usize,
) -> Result<Vec<f32>, KernelError> {
    check(dout.len(), g.out_len(), "conv output grad")?;
    check(w.len(), g.weight_len(), "conv weight")?;
    if stacked_applies(g) {
        // The adjoint of a "same" convolution is one too.
        let adj = Geom {
            c: g.o,
            o: g.c,
            ..*g
        };
        return stacked_fwd(&adj, dout, &stack_weights(g, w, true), bias, act, extra);
    }
    let plan = Plan::new(g);
    let (isz, osz) = (g.c * g.h * g.w, g.o * g.p());
    let mut img = zeroed(g.image_len(), extra);
    plan.pieces_mut(&mut img, isz)
        .into_par_iter()
        .zip(plan.pieces(dout, osz))
        .try_for_each(|(x, d)| {
            let sg = sub(g, d.len() / osz);
            bwd_data_group(&sg, d, w, x, plan.gemm_threads)?;
            if let Some(b) = bias {
                profile::time(4, || add_bias(g.c, g.h * g.w, b, x));
            }
            if let Some(a) = act {
                profile::time(5, || a.apply(x));
            }
            Ok(())
        })?;
    Ok(img)
}

/// Weight gradient `[o, c, kh, kw]` of [`conv_fwd`] given the image and the output gradient.
pub fn conv_bwd_weight(g: &Geom, img: &[f32], dout: &[f32]) -> Result<Vec<f32>, KernelError> {
    Ok(
        conv_bwd(g, img, dout, &vec![0f32; g.weight_len()], false, true)?
            .1
            .unwrap_or_default(),
    )
}

/// Both gradients of [`conv_fwd`], sharing each group's transposed output
/// gradient and column matrix. Returns (image grad, weight grad).
#[allow(clippy::type_complexity)] // Two optional gradients.
pub fn conv_bwd(
    g: &Geom,
    img: &[f32],
    dout: &[f32],
    w: &[f32],
    need_dimg: bool,
    need_dw: bool,
) -> Result<(Option<Vec<f32>>, Option<Vec<f32>>), KernelError> {
    check(img.len(), g.image_len(), "conv image")?;
    check(dout.len(), g.out_len(), "conv output grad")?;
    check(w.len(), g.weight_len(), "conv weight")?;
    let plan = Plan::for_weight(g);
    let (isz, osz, wlen) = (g.c * g.h * g.w, g.o * g.p(), g.weight_len());
    // Room for the weight gradient, which the caller appends.
    let dimg = if need_dimg {
        Some(bwd_data(
            g,
            dout,
            w,
            None,
            None,
            if need_dw { wlen } else { 0 },
        )?)
    } else {
        None
    };
    let dw = if need_dw {
        let (xs, ds) = (plan.pieces(img, isz), plan.pieces(dout, osz));
        let stacked = stacked_applies(g);
        let runs = plan.runs();
        let pieces = vec![(); runs.len()];
        let parts = weight_partials(runs, pieces, wlen, |run, (), acc| {
            for (i, gi) in run.enumerate() {
                let (x, d) = (xs[gi], ds[gi]);
                let sg = sub(g, d.len() / osz);
                if stacked {
                    stacked_bwd_weight_group(&sg, x, d, acc, i > 0, plan.gemm_threads)?;
                    continue;
                }
                let mut buf = Scratch::take(sg.k() * sg.np());
                let col = group_col(&sg, x, &mut buf);
                bwd_weight_group(&sg, col, d, acc, i > 0, plan.gemm_threads)?;
            }
            Ok(())
        })?;
        let dw = profile::time(3, || reduce_transpose_ko(g.k(), g.o, &parts));
        Some(if stacked {
            unstack_weight_grad(g, dw)
        } else {
            dw
        })
    } else {
        None
    };
    Ok((dimg, dw))
}

/// Both gradients of a transposed convolution `out = conv_bwd_data(x, w)`
/// given the gradient `dimg` of its result; they share each group's
/// unfolding of `dimg`. Returns (x grad `[n, o, oh, ow]`, weight grad).
#[allow(clippy::type_complexity)] // Two optional gradients.
pub fn conv_t_bwd(
    g: &Geom,
    dimg: &[f32],
    x: &[f32],
    w: &[f32],
    need_dx: bool,
    need_dw: bool,
) -> Result<(Option<Vec<f32>>, Option<Vec<f32>>), KernelError> {
    check(dimg.len(), g.image_len(), "conv-transpose output grad")?;
    check(x.len(), g.out_len(), "conv-transpose input")?;
    check(w.len(), g.weight_len(), "conv-transpose weight")?;
    let plan = if need_dw {
        Plan::for_weight(g)
    } else {
        Plan::new(g)
    };
    let (k, p) = (g.k(), g.p());
    let (isz, osz, wlen) = (g.c * g.h * g.w, g.o * p, g.weight_len());
    let (dimgs, xs) = (plan.pieces(dimg, isz), plan.pieces(x, osz));
    let runs = plan.runs();
    let mut dx = if need_dx {
        zeroed(g.out_len(), if need_dw { wlen } else { 0 })
    } else {
        Vec::new()
    };
    // Each run's groups' slices of dx (none when dx is not wanted).
    let mut dx_groups = if need_dx {
        plan.pieces_mut(&mut dx, osz)
    } else {
        Vec::new()
    };
    let pieces: Vec<Vec<&mut [f32]>> = runs
        .iter()
        .map(|r| {
            let take = if need_dx { r.len() } else { 0 };
            dx_groups.drain(..take).collect()
        })
        .collect();
    let parts = weight_partials(
        runs,
        pieces,
        if need_dw { wlen } else { 0 },
        |run, mut dxr, acc| {
            for (i, gi) in run.enumerate() {
                let (di, xg) = (dimgs[gi], xs[gi]);
                let sg = sub(g, xg.len() / osz);
                let np = sg.np();
                let mut buf = Scratch::take(k * np);
                let col = group_col(&sg, di, &mut buf);
                if need_dw {
                    bwd_weight_group(&sg, col, xg, acc, i > 0, plan.gemm_threads)?;
                }
                if let Some(o) = dxr.get_mut(i) {
                    fwd_gemm(&sg, col, w, None, o, plan.gemm_threads)?;
                }
            }
            Ok(())
        },
    )?;
    let dw = if need_dw {
        Some(profile::time(3, || reduce_transpose_ko(g.k(), g.o, &parts)))
    } else {
        None
    };
    Ok((if need_dx { Some(dx) } else { None }, dw))
}
