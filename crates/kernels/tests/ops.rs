//! Fused ops and the fused optimizer against candle compositions and finite differences.

use asor_kernels::{add, batch_norm, batch_norm_act_stats, leaky_relu, mse, tanh};
use candle_core::{D, DType, Device, Result, Tensor, Var};
use candle_nn::Optimizer;

fn rand_t(seed: &mut u64, shape: &[usize]) -> Result<Tensor> {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n)
        .map(|_| {
            *seed ^= *seed << 13;
            *seed ^= *seed >> 7;
            *seed ^= *seed << 17;
            ((*seed >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu)
}

fn rel_err(a: &Tensor, b: &Tensor) -> Result<f32> {
    assert_eq!(a.dims(), b.dims());
    let d = (a - b)?
        .abs()?
        .flatten_all()?
        .max(D::Minus1)?
        .to_scalar::<f32>()?;
    let s = b.abs()?.flatten_all()?.max(D::Minus1)?.to_scalar::<f32>()?;
    Ok(d / s.max(1e-12))
}

/// Candle-op batch norm (training statistics), the reference.
fn bn_ref(x: &Tensor, g: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
    let dims = x.dims().to_vec();
    let (n, c) = (dims[0], dims[1]);
    let x3 = x.reshape((n, c, ()))?;
    let mean = x3.mean_keepdim(2)?.mean_keepdim(0)?;
    let xc = x3.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(2)?.mean_keepdim(0)?;
    let y = xc.broadcast_div(&(var + eps)?.sqrt()?)?;
    y.broadcast_mul(&g.reshape((1, c, 1))?)?
        .broadcast_add(&b.reshape((1, c, 1))?)?
        .reshape(dims)
}

type Op = dyn Fn(&[Tensor]) -> Result<Tensor>;

/// Value and gradients of Σ f(args) ⊙ r.
fn value_grads(f: &Op, args: &[Tensor], r: &Tensor) -> Result<(f64, Vec<Tensor>)> {
    let vars: Vec<Var> = args.iter().map(Var::from_tensor).collect::<Result<_>>()?;
    let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let loss = (f(&ts)? * r)?.sum_all()?;
    let g = loss.backward()?;
    let grads = ts
        .iter()
        .map(|t| g.get(t).cloned().expect("grad"))
        .collect();
    Ok((loss.to_dtype(DType::F64)?.to_scalar::<f64>()?, grads))
}

/// Ours vs the reference (1e-4 relative) and directional finite differences.
fn check(ours: &Op, reference: &Op, args: &[Tensor], seed: &mut u64, fd_tol: f64) -> Result<()> {
    let y = ours(args)?;
    assert!(rel_err(&y, &reference(args)?)? < 1e-4, "forward");
    let r = rand_t(seed, y.dims())?;
    let (_, g) = value_grads(ours, args, &r)?;
    let (_, g_ref) = value_grads(reference, args, &r)?;
    for (i, (a, b)) in g.iter().zip(&g_ref).enumerate() {
        let e = rel_err(a, b)?;
        assert!(e < 1e-4, "grad #{i} rel err {e}");
    }
    for i in 0..args.len() {
        let v = rand_t(seed, args[i].dims())?;
        let eps = 1e-2;
        let at = |s: f64| -> Result<f64> {
            let mut a = args.to_vec();
            a[i] = (&args[i] + (&v * s)?)?;
            (ours(&a)?.to_dtype(DType::F64)? * r.to_dtype(DType::F64)?)?
                .sum_all()?
                .to_scalar::<f64>()
        };
        let fd = (at(eps)? - at(-eps)?) / (2.0 * eps);
        let an = (g[i].to_dtype(DType::F64)? * v.to_dtype(DType::F64)?)?
            .sum_all()?
            .to_scalar::<f64>()?;
        let scale = fd.abs().max(an.abs()).max(1e-2);
        assert!(
            (fd - an).abs() / scale < fd_tol,
            "arg #{i} of {:?}: fd {fd} vs analytic {an}",
            args[i].dims()
        );
    }
    Ok(())
}

#[test]
fn leaky_relu_matches_candle() -> Result<()> {
    let mut seed = 7;
    for (shape, slope) in [
        (vec![3, 5, 7, 2], 0.2),
        (vec![40_000], 0.0),
        (vec![1, 1], 0.2),
    ] {
        // Keep inputs away from the kink: a central difference straddling it
        // is off by up to (1 − slope)·|v·r| per element.
        let x = rand_t(&mut seed, &shape)?;
        let x = (&x + (x.ge(0f32)?.to_dtype(DType::F32)? - 0.5)?.affine(0.2, 0.0)?)?;
        let ours = move |a: &[Tensor]| leaky_relu(&a[0], slope);
        let reference = move |a: &[Tensor]| candle_nn::ops::leaky_relu(&a[0], slope);
        // Piecewise linear: the central difference is exact away from 0.
        check(&ours, &reference, &[x], &mut seed, 1e-2)?;
    }
    Ok(())
}

#[test]
fn tanh_matches_candle() -> Result<()> {
    let mut seed = 17;
    for shape in [vec![3, 5, 7, 2], vec![70_001], vec![1]] {
        let x = (rand_t(&mut seed, &shape)? * 2.5)?;
        let ours = |a: &[Tensor]| tanh(&a[0]);
        let reference = |a: &[Tensor]| a[0].tanh();
        check(&ours, &reference, &[x], &mut seed, 2e-2)?;
    }
    Ok(())
}

#[test]
fn mse_matches_candle() -> Result<()> {
    let mut seed = 19;
    for shape in [vec![4, 3, 5, 7], vec![50_003], vec![1, 1]] {
        let a = rand_t(&mut seed, &shape)?;
        let b = rand_t(&mut seed, &shape)?;
        let ours = |t: &[Tensor]| mse(&t[0], &t[1]);
        let reference = |t: &[Tensor]| (&t[0] - &t[1])?.sqr()?.mean_all();
        check(&ours, &reference, &[a, b], &mut seed, 2e-2)?;
    }
    // A constant second operand (the data) gets no gradient and changes nothing.
    let a = Var::from_tensor(&rand_t(&mut seed, &[2, 3, 4])?)?;
    let b = rand_t(&mut seed, &[2, 3, 4])?;
    let g = (mse(a.as_tensor(), &b)? * 3.0)?.backward()?;
    let want = ((a.as_tensor() - &b)? * (6.0 / 24.0))?;
    assert!(rel_err(g.get(a.as_tensor()).expect("grad"), &want)? < 1e-6);
    assert!(g.get(&b).is_none());
    // Shapes that differ are candle's error, not a panic.
    assert!(mse(a.as_tensor(), &rand_t(&mut seed, &[2, 3, 5])?).is_err());
    Ok(())
}

#[test]
fn add_matches_candle() -> Result<()> {
    let mut seed = 23;
    for shape in [vec![4, 3, 5, 7], vec![90_001]] {
        let a = rand_t(&mut seed, &shape)?;
        let b = rand_t(&mut seed, &shape)?;
        let ours = |t: &[Tensor]| add(&t[0], &t[1]);
        let reference = |t: &[Tensor]| &t[0] + &t[1];
        check(&ours, &reference, &[a, b], &mut seed, 1e-2)?;
    }
    // A residual: x feeds both operands, so its gradient is accumulated twice.
    let x = Var::from_tensor(&rand_t(&mut seed, &[3, 4])?)?;
    let y = add(x.as_tensor(), &(x.as_tensor() * 2.0)?)?;
    let g = y.sum_all()?.backward()?;
    let gx = g.get(x.as_tensor()).expect("grad");
    assert!(rel_err(gx, &(gx.ones_like()? * 3.0)?)? < 1e-6);
    Ok(())
}

#[test]
fn batch_norm_reports_its_batch_statistics() -> Result<()> {
    let mut seed = 29;
    for shape in [vec![4, 3, 5, 7], vec![6, 9]] {
        let c = shape[1];
        let x = ((rand_t(&mut seed, &shape)? * 3.0)? + 0.7)?;
        let g = rand_t(&mut seed, &[c])?;
        let b = rand_t(&mut seed, &[c])?;
        let (y, stats) = batch_norm_act_stats(&x, &g, &b, 2e-5, Some(0.2))?;
        let stats = stats.expect("the fused op reports its statistics");
        let n = shape[0];
        let x3 = x.reshape((n, c, ()))?;
        let count = x3.dim(2)? * n;
        assert_eq!(stats.count, count);
        let mean = x3.mean_keepdim(2)?.mean_keepdim(0)?;
        let var = x3
            .broadcast_sub(&mean)?
            .sqr()?
            .mean_keepdim(2)?
            .mean_keepdim(0)?;
        let want_mean = mean.flatten_all()?;
        let want_var = var.flatten_all()?;
        assert!(
            rel_err(
                &Tensor::new(stats.mean.as_slice(), &Device::Cpu)?,
                &want_mean
            )? < 1e-5
        );
        assert!(rel_err(&Tensor::new(stats.var.as_slice(), &Device::Cpu)?, &want_var)? < 1e-4);
        // And the output is the plain fused batch norm's.
        let plain = asor_kernels::batch_norm_act(&x, &g, &b, 2e-5, Some(0.2))?;
        assert!(rel_err(&y, &plain)? < 1e-7);
    }
    Ok(())
}

#[test]
fn batch_norm_matches_candle() -> Result<()> {
    let mut seed = 11;
    for shape in [
        vec![4, 3, 5, 7],
        vec![1, 2, 3, 3],
        vec![6, 9],
        vec![2, 5, 1, 1],
    ] {
        let c = shape[1];
        let x = (rand_t(&mut seed, &shape)? * 3.0)?;
        let g = rand_t(&mut seed, &[c])?;
        let b = rand_t(&mut seed, &[c])?;
        let ours = |a: &[Tensor]| batch_norm(&a[0], &a[1], &a[2], 2e-5);
        let reference = |a: &[Tensor]| bn_ref(&a[0], &a[1], &a[2], 2e-5);
        check(&ours, &reference, &[x, g, b], &mut seed, 2e-2)?;
    }
    Ok(())
}

#[test]
fn fused_adamw_matches_candle_nn() -> Result<()> {
    let mut seed = 3;
    let init = [rand_t(&mut seed, &[3, 4])?, rand_t(&mut seed, &[70_000])?];
    let params = candle_nn::ParamsAdamW {
        lr: 1e-2,
        beta1: 0.9,
        beta2: 0.99,
        eps: 1e-8,
        weight_decay: 0.05,
    };
    let ours_v: Vec<Var> = init.iter().map(Var::from_tensor).collect::<Result<_>>()?;
    let ref_v: Vec<Var> = init.iter().map(Var::from_tensor).collect::<Result<_>>()?;
    let mut ours = asor_kernels::AdamW::new(ours_v.clone(), params.clone())?;
    let mut reference = candle_nn::AdamW::new(ref_v.clone(), params)?;
    let targets = [rand_t(&mut seed, &[3, 4])?, rand_t(&mut seed, &[70_000])?];
    for _ in 0..5 {
        let loss = |vs: &[Var]| -> Result<Tensor> {
            let a = (vs[0].as_tensor() - &targets[0])?.sqr()?.sum_all()?;
            let b = (vs[1].as_tensor() - &targets[1])?.powf(4.0)?.sum_all()?;
            a + b
        };
        ours.step(&loss(&ours_v)?.backward()?)?;
        reference.step(&loss(&ref_v)?.backward()?)?;
    }
    for ((a, b), x0) in ours_v.iter().zip(&ref_v).zip(&init) {
        let e = rel_err(a.as_tensor(), b.as_tensor())?;
        assert!(e < 1e-5, "adamw params differ: {e}");
        // The weights really moved, so agreement is not trivial.
        assert!(rel_err(a.as_tensor(), x0)? > 1e-3);
    }
    Ok(())
}

#[test]
fn fused_batch_norm_act_matches_separate_ops() -> Result<()> {
    let mut seed = 21;
    for (shape, slope) in [
        (vec![4, 3, 5, 7], 0.2),
        (vec![3, 6], 0.0),
        (vec![1, 2, 4, 4], 0.2),
        (vec![40, 37], 0.0),
        (vec![5, 7, 9, 11], 0.2),
    ] {
        let c = shape[1];
        let args = [
            rand_t(&mut seed, &shape)?,
            rand_t(&mut seed, &[c])?,
            rand_t(&mut seed, &[c])?,
        ];
        let fused = move |a: &[Tensor]| {
            asor_kernels::batch_norm_act(&a[0], &a[1], &a[2], 2e-5, Some(slope))
        };
        let sep = move |a: &[Tensor]| leaky_relu(&batch_norm(&a[0], &a[1], &a[2], 2e-5)?, slope);
        assert!(rel_err(&fused(&args)?, &sep(&args)?)? < 1e-6);
        let r = rand_t(&mut seed, &shape)?;
        let (_, gf) = value_grads(&fused, &args, &r)?;
        let (_, gs) = value_grads(&sep, &args, &r)?;
        for (i, (a, b)) in gf.iter().zip(&gs).enumerate() {
            let e = rel_err(a, b)?;
            assert!(e < 1e-5, "{shape:?}: fused bn grad #{i} rel err {e}");
        }
        // And against candle's own ops (values and gradients; finite
        // differences are unreliable across the activation's kink).
        let reference = move |a: &[Tensor]| {
            candle_nn::ops::leaky_relu(&bn_ref(&a[0], &a[1], &a[2], 2e-5)?, slope)
        };
        assert!(rel_err(&fused(&args)?, &reference(&args)?)? < 1e-4);
        let (_, gc) = value_grads(&reference, &args, &r)?;
        for (i, (a, b)) in gf.iter().zip(&gc).enumerate() {
            let e = rel_err(a, b)?;
            assert!(
                e < 1e-4,
                "{shape:?}: fused bn grad #{i} vs candle rel err {e}"
            );
        }
    }
    Ok(())
}
