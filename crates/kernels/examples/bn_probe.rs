//! Batch-norm throughput on the ASOR-EA step's shapes:
//! `cargo run --release -p asor-kernels --example bn_probe`.

use std::time::Instant;

use candle_core::{Device, Result, Tensor, Var};

/// Values spread over `[-1, 1)` (the golden-ratio sequence): timing inputs
/// drawn from no generator.
fn filled(shape: &[usize], dev: &Device) -> Result<Tensor> {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n)
        .map(|i| (2.0 * (i as f64 * 0.618_033_988_749_895).fract() - 1.0) as f32)
        .collect();
    Tensor::from_vec(v, shape, dev)
}

fn main() -> Result<()> {
    let dev = Device::Cpu;
    for shape in [
        vec![40, 64, 16, 16],
        vec![56, 64, 16, 16],
        vec![40, 128, 8, 8],
        vec![40, 4096],
        vec![40, 32, 32, 32],
    ] {
        let c = shape[1];
        let x = Var::from_tensor(&filled(shape.as_slice(), &dev)?)?;
        let g = Var::from_tensor(&Tensor::ones(c, candle_core::DType::F32, &dev)?)?;
        let b = Var::from_tensor(&Tensor::zeros(c, candle_core::DType::F32, &dev)?)?;
        let r = filled(shape.as_slice(), &dev)?;
        let mut best = (f64::INFINITY, f64::INFINITY);
        asor_kernels::cpu::profile::report();
        for _ in 0..5 {
            let t = Instant::now();
            let y = asor_kernels::batch_norm_act(&x, &g, &b, 2e-5, Some(0.2))?;
            let tf = t.elapsed().as_secs_f64();
            let loss = (y * &r)?.sum_all()?;
            let t = Instant::now();
            let _gr = loss.backward()?;
            let tb = t.elapsed().as_secs_f64();
            best = (best.0.min(tf), best.1.min(tb));
        }
        println!(
            "{shape:?}: fwd {:.2} ms, bwd (incl. mul/sum) {:.2} ms",
            best.0 * 1e3,
            best.1 * 1e3
        );
        let bn = asor_kernels::cpu::profile::report()[7].1;
        println!(
            "   batch-norm ops (fwd+bwd, mean of 5): {:.2} ms",
            bn * 1e3 / 5.0
        );
    }
    Ok(())
}
