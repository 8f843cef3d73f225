//! Benchmark fixtures: the small VAE and a CPU-sized ASOR-EA step.
//! `bench/torch_step.py` builds the very same networks in PyTorch; keep the
//! two in sync (shapes are printed by both).

use std::cell::Cell;

use asor_kernels::{Conv2d, ConvCfg, ConvTranspose2d, batch_norm, batch_norm_act, leaky_relu};
use candle_core::{D, DType, Device, IndexOp, Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder};

thread_local! {
    /// Forward multiply-add FLOPs of the convolutions and linears of one pass.
    static FLOPS: Cell<f64> = const { Cell::new(0.0) };
}

/// A tensor of `shape` filled with values spread over `[lo, hi)` (the
/// golden-ratio sequence): inputs whose content does not matter for
/// timing, drawn from no generator.
pub fn filled(
    lo: f64,
    hi: f64,
    shape: impl Into<candle_core::Shape>,
    dev: &Device,
) -> Result<Tensor> {
    let shape = shape.into();
    let v: Vec<f32> = (0..shape.elem_count())
        .map(|i| (lo + (hi - lo) * (i as f64 * 0.618_033_988_749_895).fract()) as f32)
        .collect();
    Tensor::from_vec(v, shape, dev)
}

/// Resets the forward-FLOP counter.
pub fn reset_flops() {
    FLOPS.with(|f| f.set(0.0));
}

/// Forward FLOPs counted since the last reset.
pub fn flops() -> f64 {
    FLOPS.with(|f| f.get())
}

fn add_flops(x: f64) {
    FLOPS.with(|f| f.set(f.get() + x));
}

const SLOPE: f64 = 0.2;
const BN_EPS: f64 = 2e-5;

/// A counted convolution.
pub struct Conv(Conv2d);

impl Conv {
    fn new(
        vb: VarBuilder,
        cin: usize,
        cout: usize,
        k: usize,
        s: usize,
        p: usize,
        bias: bool,
    ) -> Result<Self> {
        let cfg = ConvCfg::new(p, s);
        Ok(Self(if bias {
            Conv2d::new(cin, cout, k, cfg, vb)?
        } else {
            Conv2d::no_bias(cin, cout, k, cfg, vb)?
        }))
    }
    fn fwd(&self, x: &Tensor) -> Result<Tensor> {
        self.count(self.0.forward(x)?)
    }
    /// Convolution with a fused leaky ReLU.
    fn fwd_act(&self, x: &Tensor, slope: f64) -> Result<Tensor> {
        self.count(self.0.forward_act(x, slope)?)
    }
    fn count(&self, y: Tensor) -> Result<Tensor> {
        let (n, o, oh, ow) = y.dims4()?;
        let k: usize = self.0.weight().dims()[1..].iter().product();
        add_flops(2.0 * (n * o * oh * ow * k) as f64);
        Ok(y)
    }
}

/// A counted transposed convolution.
pub struct Deconv(ConvTranspose2d);

impl Deconv {
    fn new(vb: VarBuilder, cin: usize, cout: usize, k: usize, s: usize, p: usize) -> Result<Self> {
        Ok(Self(ConvTranspose2d::new(
            cin,
            cout,
            k,
            ConvCfg::new(p, s),
            vb,
        )?))
    }
    fn fwd(&self, x: &Tensor) -> Result<Tensor> {
        self.count(x);
        self.0.forward(x)
    }
    /// Transposed convolution with a fused leaky ReLU.
    fn fwd_act(&self, x: &Tensor, slope: f64) -> Result<Tensor> {
        self.count(x);
        self.0.forward_act(x, slope)
    }
    /// Transposed convolution with a fused tanh.
    fn fwd_tanh(&self, x: &Tensor) -> Result<Tensor> {
        self.count(x);
        self.0.forward_tanh(x)
    }
    fn count(&self, x: &Tensor) {
        let kk: usize = self.0.weight().dims()[1..].iter().product();
        add_flops(2.0 * (x.elem_count() * kk) as f64);
    }
}

/// A counted linear layer.
pub struct Lin(Linear);

impl Lin {
    fn new(vb: VarBuilder, i: usize, o: usize, bias: bool) -> Result<Self> {
        Ok(Self(if bias {
            candle_nn::linear(i, o, vb)?
        } else {
            candle_nn::linear_no_bias(i, o, vb)?
        }))
    }
    fn fwd(&self, x: &Tensor) -> Result<Tensor> {
        let (o, i) = self.0.weight().dims2()?;
        add_flops(2.0 * (x.elem_count() / i * o * i) as f64);
        self.0.forward(x)
    }
}

/// Batch norm with learned beta and (optionally) gamma; training-mode statistics.
pub struct Bn {
    gamma: Tensor,
    beta: Tensor,
}

impl Bn {
    fn new(vb: VarBuilder, c: usize, use_gamma: bool) -> Result<Self> {
        let gamma = if use_gamma {
            vb.get_with_hints(c, "gamma", candle_nn::Init::Const(1.0))?
        } else {
            Tensor::ones(c, DType::F32, vb.device())?
        };
        let beta = vb.get_with_hints(c, "beta", candle_nn::Init::Const(0.0))?;
        Ok(Self { gamma, beta })
    }
    fn fwd(&self, x: &Tensor) -> Result<Tensor> {
        batch_norm(x, &self.gamma, &self.beta, BN_EPS)
    }
    /// Batch norm with a fused leaky ReLU (0 = ReLU).
    fn fwd_act(&self, x: &Tensor, slope: f64) -> Result<Tensor> {
        batch_norm_act(x, &self.gamma, &self.beta, BN_EPS, Some(slope))
    }
}

fn lrelu(x: &Tensor) -> Result<Tensor> {
    leaky_relu(x, SLOPE)
}

fn relu(x: &Tensor) -> Result<Tensor> {
    leaky_relu(x, 0.0)
}

fn mse(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    asor_kernels::mse(a, b)
}

/// Mean softmax cross-entropy of `[n, k]` logits against u32 labels (written
/// out because candle_nn's softmax passes no gradient).
fn cross_entropy(logits: &Tensor, labels: &Tensor) -> Result<Tensor> {
    let lse = logits.log_sum_exp(D::Minus1)?;
    let picked = logits.gather(&labels.unsqueeze(1)?, 1)?.squeeze(1)?;
    (lse - picked)?.mean_all()
}

/// Chainer's `F.normalize`: x / (‖x‖₂ + 1e-5) per row.
fn normalize(x: &Tensor) -> Result<Tensor> {
    let n = (x.sqr()?.sum_keepdim(1)?.sqrt()? + 1e-5)?;
    x.broadcast_div(&n)
}

/// Bilinear, align_corners=True interpolation matrix `[out, inp]`.
fn interp_matrix(inp: usize, out: usize, dev: &Device) -> Result<Tensor> {
    let mut m = vec![0f32; out * inp];
    for o in 0..out {
        let pos = if out > 1 {
            o as f64 * (inp - 1) as f64 / (out - 1) as f64
        } else {
            0.0
        };
        let i0 = (pos.floor() as usize).min(inp - 1);
        let i1 = (i0 + 1).min(inp - 1);
        let t = (pos - i0 as f64) as f32;
        m[o * inp + i0] += 1.0 - t;
        m[o * inp + i1] += t;
    }
    Tensor::from_vec(m, (out, inp), dev)
}

/// Bilinear (align_corners) resize of `[n, h, w]` to `[n, oh, ow]` as two
/// small matmuls, R_h · x · R_wᵀ, which candle differentiates.
fn resize(x: &Tensor, oh: usize, ow: usize) -> Result<Tensor> {
    let (n, h, w) = x.dims3()?;
    let rh = interp_matrix(h, oh, x.device())?
        .unsqueeze(0)?
        .broadcast_as((n, oh, h))?
        .contiguous()?;
    let rw = interp_matrix(w, ow, x.device())?
        .t()?
        .unsqueeze(0)?
        .broadcast_as((n, w, ow))?
        .contiguous()?;
    rh.matmul(x)?.matmul(&rw)
}

/// The VAE: 4 convs k4 s2 p1 (w, 2w, 4w, 8w) with leaky ReLU, linear to
/// 64, linear back, 4 transposed convs k4 s2 p1 with ReLU, tanh; MSE to the input.
pub struct Vae {
    enc: Vec<Conv>,
    enc_fc: Lin,
    dec_fc: Lin,
    dec: Vec<Deconv>,
    w: usize,
}

impl Vae {
    /// Builds the VAE with base width `w` for 64 × 64 inputs.
    pub fn new(vb: VarBuilder, w: usize) -> Result<Self> {
        let ch = [3, w, 2 * w, 4 * w, 8 * w];
        let mut enc = Vec::new();
        let mut dec = Vec::new();
        for i in 0..4 {
            enc.push(Conv::new(
                vb.pp(format!("enc{i}")),
                ch[i],
                ch[i + 1],
                4,
                2,
                1,
                true,
            )?);
            dec.push(Deconv::new(
                vb.pp(format!("dec{i}")),
                ch[4 - i],
                ch[3 - i],
                4,
                2,
                1,
            )?);
        }
        Ok(Self {
            enc,
            enc_fc: Lin::new(vb.pp("enc_fc"), 8 * w * 16, 64, true)?,
            dec_fc: Lin::new(vb.pp("dec_fc"), 64, 8 * w * 16, true)?,
            dec,
            w,
        })
    }

    /// Shape description for the benchmark output.
    pub fn describe(&self, batch: usize) -> String {
        let w = self.w;
        format!(
            "VAE batch {batch}: x 3x64x64 -> conv k4s2p1 {w}-{}-{}-{} (lrelu 0.2) -> 4x4 -> linear {}->64 -> linear 64->{} -> \
             deconv k4s2p1 {}-{}-{}-3 (relu, tanh) -> MSE; AdamW lr 1e-4 wd 1e-5",
            2 * w,
            4 * w,
            8 * w,
            8 * w * 16,
            8 * w * 16,
            4 * w,
            2 * w,
            w
        )
    }

    /// The training loss for a batch `[n, 3, 64, 64]`.
    pub fn loss(&self, x: &Tensor) -> Result<Tensor> {
        let n = x.dim(0)?;
        let mut h = x.clone();
        for c in &self.enc {
            h = c.fwd_act(&h, SLOPE)?;
        }
        let z = self.enc_fc.fwd(&h.flatten_from(1)?)?;
        let mut h = relu(&self.dec_fc.fwd(&z)?)?.reshape((n, 8 * self.w, 4, 4))?;
        for (i, d) in self.dec.iter().enumerate() {
            h = if i == 3 {
                d.fwd_tanh(&h)?
            } else {
                d.fwd_act(&h, 0.0)?
            };
        }
        mse(&h, x)
    }
}

/// conv → BN → leaky ReLU.
struct Cbl {
    conv: Conv,
    bn: Bn,
}

impl Cbl {
    fn new(vb: VarBuilder, cin: usize, cout: usize, k: usize, s: usize, p: usize) -> Result<Self> {
        Ok(Self {
            conv: Conv::new(vb.pp("conv"), cin, cout, k, s, p, true)?,
            bn: Bn::new(vb.pp("bn"), cout, true)?,
        })
    }
    fn fwd(&self, x: &Tensor) -> Result<Tensor> {
        self.bn.fwd_act(&self.conv.fwd(x)?, SLOPE)
    }
}

/// The shared trunk of the attention net and the VAE encoder (tower.py):
/// dc1, dc1_, dc2, dc2_ → dc2_p residual, dc3, parallel dc3_ + dc3_p.
struct Trunk {
    dc1: Conv,
    dc1_: Conv,
    dc2: Cbl,
    dc2_: Cbl,
    dc2p: Cbl,
    dc3: Cbl,
    dc3_: Cbl,
    dc3p: Cbl,
}

impl Trunk {
    fn new(vb: VarBuilder, w: usize) -> Result<Self> {
        Ok(Self {
            dc1: Conv::new(vb.pp("dc1"), 3, w, 3, 2, 1, true)?,
            dc1_: Conv::new(vb.pp("dc1_"), w, w, 3, 1, 1, true)?,
            dc2: Cbl::new(vb.pp("dc2"), w, 2 * w, 3, 2, 1)?,
            dc2_: Cbl::new(vb.pp("dc2_"), 2 * w, 2 * w, 3, 1, 1)?,
            dc2p: Cbl::new(vb.pp("dc2p"), 2 * w, 2 * w, 3, 1, 1)?,
            dc3: Cbl::new(vb.pp("dc3"), 2 * w, 4 * w, 3, 2, 1)?,
            dc3_: Cbl::new(vb.pp("dc3_"), 4 * w, 4 * w, 3, 1, 1)?,
            dc3p: Cbl::new(vb.pp("dc3p"), 4 * w, 4 * w, 3, 1, 1)?,
        })
    }
    fn fwd(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.dc1.fwd_act(x, SLOPE)?;
        let h = self.dc1_.fwd_act(&h, SLOPE)?;
        let h2 = self.dc2.fwd(&h)?;
        let h2_ = self.dc2_.fwd(&h2)?;
        let h2pp = asor_kernels::add(&h2_, &self.dc2p.fwd(&h2_)?)?;
        let h3 = self.dc3.fwd(&h2pp)?;
        asor_kernels::add(&self.dc3_.fwd(&h3)?, &self.dc3p.fwd(&h3)?)
    }
}

/// Attention network (reduction_att.Encoder_text_tower), scaled: widths w..8w,
/// mask at input/8.
struct Attention {
    trunk: Trunk,
    dc4: Cbl,
    v0: Conv,
    v0_bn: Bn,
    v1: Conv,
    v1_bn: Bn,
    v2: Conv,
    t0: Lin,
    t0_bn: Bn,
    t1: Lin,
    mix_bn: Bn,
    mix: Conv,
    cls0: Lin,
    cls_bn: Bn,
    fc5: Lin,
    fc6: Lin,
}

impl Attention {
    fn new(vb: VarBuilder, w: usize, dz: usize) -> Result<Self> {
        let c4 = 8 * w;
        Ok(Self {
            trunk: Trunk::new(vb.pp("trunk"), w)?,
            dc4: Cbl::new(vb.pp("dc4"), 4 * w, c4, 3, 1, 1)?,
            v0: Conv::new(vb.pp("v0"), c4, c4, 1, 1, 0, false)?,
            v0_bn: Bn::new(vb.pp("v0_bn"), c4, false)?,
            v1: Conv::new(vb.pp("v1"), c4, dz, 1, 1, 0, false)?,
            v1_bn: Bn::new(vb.pp("v1_bn"), dz, false)?,
            v2: Conv::new(vb.pp("v2"), dz, dz, 1, 1, 0, true)?,
            t0: Lin::new(vb.pp("t0"), 13, dz, false)?,
            t0_bn: Bn::new(vb.pp("t0_bn"), dz, true)?,
            t1: Lin::new(vb.pp("t1"), dz, dz, true)?,
            mix_bn: Bn::new(vb.pp("mix_bn"), dz, false)?,
            mix: Conv::new(vb.pp("mix"), dz, 1, 1, 1, 0, true)?,
            cls0: Lin::new(vb.pp("cls0"), c4, 4 * w, false)?,
            cls_bn: Bn::new(vb.pp("cls_bn"), 4 * w, true)?,
            fc5: Lin::new(vb.pp("fc5"), 4 * w, 9, true)?,
            fc6: Lin::new(vb.pp("fc6"), 4 * w, 6, true)?,
        })
    }

    /// Returns (mask `[n, a·a]`, object logits, colour logits).
    fn fwd(&self, x: &Tensor, task: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        let h4 = self.dc4.fwd(&self.trunk.fwd(x)?)?;
        let (n, c4, a, _) = h4.dims4()?;
        let f = self.v0_bn.fwd_act(&self.v0.fwd(&h4)?, SLOPE)?;
        let f = self.v1_bn.fwd_act(&self.v1.fwd(&f)?, SLOPE)?;
        let f3 = self.v2.fwd(&f)?;
        let s = self.t0_bn.fwd_act(&self.t0.fwd(task)?, SLOPE)?;
        let s2 = self.t1.fwd(&s)?.unsqueeze(2)?.unsqueeze(3)?;
        let m3 = asor_kernels::tanh(&self.mix_bn.fwd(&f3.broadcast_add(&s2)?)?)?;
        let logit = self.mix.fwd(&m3)?.reshape((n, a * a))?;
        let m4 = candle_nn::ops::sigmoid(&logit)?;
        let m4 = (normalize(&(m4 - 0.5)?.relu()?)? * 100.0)?.clamp(0f32, 1f32)?;
        let feat = h4
            .reshape((n, c4, a * a))?
            .matmul(&m4.unsqueeze(2)?)?
            .squeeze(2)?;
        let c = self.cls_bn.fwd(&lrelu(&self.cls0.fwd(&feat)?)?)?;
        Ok((m4, self.fc5.fwd(&c)?, self.fc6.fwd(&c)?))
    }
}

/// VAE encoder (tower.Encoder), scaled.
struct Encoder {
    trunk: Trunk,
    dc4: Cbl,
    mean: Lin,
    var: Lin,
}

impl Encoder {
    fn new(vb: VarBuilder, w: usize, dz: usize, size: usize) -> Result<Self> {
        let flat = 8 * w * (size / 16) * (size / 16);
        Ok(Self {
            trunk: Trunk::new(vb.pp("trunk"), w)?,
            dc4: Cbl::new(vb.pp("dc4"), 4 * w, 8 * w, 3, 2, 1)?,
            mean: Lin::new(vb.pp("mean"), flat, dz, true)?,
            var: Lin::new(vb.pp("var"), flat, dz, true)?,
        })
    }
    /// Returns (z, mean, var) with `z = mean + exp(var) · noise`, as in the code.
    fn fwd(&self, x: &Tensor, noise: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        let h = self.dc4.fwd(&self.trunk.fwd(x)?)?.flatten_from(1)?;
        let mean = self.mean.fwd(&h)?;
        let var = self.var.fwd(&h)?.tanh()?;
        let z = (&mean + (var.exp()? * noise)?)?;
        Ok((z, mean, var))
    }
}

/// deconv → BN → ReLU.
struct Dbr {
    d: Deconv,
    bn: Bn,
}

impl Dbr {
    fn new(vb: VarBuilder, cin: usize, cout: usize, k: usize, s: usize, p: usize) -> Result<Self> {
        Ok(Self {
            d: Deconv::new(vb.pp("deconv"), cin, cout, k, s, p)?,
            bn: Bn::new(vb.pp("bn"), cout, true)?,
        })
    }
    fn fwd(&self, x: &Tensor) -> Result<Tensor> {
        self.bn.fwd_act(&self.d.fwd(x)?, 0.0)
    }
}

/// Generator (reduction_att.Generator), scaled, 6 output channels.
struct Generator {
    g1: Lin,
    g1_bn: Bn,
    ups: Vec<Dbr>,
    res: Vec<Dbr>,
    g4_: Dbr,
    g5: Deconv,
    w: usize,
    a: usize,
}

impl Generator {
    fn new(vb: VarBuilder, w: usize, dz: usize, size: usize) -> Result<Self> {
        let a = size / 16;
        let ch = [8 * w, 4 * w, 2 * w, w];
        let mut ups = Vec::new();
        let mut res = Vec::new();
        for i in 0..3 {
            ups.push(Dbr::new(
                vb.pp(format!("up{i}")),
                ch[i],
                ch[i + 1],
                2,
                2,
                0,
            )?);
        }
        for i in 0..2 {
            for j in 0..2 {
                res.push(Dbr::new(
                    vb.pp(format!("res{i}_{j}")),
                    ch[i + 1],
                    ch[i + 1],
                    3,
                    1,
                    1,
                )?);
            }
        }
        Ok(Self {
            g1: Lin::new(vb.pp("g1"), dz, 8 * w * a * a, true)?,
            g1_bn: Bn::new(vb.pp("g1_bn"), 8 * w * a * a, true)?,
            ups,
            res,
            g4_: Dbr::new(vb.pp("g4_"), w, w, 3, 1, 1)?,
            g5: Deconv::new(vb.pp("g5"), w, 6, 2, 2, 0)?,
            w,
            a,
        })
    }
    fn fwd(&self, z: &Tensor) -> Result<Tensor> {
        let n = z.dim(0)?;
        let h = self.g1_bn.fwd_act(&self.g1.fwd(&normalize(z)?)?, 0.0)?;
        let mut h = h.reshape((n, 8 * self.w, self.a, self.a))?;
        for i in 0..2 {
            h = self.ups[i].fwd(&h)?;
            h = asor_kernels::add(&h, &self.res[2 * i].fwd(&h)?)?;
            h = asor_kernels::add(&h, &self.res[2 * i + 1].fwd(&h)?)?;
        }
        let h = self.ups[2].fwd(&h)?;
        let h = self.g4_.fwd(&h)?;
        self.g5.fwd_tanh(&h)
    }
}

/// Discriminator (reduction_att.Discriminator), scaled; returns heads and h3.
struct Discriminator {
    dc1: Conv,
    dc2: Cbl,
    dc2_: Cbl,
    dc2p: Cbl,
    dc3: Cbl,
    dc3_: Cbl,
    dc3p: Cbl,
    dc4: Cbl,
    dc5: Lin,
    dc6: Lin,
}

impl Discriminator {
    fn new(vb: VarBuilder, w: usize, size: usize) -> Result<Self> {
        let flat = 8 * w * (size / 16) * (size / 16);
        Ok(Self {
            dc1: Conv::new(vb.pp("dc1"), 3, w, 4, 2, 1, true)?,
            dc2: Cbl::new(vb.pp("dc2"), w, 2 * w, 4, 2, 1)?,
            dc2_: Cbl::new(vb.pp("dc2_"), 2 * w, 2 * w, 3, 1, 1)?,
            dc2p: Cbl::new(vb.pp("dc2p"), 2 * w, 2 * w, 3, 1, 1)?,
            dc3: Cbl::new(vb.pp("dc3"), 2 * w, 4 * w, 4, 2, 1)?,
            dc3_: Cbl::new(vb.pp("dc3_"), 4 * w, 4 * w, 3, 1, 1)?,
            dc3p: Cbl::new(vb.pp("dc3p"), 4 * w, 4 * w, 3, 1, 1)?,
            dc4: Cbl::new(vb.pp("dc4"), 4 * w, 8 * w, 4, 2, 1)?,
            dc5: Lin::new(vb.pp("dc5"), flat, 9, true)?,
            dc6: Lin::new(vb.pp("dc6"), flat, 6, true)?,
        })
    }
    fn fwd(&self, x: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        let h = self.dc1.fwd_act(x, SLOPE)?;
        let h = self.dc2.fwd(&h)?;
        let h = asor_kernels::add(&h, &self.dc2_.fwd(&h)?)?;
        let h = asor_kernels::add(&h, &self.dc2p.fwd(&h)?)?;
        let h3 = self.dc3.fwd(&h)?;
        let h = asor_kernels::add(&h3, &self.dc3_.fwd(&h3)?)?;
        let h = asor_kernels::add(&h, &self.dc3p.fwd(&h)?)?;
        let h = self.dc4.fwd(&h)?.flatten_from(1)?;
        Ok((self.dc5.fwd(&h)?, self.dc6.fwd(&h)?, h3))
    }
}

/// LayerNorm with gradients (candle_nn's LayerNorm passes none), eps 1e-6.
struct Ln {
    g: Tensor,
    b: Tensor,
}

impl Ln {
    fn new(vb: VarBuilder, d: usize) -> Result<Self> {
        Ok(Self {
            g: vb.get_with_hints(d, "gamma", candle_nn::Init::Const(1.0))?,
            b: vb.get_with_hints(d, "beta", candle_nn::Init::Const(0.0))?,
        })
    }
    fn fwd(&self, x: &Tensor) -> Result<Tensor> {
        let mean = x.mean_keepdim(1)?;
        let xc = x.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(1)?;
        xc.broadcast_div(&(var + 1e-6)?.sqrt()?)?
            .broadcast_mul(&self.g)?
            .broadcast_add(&self.b)
    }
}

/// An LSTM cell: upward Linear with bias, lateral Linear without.
struct Lstm {
    up: Lin,
    lat: Lin,
    hd: usize,
}

impl Lstm {
    fn new(vb: VarBuilder, i: usize, hd: usize) -> Result<Self> {
        Ok(Self {
            up: Lin::new(vb.pp("up"), i, 4 * hd, true)?,
            lat: Lin::new(vb.pp("lat"), hd, 4 * hd, false)?,
            hd,
        })
    }
    fn step(&self, x: &Tensor, state: &(Tensor, Tensor)) -> Result<(Tensor, Tensor)> {
        let (h, c) = state;
        let gates = (self.up.fwd(x)? + self.lat.fwd(h)?)?;
        let hd = self.hd;
        let a = gates.narrow(1, 0, hd)?.tanh()?;
        let i = candle_nn::ops::sigmoid(&gates.narrow(1, hd, hd)?)?;
        let f = candle_nn::ops::sigmoid(&gates.narrow(1, 2 * hd, hd)?)?;
        let o = candle_nn::ops::sigmoid(&gates.narrow(1, 3 * hd, hd)?)?;
        let c = ((a * i)? + (f * c)?)?;
        let h = (o * c.tanh()?)?;
        Ok((h, c))
    }
}

/// Motor network (nf_mdn_rnn.RobotController): 3 LN-LSTMs with input skips
/// and an isotropic MDN head.
struct Mdn {
    ln: Vec<Ln>,
    l: Vec<Lstm>,
    mu: Lin,
    sigma: Lin,
    mixing: Lin,
    hd: usize,
    k: usize,
}

impl Mdn {
    fn new(vb: VarBuilder, inp: usize, hd: usize, k: usize) -> Result<Self> {
        Ok(Self {
            ln: vec![
                Ln::new(vb.pp("ln1"), inp)?,
                Ln::new(vb.pp("ln2"), inp + hd)?,
                Ln::new(vb.pp("ln3"), inp + hd)?,
            ],
            l: vec![
                Lstm::new(vb.pp("l1"), inp, hd)?,
                Lstm::new(vb.pp("l2"), inp + hd, hd)?,
                Lstm::new(vb.pp("l3"), inp + hd, hd)?,
            ],
            mu: Lin::new(vb.pp("mu"), 3 * hd, 7 * k, true)?,
            sigma: Lin::new(vb.pp("sigma"), 3 * hd, k, true)?,
            mixing: Lin::new(vb.pp("mixing"), 3 * hd, k, true)?,
            hd,
            k,
        })
    }
    fn zero_state(&self, b: usize, dev: &Device) -> Result<Vec<(Tensor, Tensor)>> {
        let z = Tensor::zeros((b, self.hd), DType::F32, dev)?;
        Ok(vec![(z.clone(), z.clone()); 3])
    }
    /// MDN negative log-likelihood of `y` `[b, 7]` for input `x` `[b, inp]`, advancing `state`.
    fn step_loss(&self, x: &Tensor, y: &Tensor, state: &mut [(Tensor, Tensor)]) -> Result<Tensor> {
        let b = x.dim(0)?;
        let xn = self.ln[0].fwd(x)?;
        state[0] = self.l[0].step(&xn, &state[0])?;
        let x1 = self.ln[1].fwd(&Tensor::cat(&[x, &state[0].0], 1)?)?;
        state[1] = self.l[1].step(&x1, &state[1])?;
        let x2 = self.ln[2].fwd(&Tensor::cat(&[x, &state[1].0], 1)?)?;
        state[2] = self.l[2].step(&x2, &state[2])?;
        let fh = Tensor::cat(&[&state[0].0, &state[1].0, &state[2].0], 1)?;
        let mu = self.mu.fwd(&fh)?.reshape((b, 7, self.k))?;
        // softplus, written stably: max(x, 0) + log(1 + exp(−|x|)).
        let s = self.sigma.fwd(&fh)?;
        let sigma = (s.relu()? + (s.abs()?.neg()?.exp()? + 1.0)?.log()?)?;
        let logits = self.mixing.fwd(&fh)?;
        let log_pi = logits.broadcast_sub(&logits.log_sum_exp(D::Minus1)?.unsqueeze(1)?)?;
        let d2 = mu.broadcast_sub(&y.unsqueeze(2)?)?.sqr()?.sum(1)?; // [b, k]
        let two_pi = 2.0 * std::f64::consts::PI;
        let ll = ((d2 * -0.5)?.div(&sigma.sqr()?)? + log_pi)?;
        let ll = (ll - ((sigma * two_pi)?.log()? * 3.5)?)?;
        ll.log_sum_exp(D::Minus1)?.neg()?.mean_all()
    }
}

/// The ASOR-EA-shaped step's networks.
pub struct Asor {
    att: Attention,
    enc: Encoder,
    gen_: Generator,
    dis: Discriminator,
    mdn: Mdn,
    /// Images per stream.
    pub per_stream: usize,
    /// Frames per sequence.
    pub seq: usize,
    w: usize,
    dz: usize,
    size: usize,
}

/// The five input streams of one batch, concatenated in the order
/// demo, demo+mix, empty+target, empty+target+mix, real clutter.
pub struct AsorBatch {
    x: Tensor,
    task13: Tensor,
    task17: Tensor,
    obj: Tensor,
    col: Tensor,
    zeros: Tensor,
    joints: Tensor,
    noise: Tensor,
}

impl Asor {
    /// Builds all five networks; `vb_net` holds everything but the discriminator.
    pub fn new(
        vb_net: VarBuilder,
        vb_dis: VarBuilder,
        w: usize,
        dz: usize,
        size: usize,
        per_stream: usize,
        seq: usize,
    ) -> Result<Self> {
        Ok(Self {
            att: Attention::new(vb_net.pp("att"), w, dz)?,
            enc: Encoder::new(vb_net.pp("enc"), w, dz, size)?,
            gen_: Generator::new(vb_net.pp("gen"), w, dz, size)?,
            dis: Discriminator::new(vb_dis.pp("dis"), w, size)?,
            mdn: Mdn::new(vb_net.pp("mdn"), 17 + dz, 100, 10)?,
            per_stream,
            seq,
            w,
            dz,
            size,
        })
    }

    /// Shape description for the benchmark output.
    pub fn describe(&self) -> String {
        let (w, s, n) = (self.w, self.size, self.per_stream);
        format!(
            "ASOR-EA step: 5 streams x {n} images ({} seqs x {} frames) of 3x{s}x{s}; widths {w}-{}-{}-{}, d_z {}; \
             attention trunk (k3 s2/s1, BN, lrelu; mask {}x{} bilinear-resized to {s}x{s}) on 5x{n}, \
             VAE encoder on the 5x{n} masked images, generator (k2s2 / k3s1p1 deconvs) -> 6x{s}x{s} on 5x{n}, \
             discriminator (k4s2p1 + k3s1p1 residuals, feature layer h3) on 5x{n} fakes + 2x{n} reals, \
             then again on detached fakes for its own loss; motor LN-LSTM-MDN (3x100, K=10) over 2 streams; \
             losses of seed-code sec. 3; AdamW lr 1e-5 wd 1e-5",
            n / self.seq,
            self.seq,
            2 * w,
            4 * w,
            8 * w,
            self.dz,
            s / 8,
            s / 8
        )
    }

    /// A batch of fixed shapes (the content does not matter for timing).
    pub fn batch(&self, dev: &Device) -> Result<AsorBatch> {
        let n = self.per_stream;
        let x = filled(-1.0, 1.0, (5 * n, 3, self.size, self.size), dev)?;
        let mut t13 = vec![0f32; n * 13];
        let mut t17 = vec![0f32; n * 17];
        let mut obj = vec![0u32; n];
        let mut col = vec![0u32; n];
        for i in 0..n {
            let seq = i / self.seq;
            let (o, c, t) = (seq % 8, seq % 5, seq % 4);
            t13[i * 13 + o] = 1.0;
            t13[i * 13 + 8 + c] = 1.0;
            t17[i * 17 + t] = 1.0;
            t17[i * 17 + 4 + o] = 1.0;
            t17[i * 17 + 12 + c] = 1.0;
            obj[i] = o as u32 + 1;
            col[i] = c as u32 + 1;
        }
        let t13 = Tensor::from_vec(t13, (n, 13), dev)?;
        let obj = Tensor::from_vec(obj, n, dev)?;
        let col = Tensor::from_vec(col, n, dev)?;
        Ok(AsorBatch {
            x,
            task13: Tensor::cat(&[&t13; 5], 0)?,
            task17: Tensor::from_vec(t17, (n, 17), dev)?,
            obj: Tensor::cat(&[&obj; 5], 0)?,
            col: Tensor::cat(&[&col; 5], 0)?,
            zeros: Tensor::zeros(5 * n, DType::U32, dev)?,
            joints: filled(0.0, 1.0, (n / self.seq, self.seq, 7), dev)?,
            noise: filled(-1.0, 1.0, (5 * n, self.dz), dev)?,
        })
    }

    fn mdn_loss(
        &self,
        z: &Tensor,
        b: &AsorBatch,
        state: &mut [(Tensor, Tensor)],
    ) -> Result<Tensor> {
        // z(t) (with the task code) predicts the command at t+1.
        let (s, t) = (self.per_stream / self.seq, self.seq);
        let z = z.reshape((s, t, self.dz))?;
        let task = b.task17.reshape((s, t, 17))?;
        let mut total = Tensor::zeros((), DType::F32, z.device())?;
        for step in 0..t - 1 {
            let x = Tensor::cat(&[&task.i((.., step))?, &z.i((.., step))?], 1)?;
            let y = b.joints.i((.., step + 1))?;
            total = (total + self.mdn.step_loss(&x, &y, state)?)?;
        }
        total / (t - 1) as f64
    }

    /// The two losses of one step: (everything-but-D loss, D loss).
    pub fn losses(&self, b: &AsorBatch) -> Result<(Tensor, Tensor)> {
        let n = self.per_stream;
        let s = self.size;
        let a = s / 8;
        let part = |t: &Tensor, i: usize| t.narrow(0, i * n, n);
        let (mask, a_obj, a_col) = self.att.fwd(&b.x, &b.task13)?;
        let up = resize(&mask.reshape((5 * n, a, a))?, s, s)?.unsqueeze(1)?;
        let g = b.x.broadcast_mul(&up)?;
        let (z, mean, var) = self.enc.fwd(&g, &b.noise)?;
        let out = self.gen_.fwd(&z)?;
        let rec = out.narrow(1, 0, 3)?;
        let rec_att = out.narrow(1, 3, 3)?;
        let x_demo = part(&b.x, 0)?;
        let x_empty = part(&b.x, 2)?;

        let l1_norm_att = (mask.sum_all()? / (5 * n * a * a) as f64)?;
        let att_cls = ((cross_entropy(&a_obj, &b.obj)? + cross_entropy(&a_col, &b.col)?)? / 2.0)?;
        let att_sim = (mse(&part(&g, 0)?, &part(&g, 1)?)? + mse(&part(&g, 2)?, &part(&g, 3)?)?)?;
        let normer = (s * s * 3 * 60) as f64;
        let kl = ((mean.sqr()? + (&var * 2.0)?.exp()?)? - (var * 2.0)?)?;
        // F.gaussian_kl_divergence(mean, ln_var) with ln_var = var as in the code's call.
        let kl = ((kl - 1.0)? * 0.5)?.sum_all()?;
        let l_prior = (kl / (25.0 * normer))?;
        let clean = Tensor::cat(&[&x_demo, &x_demo, &x_empty, &x_empty], 0)?;
        let rec_loss = mse(&rec.narrow(0, 0, 4 * n)?, &clean)?;
        let rec_att_loss = (mse(
            &rec_att.narrow(0, 0, 4 * n)?,
            &g.narrow(0, 0, 4 * n)?.detach(),
        )? * 100.0)?;

        let d_in = Tensor::cat(&[&rec, &x_demo, &x_empty], 0)?;
        let (d_obj, d_col, h3) = self.dis.fwd(&d_in)?;
        let h3_fake = h3.narrow(0, 0, 4 * n)?;
        let h3_real = Tensor::cat(
            &[
                &part(&h3, 5)?,
                &part(&h3, 5)?,
                &part(&h3, 6)?,
                &part(&h3, 6)?,
            ],
            0,
        )?;
        let feat = (mse(&h3_fake, &h3_real)? * 0.5)?; // 4 terms / 8
        let dis_loss = self.dis_loss(&d_obj, &d_col, b)?;

        let mut state = self.mdn.zero_state(n / self.seq, z.device())?;
        let robot = ((self.mdn_loss(&part(&z, 0)?, b, &mut state)?
            + self.mdn_loss(&part(&z, 1)?, b, &mut state)?)?
            / 2.0)?;

        let loss_enc =
            ((((l_prior * 10.0)? + (&feat * 10.0)?)? + (att_sim * 10.0)?)? + (l1_norm_att * 2.0)?)?;
        let loss_gen = (((feat * 2.0)? + (rec_loss * 200.0)?)? - dis_loss)?;
        let loss_net = ((((loss_enc + loss_gen)? + att_cls)? + (robot / 5.0)?)? + rec_att_loss)?;

        // The discriminator's own loss, on detached fakes.
        let d_in = Tensor::cat(&[&rec.detach(), &x_demo, &x_empty], 0)?;
        let (d_obj, d_col, _) = self.dis.fwd(&d_in)?;
        let loss_dis = self.dis_loss(&d_obj, &d_col, b)?;
        Ok((loss_net, loss_dis))
    }

    fn dis_loss(&self, d_obj: &Tensor, d_col: &Tensor, b: &AsorBatch) -> Result<Tensor> {
        let n = self.per_stream;
        let fake = ((cross_entropy(&d_obj.narrow(0, 0, 5 * n)?, &b.zeros)?
            + cross_entropy(&d_col.narrow(0, 0, 5 * n)?, &b.zeros)?)?
            / 2.0)?;
        let real_obj = cross_entropy(&d_obj.narrow(0, 5 * n, 2 * n)?, &b.obj.narrow(0, 0, 2 * n)?)?;
        let real_col = cross_entropy(&d_col.narrow(0, 5 * n, 2 * n)?, &b.col.narrow(0, 0, 2 * n)?)?;
        let real = ((real_obj + real_col)? / 2.0)?;
        (fake + (real * 10.0)?)? / n as f64
    }
}
