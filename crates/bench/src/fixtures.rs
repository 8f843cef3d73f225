//! The kernels' own benchmark fixture, the small VAE of the kernels issue
//! (no network of the model: those come from `asor-model`, see `real.rs`).
//! `bench/torch_step.py --net vae` builds the same network in PyTorch.

use asor_kernels::{Conv2d, ConvCfg, ConvTranspose2d, leaky_relu};
use candle_core::{Device, Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder};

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

const SLOPE: f64 = 0.2;

/// A convolution (asor-kernels counts its FLOPs).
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
    /// Convolution with a fused leaky ReLU.
    fn fwd_act(&self, x: &Tensor, slope: f64) -> Result<Tensor> {
        self.0.forward_act(x, slope)
    }
}

/// A transposed convolution (asor-kernels counts its FLOPs).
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
    /// Transposed convolution with a fused leaky ReLU.
    fn fwd_act(&self, x: &Tensor, slope: f64) -> Result<Tensor> {
        self.0.forward_act(x, slope)
    }
    /// Transposed convolution with a fused tanh.
    fn fwd_tanh(&self, x: &Tensor) -> Result<Tensor> {
        self.0.forward_tanh(x)
    }
}

/// A linear layer.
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
        self.0.forward(x)
    }
}

fn relu(x: &Tensor) -> Result<Tensor> {
    leaky_relu(x, 0.0)
}

fn mse(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    asor_kernels::mse(a, b)
}

/// Mean softmax cross-entropy of `[n, k]` logits against u32 labels (written
/// out because candle_nn's softmax passes no gradient).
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
