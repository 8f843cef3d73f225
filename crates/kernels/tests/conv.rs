//! Convolution kernels against candle's reference ops and finite differences.
//!
//! Tests never call `asor_kernels::set_enabled` (a process-wide switch) so they
//! can run in parallel: the reference is candle's `Tensor::conv2d` /
//! `conv_transpose2d` called directly.

use asor_kernels::{ConvCfg, conv_transpose2d, conv2d};
use candle_core::{D, DType, Device, Result, Tensor, Var};

/// Deterministic xorshift data in [-1, 1) so a failure reproduces.
fn rand_vec(seed: &mut u64, n: usize) -> Vec<f32> {
    (0..n)
        .map(|_| {
            *seed ^= *seed << 13;
            *seed ^= *seed >> 7;
            *seed ^= *seed << 17;
            ((*seed >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

fn rand_t(seed: &mut u64, shape: &[usize]) -> Result<Tensor> {
    let n = shape.iter().product();
    Tensor::from_vec(rand_vec(seed, n), shape, &Device::Cpu)
}

/// max |a − b| / max |b|.
fn rel_err(a: &Tensor, b: &Tensor) -> Result<f32> {
    assert_eq!(a.dims(), b.dims(), "shape mismatch");
    let diff = (a - b)?
        .abs()?
        .flatten_all()?
        .max(D::Minus1)?
        .to_scalar::<f32>()?;
    let scale = b.abs()?.flatten_all()?.max(D::Minus1)?.to_scalar::<f32>()?;
    Ok(diff / scale.max(1e-12))
}

#[derive(Debug, Clone, Copy)]
struct Case {
    transposed: bool,
    n: usize,
    c_in: usize,
    c_out: usize,
    h: usize,
    w: usize,
    k: usize,
    cfg: ConvCfg,
    bias: bool,
}

fn cfg(padding: usize, stride: usize, dilation: usize, output_padding: usize) -> ConvCfg {
    ConvCfg {
        padding,
        stride,
        dilation,
        output_padding,
    }
}

/// Every (kernel, stride, padding) the ASOR networks use, plus dilation and
/// output padding, over odd, non-square, batch-1 shapes.
fn cases() -> Vec<Case> {
    let conv = [
        (3, cfg(1, 1, 1, 0)),
        (3, cfg(1, 2, 1, 0)),
        (4, cfg(1, 2, 1, 0)),
        (1, cfg(0, 1, 1, 0)),
        (3, cfg(0, 1, 1, 0)),
        (3, cfg(2, 1, 2, 0)),
        (2, cfg(0, 2, 1, 0)),
        (5, cfg(2, 3, 1, 0)),
        (3, cfg(2, 2, 2, 0)),
        (4, cfg(0, 2, 1, 0)),
    ];
    let convt = [
        (2, cfg(0, 2, 1, 0)),
        (3, cfg(1, 1, 1, 0)),
        (4, cfg(1, 2, 1, 0)),
        (3, cfg(1, 2, 1, 1)),
        (3, cfg(2, 1, 2, 0)),
        (1, cfg(0, 1, 1, 0)),
        (3, cfg(2, 2, 2, 1)),
        (4, cfg(2, 2, 1, 1)),
    ];
    let shapes = [
        (1, 3, 5, 7, 9),
        (2, 4, 3, 8, 8),
        (3, 2, 6, 11, 6),
        (1, 1, 1, 5, 5),
        // Tall enough for the stacked (no-im2col) "same" convolution, with
        // per-sample GEMMs (17 × 16) and through a group buffer (16 × 9).
        (2, 3, 4, 17, 16),
        (3, 2, 3, 16, 9),
    ];
    let mut out = Vec::new();
    for (i, &(n, c_in, c_out, h, w)) in shapes.iter().enumerate() {
        for &(k, cfg) in &conv {
            out.push(Case {
                transposed: false,
                n,
                c_in,
                c_out,
                h,
                w,
                k,
                cfg,
                bias: i % 2 == 0,
            });
        }
        for &(k, cfg) in &convt {
            out.push(Case {
                transposed: true,
                n,
                c_in,
                c_out,
                h,
                w,
                k,
                cfg,
                bias: i % 2 == 1,
            });
        }
    }
    out
}

fn reference(c: &Case, x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    let y = if c.transposed {
        x.conv_transpose2d(
            w,
            c.cfg.padding,
            c.cfg.output_padding,
            c.cfg.stride,
            c.cfg.dilation,
        )?
    } else {
        x.conv2d(w, c.cfg.padding, c.cfg.stride, c.cfg.dilation, 1)?
    };
    match b {
        Some(b) => y.broadcast_add(&b.reshape((1, b.elem_count(), 1, 1))?),
        None => Ok(y),
    }
}

fn ours(c: &Case, x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    if c.transposed {
        conv_transpose2d(x, w, b, c.cfg)
    } else {
        conv2d(x, w, b, c.cfg)
    }
}

fn inputs(c: &Case, seed: &mut u64) -> Result<(Tensor, Tensor, Option<Tensor>)> {
    let x = rand_t(seed, &[c.n, c.c_in, c.h, c.w])?;
    let w = if c.transposed {
        rand_t(seed, &[c.c_in, c.c_out, c.k, c.k])?
    } else {
        rand_t(seed, &[c.c_out, c.c_in, c.k, c.k])?
    };
    let b = if c.bias {
        Some(rand_t(seed, &[c.c_out])?)
    } else {
        None
    };
    Ok((x, w, b))
}

#[test]
fn forward_matches_candle() -> Result<()> {
    let mut seed = 0x9E3779B97F4A7C15;
    for c in cases() {
        let (x, w, b) = inputs(&c, &mut seed)?;
        let r = reference(&c, &x, &w, b.as_ref())?;
        let o = ours(&c, &x, &w, b.as_ref())?;
        let e = rel_err(&o, &r)?;
        assert!(e < 1e-4, "{c:?}: forward rel err {e}");
    }
    Ok(())
}

/// Gradients of `L = Σ y ⊙ r` for a random upstream `r`, by each implementation.
fn grads(
    c: &Case,
    f: fn(&Case, &Tensor, &Tensor, Option<&Tensor>) -> Result<Tensor>,
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    r_seed: u64,
) -> Result<Vec<Tensor>> {
    let xv = Var::from_tensor(x)?;
    let wv = Var::from_tensor(w)?;
    let bv = b.map(Var::from_tensor).transpose()?;
    let y = f(
        c,
        xv.as_tensor(),
        wv.as_tensor(),
        bv.as_ref().map(|v| v.as_tensor()),
    )?;
    let mut s = r_seed;
    let r = rand_t(&mut s, y.dims())?;
    let loss = (y * r)?.sum_all()?;
    let g = loss.backward()?;
    let mut out = vec![
        g.get(xv.as_tensor()).cloned().expect("x grad"),
        g.get(wv.as_tensor()).cloned().expect("w grad"),
    ];
    if let Some(bv) = &bv {
        out.push(g.get(bv.as_tensor()).cloned().expect("b grad"));
    }
    Ok(out)
}

/// Candle's own backward fails (shape error) where the strided conv leaves
/// rows unused, e.g. k3 s2 p1 on an even size; those cases are covered by the
/// naive and finite-difference tests below, everything else is compared here.
#[test]
fn gradients_match_candle() -> Result<()> {
    let mut seed = 0x1234_5678_9abc_def1;
    let (mut compared, mut skipped) = (0, 0);
    for c in cases() {
        let (x, w, b) = inputs(&c, &mut seed)?;
        let Ok(g_ref) = grads(&c, reference, &x, &w, b.as_ref(), 77) else {
            skipped += 1;
            continue;
        };
        let g_ours = grads(&c, ours, &x, &w, b.as_ref(), 77)?;
        for (i, (a, r)) in g_ours.iter().zip(&g_ref).enumerate() {
            let e = rel_err(a, r)?;
            assert!(e < 1e-4, "{c:?}: grad #{i} (x, w, b) rel err {e}");
        }
        compared += 1;
    }
    assert!(
        compared > 3 * skipped,
        "only {compared} cases compared, {skipped} skipped"
    );
    Ok(())
}

/// Direct-loop f64 convolution: returns (y, dx, dw, db) for upstream `r`.
/// For a transposed convolution the loops run the scatter form.
#[allow(clippy::type_complexity)]
fn naive(
    c: &Case,
    x: &[f32],
    w: &[f32],
    b: Option<&[f32]>,
    r_of: &mut dyn FnMut(usize) -> Vec<f32>,
) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>, Vec<usize>) {
    let (s, p, d) = (
        c.cfg.stride as isize,
        c.cfg.padding as isize,
        c.cfg.dilation as isize,
    );
    let k = c.k as isize;
    let (h, wd) = (c.h as isize, c.w as isize);
    let (oh, ow) = if c.transposed {
        let f = |n: isize| (n - 1) * s - 2 * p + d * (k - 1) + c.cfg.output_padding as isize + 1;
        (f(h), f(wd))
    } else {
        let f = |n: isize| (n + 2 * p - d * (k - 1) - 1) / s + 1;
        (f(h), f(wd))
    };
    let shape = vec![c.n, c.c_out, oh as usize, ow as usize];
    let ylen = shape.iter().product();
    let r = r_of(ylen);
    let mut y = vec![0f64; ylen];
    let mut dx = vec![0f64; x.len()];
    let mut dw = vec![0f64; w.len()];
    let mut db = vec![0f64; c.c_out];
    let yi = |n: usize, o: usize, a: isize, bb: isize| {
        ((n * c.c_out + o) * oh as usize + a as usize) * ow as usize + bb as usize
    };
    let xi = |n: usize, ci: usize, a: isize, bb: isize| {
        ((n * c.c_in + ci) * c.h + a as usize) * c.w + bb as usize
    };
    for n in 0..c.n {
        for o in 0..c.c_out {
            for ci in 0..c.c_in {
                for i in 0..k {
                    for j in 0..k {
                        let wi = if c.transposed {
                            ((ci * c.c_out + o) * c.k + i as usize) * c.k + j as usize
                        } else {
                            ((o * c.c_in + ci) * c.k + i as usize) * c.k + j as usize
                        };
                        if c.transposed {
                            for a in 0..h {
                                for bb in 0..wd {
                                    let (ya, yb) = (a * s - p + i * d, bb * s - p + j * d);
                                    if ya < 0 || yb < 0 || ya >= oh || yb >= ow {
                                        continue;
                                    }
                                    let (yk, xk) = (yi(n, o, ya, yb), xi(n, ci, a, bb));
                                    y[yk] += x[xk] as f64 * w[wi] as f64;
                                    dx[xk] += r[yk] as f64 * w[wi] as f64;
                                    dw[wi] += r[yk] as f64 * x[xk] as f64;
                                }
                            }
                        } else {
                            for a in 0..oh {
                                for bb in 0..ow {
                                    let (xa, xb) = (a * s - p + i * d, bb * s - p + j * d);
                                    if xa < 0 || xb < 0 || xa >= h || xb >= wd {
                                        continue;
                                    }
                                    let (yk, xk) = (yi(n, o, a, bb), xi(n, ci, xa, xb));
                                    y[yk] += x[xk] as f64 * w[wi] as f64;
                                    dx[xk] += r[yk] as f64 * w[wi] as f64;
                                    dw[wi] += r[yk] as f64 * x[xk] as f64;
                                }
                            }
                        }
                    }
                }
            }
            for a in 0..oh {
                for bb in 0..ow {
                    let yk = yi(n, o, a, bb);
                    if let Some(b) = b {
                        y[yk] += b[o] as f64;
                    }
                    db[o] += r[yk] as f64;
                }
            }
        }
    }
    (y, dx, dw, db, shape)
}

fn rel_err_f64(a: &Tensor, b: &[f64]) -> Result<f64> {
    let a = a.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?;
    assert_eq!(a.len(), b.len(), "length mismatch");
    let diff = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max);
    let scale = b.iter().map(|v| v.abs()).fold(1e-12, f64::max);
    Ok(diff / scale)
}

/// Outputs and all gradients against direct loops in f64, on every case
/// (including those where candle's own backward fails).
#[test]
fn outputs_and_gradients_match_naive_loops() -> Result<()> {
    let mut seed = 0x0bad_cafe_1234_5678;
    for c in cases() {
        let (x, w, b) = inputs(&c, &mut seed)?;
        let xs = x.flatten_all()?.to_vec1::<f32>()?;
        let ws = w.flatten_all()?.to_vec1::<f32>()?;
        let bs = b.as_ref().map(|b| b.to_vec1::<f32>()).transpose()?;
        let mut r_seed = 31;
        let (y, dx, dw, db, shape) = naive(&c, &xs, &ws, bs.as_deref(), &mut |n| {
            rand_vec(&mut r_seed, n)
        });
        let o = ours(&c, &x, &w, b.as_ref())?;
        assert_eq!(o.dims(), shape.as_slice(), "{c:?}: output shape");
        let e = rel_err_f64(&o, &y)?;
        assert!(e < 1e-4, "{c:?}: forward vs naive rel err {e}");
        let g = grads(&c, ours, &x, &w, b.as_ref(), 31)?;
        let mut want = vec![dx, dw];
        if b.is_some() {
            want.push(db);
        }
        for (i, (got, want)) in g.iter().zip(&want).enumerate() {
            let e = rel_err_f64(got, want)?;
            assert!(e < 1e-4, "{c:?}: grad #{i} (x, w, b) vs naive rel err {e}");
        }
    }
    Ok(())
}

/// `Σ y ⊙ r` in f64.
fn loss_f64(y: &Tensor, r: &Tensor) -> Result<f64> {
    (y.to_dtype(DType::F64)? * r.to_dtype(DType::F64)?)?
        .sum_all()?
        .to_scalar::<f64>()
}

/// Directional finite differences of our op alone: for a random direction `v`
/// of each argument, (L(a + εv) − L(a − εv)) / 2ε must equal ⟨∇L, v⟩. The op
/// is linear in each argument, so the central difference is exact up to f32
/// rounding and a tight tolerance still holds.
#[test]
fn gradients_match_finite_differences() -> Result<()> {
    let mut seed = 0xdead_beef_cafe_f00d;
    for c in cases() {
        let (x, w, b) = inputs(&c, &mut seed)?;
        let g = grads(&c, ours, &x, &w, b.as_ref(), 99)?;
        let y0 = ours(&c, &x, &w, b.as_ref())?;
        let mut s = 99;
        let r = rand_t(&mut s, y0.dims())?;
        let mut args = vec![x.clone(), w.clone()];
        args.extend(b.clone());
        for i in 0..args.len() {
            let v = rand_t(&mut seed, args[i].dims())?;
            let eps = 0.5;
            let eval = |sign: f64| -> Result<f64> {
                let mut a = args.clone();
                a[i] = (&args[i] + (&v * (sign * eps))?)?;
                let y = ours(&c, &a[0], &a[1], a.get(2))?;
                loss_f64(&y, &r)
            };
            let fd = (eval(1.0)? - eval(-1.0)?) / (2.0 * eps);
            let an = loss_f64(&g[i], &v)?;
            let scale = an.abs().max(fd.abs()).max(1e-3);
            assert!(
                (fd - an).abs() / scale < 1e-4,
                "{c:?}: arg #{i} fd {fd} vs analytic {an}"
            );
        }
    }
    Ok(())
}

#[test]
fn non_contiguous_and_fallback_paths_agree() -> Result<()> {
    let mut seed = 42;
    // A width-height transposed view is not contiguous.
    let x = rand_t(&mut seed, &[2, 3, 9, 7])?.transpose(2, 3)?;
    let w = rand_t(&mut seed, &[4, 3, 3, 3])?;
    let b = rand_t(&mut seed, &[4])?;
    let c = ConvCfg::new(1, 2);
    let fast = conv2d(&x, &w, Some(&b), c)?;
    // f64 tensors take candle's own path.
    let slow = conv2d(
        &x.to_dtype(DType::F64)?,
        &w.to_dtype(DType::F64)?,
        Some(&b.to_dtype(DType::F64)?),
        c,
    )?;
    assert!(rel_err(&fast, &slow.to_dtype(DType::F32)?)? < 1e-5);
    let wt = rand_t(&mut seed, &[3, 5, 4, 4])?;
    let fast = conv_transpose2d(&x, &wt, None, c)?;
    let slow = conv_transpose2d(&x.to_dtype(DType::F64)?, &wt.to_dtype(DType::F64)?, None, c)?;
    assert!(rel_err(&fast, &slow.to_dtype(DType::F32)?)? < 1e-5);
    Ok(())
}

#[test]
fn modules_share_candle_nn_weights() -> Result<()> {
    use candle_core::Module;
    let vm = candle_nn::VarMap::new();
    let vb = candle_nn::VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let c = ConvCfg::new(1, 2);
    let ours = asor_kernels::Conv2d::new(3, 8, 4, c, vb.pp("enc"))?;
    let ours_t = asor_kernels::ConvTranspose2d::new(8, 3, 4, c, vb.pp("dec"))?;
    // Same names: candle_nn's builders find the variables we created.
    let cfg = candle_nn::Conv2dConfig {
        padding: 1,
        stride: 2,
        ..Default::default()
    };
    let theirs = candle_nn::conv2d(3, 8, 4, cfg, vb.pp("enc"))?;
    let cfg_t = candle_nn::ConvTranspose2dConfig {
        padding: 1,
        stride: 2,
        ..Default::default()
    };
    let theirs_t = candle_nn::conv_transpose2d(8, 3, 4, cfg_t, vb.pp("dec"))?;
    assert_eq!(vm.all_vars().len(), 4);
    let mut seed = 5;
    let x = rand_t(&mut seed, &[2, 3, 16, 12])?;
    let (a, b) = (ours.forward(&x)?, theirs.forward(&x)?);
    assert!(rel_err(&a, &b)? < 1e-4);
    let (a, b) = (ours_t.forward(&a)?, theirs_t.forward(&b)?);
    assert_eq!(a.dims(), &[2, 3, 16, 12]);
    assert!(rel_err(&a, &b)? < 1e-4);
    Ok(())
}

#[test]
fn bad_shapes_are_errors_not_panics() -> Result<()> {
    let x = Tensor::zeros((1, 3, 4, 4), DType::F32, &Device::Cpu)?;
    let w = Tensor::zeros((2, 5, 3, 3), DType::F32, &Device::Cpu)?;
    assert!(conv2d(&x, &w, None, ConvCfg::default()).is_err());
    let w = Tensor::zeros((2, 3, 7, 7), DType::F32, &Device::Cpu)?;
    assert!(conv2d(&x, &w, None, ConvCfg::default()).is_err());
    let wt = Tensor::zeros((3, 2, 3, 3), DType::F32, &Device::Cpu)?;
    let bad = ConvCfg {
        output_padding: 2,
        ..ConvCfg::new(1, 2)
    };
    assert!(conv_transpose2d(&x, &wt, None, bad).is_err());
    Ok(())
}

/// The fused conv + leaky ReLU ops against the two separate (tested) ops,
/// forward and all gradients, including ReLU (slope 0) and batch 1.
#[test]
fn fused_activation_matches_separate_ops() -> Result<()> {
    let mut seed = 0x5eed_f00d_0123_4567;
    for (i, c) in cases().into_iter().enumerate().filter(|(i, _)| i % 3 == 0) {
        let slope = if i % 2 == 0 { 0.2 } else { 0.0 };
        let (x, w, b) = inputs(&c, &mut seed)?;
        let fused = move |c: &Case, x: &Tensor, w: &Tensor, b: Option<&Tensor>| {
            if c.transposed {
                asor_kernels::conv_transpose2d_act(x, w, b, c.cfg, Some(slope))
            } else {
                asor_kernels::conv2d_act(x, w, b, c.cfg, Some(slope))
            }
        };
        let sep = move |c: &Case, x: &Tensor, w: &Tensor, b: Option<&Tensor>| {
            asor_kernels::leaky_relu(&ours(c, x, w, b)?, slope)
        };
        let e = rel_err(
            &fused(&c, &x, &w, b.as_ref())?,
            &sep(&c, &x, &w, b.as_ref())?,
        )?;
        assert!(e < 1e-6, "{c:?}: fused forward rel err {e}");
        let g_f = grads_with(&c, &fused, &x, &w, b.as_ref(), 5)?;
        let g_s = grads_with(&c, &sep, &x, &w, b.as_ref(), 5)?;
        for (k, (a, r)) in g_f.iter().zip(&g_s).enumerate() {
            let e = rel_err(a, r)?;
            assert!(e < 1e-5, "{c:?} slope {slope}: fused grad #{k} rel err {e}");
        }
    }
    Ok(())
}

#[test]
fn fused_tanh_matches_separate_ops() -> Result<()> {
    let mut seed = 0x7a4_1234;
    for c in cases().into_iter().skip(1).step_by(3) {
        let (x, w, b) = inputs(&c, &mut seed)?;
        let fused = |c: &Case, x: &Tensor, w: &Tensor, b: Option<&Tensor>| {
            if c.transposed {
                asor_kernels::conv_transpose2d_tanh(x, w, b, c.cfg)
            } else {
                asor_kernels::conv2d_tanh(x, w, b, c.cfg)
            }
        };
        // Forward: against candle's own convolution and tanh.
        let e = rel_err(
            &fused(&c, &x, &w, b.as_ref())?,
            &reference(&c, &x, &w, b.as_ref())?.tanh()?,
        )?;
        assert!(e < 1e-4, "{c:?}: fused tanh forward rel err {e}");
        // Gradients: against the separate ops, candle's tanh and its backward
        // after this crate's convolution (candle's own convolution backward
        // fails on some of these cases; the conv gradients themselves are
        // checked against naive loops and finite differences above).
        let sep = |c: &Case, x: &Tensor, w: &Tensor, b: Option<&Tensor>| ours(c, x, w, b)?.tanh();
        let g_f = grads_with(&c, &fused, &x, &w, b.as_ref(), 5)?;
        let g_s = grads_with(&c, &sep, &x, &w, b.as_ref(), 5)?;
        for (k, (a, r)) in g_f.iter().zip(&g_s).enumerate() {
            let e = rel_err(a, r)?;
            assert!(e < 1e-4, "{c:?}: fused tanh grad #{k} rel err {e}");
        }
    }
    Ok(())
}

type ConvFn = dyn Fn(&Case, &Tensor, &Tensor, Option<&Tensor>) -> Result<Tensor>;

/// Like `grads`, for any closure, and with `x` a plain tensor when `x_is_var`
/// is false so the skipped-input-gradient path is covered too.
fn grads_with(
    c: &Case,
    f: &ConvFn,
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    r_seed: u64,
) -> Result<Vec<Tensor>> {
    let xv = Var::from_tensor(x)?;
    let wv = Var::from_tensor(w)?;
    let bv = b.map(Var::from_tensor).transpose()?;
    let y = f(
        c,
        xv.as_tensor(),
        wv.as_tensor(),
        bv.as_ref().map(|v| v.as_tensor()),
    )?;
    let mut s = r_seed;
    let r = rand_t(&mut s, y.dims())?;
    let g = (y * r)?.sum_all()?.backward()?;
    let mut out = vec![
        g.get(xv.as_tensor()).cloned().expect("x grad"),
        g.get(wv.as_tensor()).cloned().expect("w grad"),
    ];
    if let Some(bv) = &bv {
        out.push(g.get(bv.as_tensor()).cloned().expect("b grad"));
    }
    Ok(out)
}

/// With a plain-tensor input (the network's image), no input gradient is
/// produced and the weight gradient is unchanged.
#[test]
fn input_gradient_is_skipped_for_constant_inputs() -> Result<()> {
    let mut seed = 99;
    for c in cases().into_iter().step_by(5) {
        let (x, w, b) = inputs(&c, &mut seed)?;
        let full = grads(&c, ours, &x, &w, b.as_ref(), 3)?;
        let wv = Var::from_tensor(&w)?;
        let y = ours(&c, &x, wv.as_tensor(), b.as_ref())?;
        let mut s = 3;
        let r = rand_t(&mut s, y.dims())?;
        let g = (y * r)?.sum_all()?.backward()?;
        assert!(g.get(&x).is_none());
        let e = rel_err(g.get(wv.as_tensor()).expect("w grad"), &full[1])?;
        assert!(
            e < 1e-6,
            "{c:?}: weight grad without input grad rel err {e}"
        );
    }
    Ok(())
}

/// Batches large enough that every pass cuts them into several groups of
/// unequal size (up to 8 groups, several per thread in the weight-gradient
/// passes, which accumulate across a thread's groups), for a conv and a
/// transposed conv in each of the strides the networks use; outputs of
/// 16 × 16 and up, so the groups' GEMMs run one per sample.
#[test]
fn batches_cut_into_many_groups_match_candle() -> Result<()> {
    let mut seed = 0x005e_ed0f_9a11_u64;
    let mut cases = Vec::new();
    for (transposed, k, cfg) in [
        (false, 3, cfg(1, 1, 1, 0)),
        // Not a stacked "same" conv (dilated): im2col with per-sample GEMMs.
        (false, 3, cfg(2, 1, 2, 0)),
        (false, 4, cfg(1, 2, 1, 0)),
        (true, 3, cfg(1, 1, 1, 0)),
        (true, 2, cfg(0, 2, 1, 0)),
    ] {
        for n in [13, 7] {
            cases.push(Case {
                transposed,
                n,
                c_in: 16,
                c_out: 8,
                h: 32,
                w: 30,
                k,
                cfg,
                bias: n == 13,
            });
        }
    }
    for c in cases {
        let (x, w, b) = inputs(&c, &mut seed)?;
        let e = rel_err(
            &ours(&c, &x, &w, b.as_ref())?,
            &reference(&c, &x, &w, b.as_ref())?,
        )?;
        assert!(e < 1e-4, "{c:?}: forward rel err {e}");
        let g_ref = grads(&c, reference, &x, &w, b.as_ref(), 91)?;
        let g_ours = grads(&c, ours, &x, &w, b.as_ref(), 91)?;
        for (i, (a, r)) in g_ours.iter().zip(&g_ref).enumerate() {
            let e = rel_err(a, r)?;
            assert!(e < 1e-4, "{c:?}: grad #{i} (x, w, b) rel err {e}");
        }
    }
    Ok(())
}
