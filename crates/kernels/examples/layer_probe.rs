//! Per-layer throughput of the convolution cores on the benchmark VAE's
//! shapes: `cargo run --release -p asor-kernels --example layer_probe`.

use std::time::Instant;

use asor_kernels::cpu::{self, Geom};

fn geom(n: usize, c: usize, hw: usize, o: usize, k: usize, s: usize, p: usize) -> Geom {
    let ohw = (hw + 2 * p - k) / s + 1;
    Geom {
        n,
        c,
        h: hw,
        w: hw,
        o,
        kh: k,
        kw: k,
        oh: ohw,
        ow: ohw,
        stride: s,
        pad: p,
        dil: 1,
    }
}

fn best(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

fn main() -> Result<(), asor_kernels::KernelError> {
    let w = std::env::args()
        .nth(1)
        .and_then(|v| v.parse().ok())
        .unwrap_or(32usize);
    let n = 32;
    let layers = [
        geom(n, 3, 64, w, 4, 2, 1),
        geom(n, w, 32, 2 * w, 4, 2, 1),
        geom(n, 2 * w, 16, 4 * w, 4, 2, 1),
        geom(n, 4 * w, 8, 8 * w, 4, 2, 1),
    ];
    let mut total = [0f64; 3];
    for g in layers {
        let img = vec![0.5f32; g.image_len()];
        let wt = vec![0.25f32; g.weight_len()];
        let out = vec![0.1f32; g.out_len()];
        let flops = 2.0 * (g.out_len() * g.k()) as f64;
        cpu::profile::report();
        let t_f = best(3, || drop(cpu::conv_fwd(&g, &img, &wt, None)));
        let ph: Vec<String> = cpu::profile::report()
            .iter()
            .filter(|(_, t)| *t > 0.0)
            .map(|(n, t)| format!("{n} {:.2}", t * 1e3 / 4.0))
            .collect();
        println!("  fwd phases (ms/call): {}", ph.join(", "));
        let t_d = best(3, || drop(cpu::conv_bwd_data(&g, &out, &wt, None)));
        let t_b = best(3, || drop(cpu::conv_bwd(&g, &img, &out, &wt, true, true)));
        total[0] += t_f;
        total[1] += t_d;
        total[2] += t_b;
        println!(
            "c{:>3}->o{:>3} {:>2}x{:<2} k{} s{}: fwd {:6.2} ms {:5.1} GF/s | bwd-data (=deconv fwd) {:6.2} ms {:5.1} GF/s | bwd both {:6.2} ms {:5.1} GF/s",
            g.c,
            g.o,
            g.h,
            g.w,
            g.kh,
            g.stride,
            t_f * 1e3,
            flops / t_f / 1e9,
            t_d * 1e3,
            flops / t_d / 1e9,
            t_b * 1e3,
            2.0 * flops / t_b / 1e9
        );
    }
    println!(
        "totals: fwd {:.1} ms, bwd-data {:.1} ms, bwd both {:.1} ms",
        total[0] * 1e3,
        total[1] * 1e3,
        total[2] * 1e3
    );
    Ok(())
}
