//! Convolution and transposed convolution as candle custom ops with autograd,
//! plus drop-in module structs.

use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Module, Result, Shape, Tensor,
};

use crate::KernelError;
use crate::cpu::{self, Act, Geom};

/// Hyper-parameters of a 2-D (transposed) convolution; square kernels, the
/// same value on both axes, one group — what candle's own ops take.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvCfg {
    /// Zero padding on each side.
    pub padding: usize,
    /// Stride.
    pub stride: usize,
    /// Dilation.
    pub dilation: usize,
    /// Extra rows/columns on the bottom/right of a transposed convolution's
    /// output (ignored by [`conv2d`]); must be smaller than the stride.
    pub output_padding: usize,
}

impl Default for ConvCfg {
    fn default() -> Self {
        Self {
            padding: 0,
            stride: 1,
            dilation: 1,
            output_padding: 0,
        }
    }
}

impl ConvCfg {
    /// A configuration with the given padding and stride, dilation 1.
    pub fn new(padding: usize, stride: usize) -> Self {
        Self {
            padding,
            stride,
            ..Self::default()
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Conv,
    ConvT,
}

fn dims4(s: &[usize], what: &'static str) -> std::result::Result<[usize; 4], KernelError> {
    match s {
        [a, b, c, d] => Ok([*a, *b, *c, *d]),
        _ => Err(KernelError::Shape(what)),
    }
}

/// The "image → output" geometry of the op applied to input `x` and weight `w`.
fn geom_of(
    kind: Kind,
    cfg: ConvCfg,
    x: &[usize],
    w: &[usize],
) -> std::result::Result<Geom, KernelError> {
    let [n, xc, xh, xw] = dims4(x, "input must be [n, c, h, w]")?;
    let [w0, w1, kh, kw] = dims4(w, "weight must be 4-D")?;
    if cfg.stride == 0 || cfg.dilation == 0 {
        return Err(KernelError::Config(
            "stride and dilation must be positive".into(),
        ));
    }
    let (s, p, d) = (cfg.stride, cfg.padding, cfg.dilation);
    match kind {
        Kind::Conv => {
            if w1 != xc {
                return Err(KernelError::Config(format!(
                    "conv2d: input has {xc} channels, weight expects {w1}"
                )));
            }
            let span_h = d * (kh - 1) + 1;
            let span_w = d * (kw - 1) + 1;
            if kh == 0 || kw == 0 || xh + 2 * p < span_h || xw + 2 * p < span_w {
                return Err(KernelError::Config(
                    "conv2d: kernel larger than padded input".into(),
                ));
            }
            Ok(Geom {
                n,
                c: xc,
                h: xh,
                w: xw,
                o: w0,
                kh,
                kw,
                oh: (xh + 2 * p - span_h) / s + 1,
                ow: (xw + 2 * p - span_w) / s + 1,
                stride: s,
                pad: p,
                dil: d,
            })
        }
        Kind::ConvT => {
            if w0 != xc {
                return Err(KernelError::Config(format!(
                    "conv_transpose2d: input has {xc} channels, weight expects {w0}"
                )));
            }
            if cfg.output_padding >= s {
                return Err(KernelError::Config(
                    "conv_transpose2d: output_padding must be < stride".into(),
                ));
            }
            let full_h = (xh - 1) * s + d * (kh - 1) + cfg.output_padding + 1;
            let full_w = (xw - 1) * s + d * (kw - 1) + cfg.output_padding + 1;
            if kh == 0 || kw == 0 || xh == 0 || xw == 0 || full_h <= 2 * p || full_w <= 2 * p {
                return Err(KernelError::Config(
                    "conv_transpose2d: padding too large".into(),
                ));
            }
            Ok(Geom {
                n,
                c: w1,
                h: full_h - 2 * p,
                w: full_w - 2 * p,
                o: xc,
                kh,
                kw,
                oh: xh,
                ow: xw,
                stride: s,
                pad: p,
                dil: d,
            })
        }
    }
}

/// The contiguous f32 data of a storage, or an error.
fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
    let data = s.as_slice::<f32>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => Err(candle_core::Error::wrap(KernelError::Shape(
            "asor-kernels ops need contiguous inputs",
        ))),
    }
}

fn wrap<T>(r: std::result::Result<T, KernelError>) -> Result<T> {
    r.map_err(candle_core::Error::wrap)
}

/// The autograd-visible op: `act(x ⋆ w (+ b))`.
struct ConvOp {
    kind: Kind,
    cfg: ConvCfg,
    /// A fused activation, if any.
    act: Option<Act>,
}

impl ConvOp {
    fn fwd(
        &self,
        x: (&CpuStorage, &Layout),
        w: (&CpuStorage, &Layout),
        b: Option<(&CpuStorage, &Layout)>,
    ) -> Result<(CpuStorage, Shape)> {
        cpu::profile::time(6, || self.fwd_inner(x, w, b))
    }

    fn fwd_inner(
        &self,
        x: (&CpuStorage, &Layout),
        w: (&CpuStorage, &Layout),
        b: Option<(&CpuStorage, &Layout)>,
    ) -> Result<(CpuStorage, Shape)> {
        let g = wrap(geom_of(self.kind, self.cfg, x.1.dims(), w.1.dims()))?;
        let xs = f32_slice(x.0, x.1)?;
        let ws = f32_slice(w.0, w.1)?;
        let bs = match b {
            Some((s, l)) => Some(f32_slice(s, l)?),
            None => None,
        };
        let (out, shape) = match self.kind {
            Kind::Conv => {
                if bs.is_some_and(|b| b.len() != g.o) {
                    return Err(candle_core::Error::wrap(KernelError::Shape(
                        "conv2d bias length",
                    )));
                }
                (
                    wrap(cpu::conv_fwd_act(&g, xs, ws, bs, self.act))?,
                    (g.n, g.o, g.oh, g.ow),
                )
            }
            Kind::ConvT => {
                if bs.is_some_and(|b| b.len() != g.c) {
                    return Err(candle_core::Error::wrap(KernelError::Shape(
                        "conv_transpose2d bias length",
                    )));
                }
                (
                    wrap(cpu::conv_bwd_data_act(&g, xs, ws, bs, self.act))?,
                    (g.n, g.c, g.h, g.w),
                )
            }
        };
        Ok((CpuStorage::F32(out), Shape::from(shape)))
    }

    /// Input and weight gradients; a gradient nobody can use (the argument
    /// is neither a variable nor computed from one, e.g. the network's input
    /// image) is skipped, as PyTorch does. Both come from one op so they
    /// share the transposed gradient and the column matrix.
    /// The gradient before the fused activation: `grad ⊙ act'(res)`, from
    /// the op's output `res`. For a leaky ReLU (slope ≥ 0) the output has the
    /// pre-activation's sign; tanh′ = 1 − tanh².
    fn pre_act_grad(&self, res: &Tensor, grad: &Tensor) -> Result<Tensor> {
        let grad = grad.contiguous()?;
        match self.act {
            Some(Act::Leaky(a)) => res.apply_op2_no_bwd(&grad, &crate::ops::LeakyReluBwd(a)),
            Some(Act::Tanh) => res.apply_op2_no_bwd(&grad, &crate::ops::TanhBwd),
            None => Ok(grad),
        }
    }

    fn bwd_xw(
        &self,
        x: &Tensor,
        w: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let g = wrap(geom_of(self.kind, self.cfg, x.dims(), w.dims()))?;
        let (need_dx, need_dw) = (x.track_op(), w.track_op());
        if !need_dx && !need_dw {
            return Ok((None, None));
        }
        let op = BwdOp {
            kind: self.kind,
            g,
            need_dx,
            need_dw,
        };
        let all = x.apply_op3_no_bwd(w, &grad.contiguous()?, &op)?;
        let mut at = 0;
        let dx = if need_dx {
            at = x.elem_count();
            Some(all.narrow(0, 0, at)?.reshape(x.shape())?)
        } else {
            None
        };
        let dw = if need_dw {
            Some(all.narrow(0, at, w.elem_count())?.reshape(w.shape())?)
        } else {
            None
        };
        Ok((dx, dw))
    }

    fn name_of(&self) -> &'static str {
        match self.kind {
            Kind::Conv => "asor-conv2d",
            Kind::ConvT => "asor-conv-transpose2d",
        }
    }
}

impl CustomOp2 for ConvOp {
    fn name(&self) -> &'static str {
        self.name_of()
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.fwd((s1, l1), (s2, l2), None)
    }
    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        self.bwd_xw(x, w, &self.pre_act_grad(res, grad)?)
    }
}

impl CustomOp3 for ConvOp {
    fn name(&self) -> &'static str {
        self.name_of()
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
        self.fwd((s1, l1), (s2, l2), Some((s3, l3)))
    }
    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = self.pre_act_grad(res, grad)?;
        let (dx, dw) = self.bwd_xw(x, w, &grad)?;
        let db = grad.apply_op1_no_bwd(&ChannelSum)?;
        Ok((dx, dw, Some(db)))
    }
}

/// Both gradients of a (transposed) convolution, concatenated `[dx, dw]`
/// (each present only when needed). Arguments: (x, w, grad of the result).
struct BwdOp {
    kind: Kind,
    g: Geom,
    need_dx: bool,
    need_dw: bool,
}

impl CustomOp3 for BwdOp {
    fn name(&self) -> &'static str {
        "asor-conv-bwd"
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
        let (x, w, dy) = (f32_slice(s1, l1)?, f32_slice(s2, l2)?, f32_slice(s3, l3)?);
        let g = &self.g;
        let (dx, dw) = cpu::profile::time(6, || match self.kind {
            Kind::Conv => wrap(cpu::conv_bwd(g, x, dy, w, self.need_dx, self.need_dw)),
            Kind::ConvT => wrap(cpu::conv_t_bwd(g, dy, x, w, self.need_dx, self.need_dw)),
        })?;
        // dx comes with room for dw (no re-allocation and copy of dx).
        let out = match (dx, dw) {
            (Some(mut dx), Some(dw)) => {
                dx.extend_from_slice(&dw);
                dx
            }
            (dx, dw) => dx.or(dw).unwrap_or_default(),
        };
        let n = out.len();
        Ok((CpuStorage::F32(out), Shape::from(n)))
    }
}

/// Per-channel sum of an `[n, c, h, w]` tensor: the bias gradient.
struct ChannelSum;

impl CustomOp1 for ChannelSum {
    fn name(&self) -> &'static str {
        "asor-channel-sum"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let [n, c, h, w] = wrap(dims4(l.dims(), "channel sum needs [n, c, h, w]"))?;
        let x = f32_slice(s, l)?;
        let sums = cpu::profile::time(4, || cpu::channel_sum(n, c, h * w, x));
        Ok((CpuStorage::F32(sums), Shape::from(c)))
    }
}

/// True when the fast CPU kernels handle these tensors.
fn fast_path(ts: &[&Tensor]) -> bool {
    crate::enabled()
        && ts
            .iter()
            .all(|t| t.device().is_cpu() && t.dtype() == DType::F32)
}

/// 2-D convolution: `x` `[n, c, h, w]`, `w` `[o, c, kh, kw]`, optional bias `[o]`.
///
/// On the CPU with f32 tensors (and the kernels [`enabled`](crate::enabled)),
/// this runs the crate's im2col + GEMM op with its own backward; elsewhere it
/// is candle's `Tensor::conv2d` plus a broadcast bias, with identical results.
pub fn conv2d(x: &Tensor, w: &Tensor, b: Option<&Tensor>, cfg: ConvCfg) -> Result<Tensor> {
    conv2d_act(x, w, b, cfg, None)
}

/// [`conv2d`] followed by a leaky ReLU of slope `act` (0 = ReLU) when given,
/// fused into the op: one graph node instead of two, and the activation is
/// applied while the output is still in cache.
pub fn conv2d_act(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    cfg: ConvCfg,
    act: Option<f64>,
) -> Result<Tensor> {
    conv2d_with(x, w, b, cfg, act.map(|a| Act::Leaky(a as f32)))
}

/// `tanh(conv2d(x, w, b))` as one fused op.
pub fn conv2d_tanh(x: &Tensor, w: &Tensor, b: Option<&Tensor>, cfg: ConvCfg) -> Result<Tensor> {
    conv2d_with(x, w, b, cfg, Some(Act::Tanh))
}

fn conv2d_with(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    cfg: ConvCfg,
    act: Option<Act>,
) -> Result<Tensor> {
    let mut all = vec![x, w];
    all.extend(b);
    if fast_path(&all) {
        let op = ConvOp {
            kind: Kind::Conv,
            cfg,
            act,
        };
        let (x, w) = (x.contiguous()?, w.contiguous()?);
        return match b {
            Some(b) => x.apply_op3(&w, &b.contiguous()?, op),
            None => x.apply_op2(&w, op),
        };
    }
    let y = x.conv2d(w, cfg.padding, cfg.stride, cfg.dilation, 1)?;
    let y = match b {
        Some(b) => y.broadcast_add(&b.reshape((1, b.elem_count(), 1, 1))?)?,
        None => y,
    };
    reference_act(&y, act)
}

/// The activation with candle's own ops (the non-fused path).
fn reference_act(y: &Tensor, act: Option<Act>) -> Result<Tensor> {
    match act {
        Some(Act::Leaky(a)) => crate::leaky_relu(y, a as f64),
        Some(Act::Tanh) => y.tanh(),
        None => Ok(y.clone()),
    }
}

/// 2-D transposed convolution: `x` `[n, c_in, h, w]`, `w` `[c_in, c_out, kh, kw]`
/// (candle's / PyTorch's layout), optional bias `[c_out]`.
///
/// Dispatches like [`conv2d`].
pub fn conv_transpose2d(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    cfg: ConvCfg,
) -> Result<Tensor> {
    conv_transpose2d_act(x, w, b, cfg, None)
}

/// [`conv_transpose2d`] with a fused leaky ReLU, like [`conv2d_act`].
pub fn conv_transpose2d_act(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    cfg: ConvCfg,
    act: Option<f64>,
) -> Result<Tensor> {
    conv_transpose2d_with(x, w, b, cfg, act.map(|a| Act::Leaky(a as f32)))
}

/// `tanh(conv_transpose2d(x, w, b))` as one fused op.
pub fn conv_transpose2d_tanh(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    cfg: ConvCfg,
) -> Result<Tensor> {
    conv_transpose2d_with(x, w, b, cfg, Some(Act::Tanh))
}

fn conv_transpose2d_with(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    cfg: ConvCfg,
    act: Option<Act>,
) -> Result<Tensor> {
    let mut all = vec![x, w];
    all.extend(b);
    if fast_path(&all) {
        let op = ConvOp {
            kind: Kind::ConvT,
            cfg,
            act,
        };
        let (x, w) = (x.contiguous()?, w.contiguous()?);
        return match b {
            Some(b) => x.apply_op3(&w, &b.contiguous()?, op),
            None => x.apply_op2(&w, op),
        };
    }
    let y = x.conv_transpose2d(w, cfg.padding, cfg.output_padding, cfg.stride, cfg.dilation)?;
    let y = match b {
        Some(b) => y.broadcast_add(&b.reshape((1, b.elem_count(), 1, 1))?)?,
        None => y,
    };
    reference_act(&y, act)
}

/// A convolution layer with candle_nn's parameter names, layout and
/// initialisation (`weight` `[out, in, k, k]`, `bias` `[out]`), so weights are
/// interchangeable with `candle_nn::Conv2d`.
#[derive(Debug, Clone)]
pub struct Conv2d {
    weight: Tensor,
    bias: Option<Tensor>,
    cfg: ConvCfg,
}

impl Conv2d {
    /// Creates the layer's variables (with bias) under `vb`.
    pub fn new(
        in_c: usize,
        out_c: usize,
        k: usize,
        cfg: ConvCfg,
        vb: candle_nn::VarBuilder,
    ) -> Result<Self> {
        let c = candle_nn::conv2d(in_c, out_c, k, candle_cfg(cfg), vb)?;
        Ok(Self::from_parts(c.weight().clone(), c.bias().cloned(), cfg))
    }
    /// Creates the layer's weight (no bias) under `vb`.
    pub fn no_bias(
        in_c: usize,
        out_c: usize,
        k: usize,
        cfg: ConvCfg,
        vb: candle_nn::VarBuilder,
    ) -> Result<Self> {
        let c = candle_nn::conv2d_no_bias(in_c, out_c, k, candle_cfg(cfg), vb)?;
        Ok(Self::from_parts(c.weight().clone(), None, cfg))
    }
    /// Wraps existing tensors.
    pub fn from_parts(weight: Tensor, bias: Option<Tensor>, cfg: ConvCfg) -> Self {
        Self { weight, bias, cfg }
    }
    /// The weight `[out, in, kh, kw]`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }
    /// The bias `[out]`, if any.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }
}

impl Conv2d {
    /// `leaky_relu(self.forward(x), slope)` as one fused op (`slope` 0 = ReLU).
    pub fn forward_act(&self, x: &Tensor, slope: f64) -> Result<Tensor> {
        self.counted(conv2d_act(
            x,
            &self.weight,
            self.bias.as_ref(),
            self.cfg,
            Some(slope),
        ))
    }
    /// `tanh(self.forward(x))` as one fused op.
    pub fn forward_tanh(&self, x: &Tensor) -> Result<Tensor> {
        self.counted(conv2d_tanh(x, &self.weight, self.bias.as_ref(), self.cfg))
    }
    /// Adds the forward pass's multiply-adds (2 FLOPs each) to
    /// [`crate::forward_flops`]: every output element is a dot product over
    /// `in × kh × kw` inputs.
    fn counted(&self, y: Result<Tensor>) -> Result<Tensor> {
        let y = y?;
        let k: usize = self.weight.dims()[1..].iter().product();
        crate::count_flops(2 * (y.elem_count() * k) as u64);
        Ok(y)
    }
}

impl Module for Conv2d {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.counted(conv2d(x, &self.weight, self.bias.as_ref(), self.cfg))
    }
}

fn candle_cfg(cfg: ConvCfg) -> candle_nn::Conv2dConfig {
    candle_nn::Conv2dConfig {
        padding: cfg.padding,
        stride: cfg.stride,
        dilation: cfg.dilation,
        ..Default::default()
    }
}

fn candle_cfg_t(cfg: ConvCfg) -> candle_nn::ConvTranspose2dConfig {
    candle_nn::ConvTranspose2dConfig {
        padding: cfg.padding,
        output_padding: cfg.output_padding,
        stride: cfg.stride,
        dilation: cfg.dilation,
    }
}

/// A transposed-convolution layer with candle_nn's parameter names, layout and
/// initialisation (`weight` `[in, out, k, k]`, `bias` `[out]`).
#[derive(Debug, Clone)]
pub struct ConvTranspose2d {
    weight: Tensor,
    bias: Option<Tensor>,
    cfg: ConvCfg,
}

impl ConvTranspose2d {
    /// Creates the layer's variables (with bias) under `vb`.
    pub fn new(
        in_c: usize,
        out_c: usize,
        k: usize,
        cfg: ConvCfg,
        vb: candle_nn::VarBuilder,
    ) -> Result<Self> {
        let c = candle_nn::conv_transpose2d(in_c, out_c, k, candle_cfg_t(cfg), vb)?;
        Ok(Self::from_parts(c.weight().clone(), c.bias().cloned(), cfg))
    }
    /// Creates the layer's weight (no bias) under `vb`.
    pub fn no_bias(
        in_c: usize,
        out_c: usize,
        k: usize,
        cfg: ConvCfg,
        vb: candle_nn::VarBuilder,
    ) -> Result<Self> {
        let c = candle_nn::conv_transpose2d_no_bias(in_c, out_c, k, candle_cfg_t(cfg), vb)?;
        Ok(Self::from_parts(c.weight().clone(), None, cfg))
    }
    /// Wraps existing tensors.
    pub fn from_parts(weight: Tensor, bias: Option<Tensor>, cfg: ConvCfg) -> Self {
        Self { weight, bias, cfg }
    }
    /// The weight `[in, out, kh, kw]`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }
    /// The bias `[out]`, if any.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }
}

impl ConvTranspose2d {
    /// `leaky_relu(self.forward(x), slope)` as one fused op (`slope` 0 = ReLU).
    pub fn forward_act(&self, x: &Tensor, slope: f64) -> Result<Tensor> {
        self.count(x);
        conv_transpose2d_act(x, &self.weight, self.bias.as_ref(), self.cfg, Some(slope))
    }
    /// `tanh(self.forward(x))` as one fused op.
    pub fn forward_tanh(&self, x: &Tensor) -> Result<Tensor> {
        self.count(x);
        conv_transpose2d_tanh(x, &self.weight, self.bias.as_ref(), self.cfg)
    }
    /// Adds the forward pass's FLOPs to [`crate::forward_flops`]: every input
    /// element is spread over `out × kh × kw` outputs.
    fn count(&self, x: &Tensor) {
        let k: usize = self.weight.dims()[1..].iter().product();
        crate::count_flops(2 * (x.elem_count() * k) as u64);
    }
}

impl Module for ConvTranspose2d {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.count(x);
        conv_transpose2d(x, &self.weight, self.bias.as_ref(), self.cfg)
    }
}
