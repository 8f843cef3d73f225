//! `--layers`: times each convolution of the VAE on its own, at the kernel
//! level (forward, and forward + backward), so a slow layer shows up by name.
//! `bench/torch_step.py --layers` prints the same table for PyTorch.

use std::time::Instant;

use asor_kernels::KernelError;
use asor_kernels::cpu::{self, Geom};

/// One layer: a conv (`image → output`) or a transposed conv (`output → image`).
struct Layer {
    deconv: bool,
    g: Geom,
    /// Whether the layer's input needs a gradient (not for the first conv).
    need_dx: bool,
}

/// A conv `cin → cout`, kernel `k`, stride `s`, padding `p` on `n` images of `h × h`.
#[allow(clippy::too_many_arguments)] // A convolution's shape is this many numbers.
fn conv(
    n: usize,
    cin: usize,
    cout: usize,
    k: usize,
    s: usize,
    p: usize,
    h: usize,
    need_dx: bool,
) -> Layer {
    let oh = (h + 2 * p - k) / s + 1;
    Layer {
        deconv: false,
        g: Geom {
            n,
            c: cin,
            h,
            w: h,
            o: cout,
            kh: k,
            kw: k,
            oh,
            ow: oh,
            stride: s,
            pad: p,
            dil: 1,
        },
        need_dx,
    }
}

/// A transposed conv `cin → cout` from `h × h` inputs.
fn deconv(n: usize, cin: usize, cout: usize, k: usize, s: usize, p: usize, h: usize) -> Layer {
    let big = (h - 1) * s + k - 2 * p;
    Layer {
        deconv: true,
        g: Geom {
            n,
            c: cout,
            h: big,
            w: big,
            o: cin,
            kh: k,
            kw: k,
            oh: h,
            ow: h,
            stride: s,
            pad: p,
            dil: 1,
        },
        need_dx: true,
    }
}

/// The convolutions of one ASOR-EA step (bench/torch_step.py, `Asor`), with
/// how many times each shape runs per step.
fn ea_layers() -> Vec<(usize, Layer)> {
    let (n, nd, w) = (40, 56, 32);
    let mut v = Vec::new();
    // Attention trunk (on images: no input gradient for dc1) and the encoder
    // trunk (on masked images, whose gradient reaches the attention).
    for dx1 in [false, true] {
        v.push((1, conv(n, 3, w, 3, 2, 1, 64, dx1)));
        v.push((1, conv(n, w, w, 3, 1, 1, 32, true)));
        v.push((1, conv(n, w, 2 * w, 3, 2, 1, 32, true)));
        v.push((2, conv(n, 2 * w, 2 * w, 3, 1, 1, 16, true)));
        v.push((1, conv(n, 2 * w, 4 * w, 3, 2, 1, 16, true)));
        v.push((2, conv(n, 4 * w, 4 * w, 3, 1, 1, 8, true)));
    }
    v.push((1, conv(n, 4 * w, 8 * w, 3, 1, 1, 8, true)));
    v.push((1, conv(n, 4 * w, 8 * w, 3, 2, 1, 8, true)));
    // Generator.
    v.push((1, deconv(n, 8 * w, 4 * w, 2, 2, 0, 4)));
    v.push((2, deconv(n, 4 * w, 4 * w, 3, 1, 1, 8)));
    v.push((1, deconv(n, 4 * w, 2 * w, 2, 2, 0, 8)));
    v.push((2, deconv(n, 2 * w, 2 * w, 3, 1, 1, 16)));
    v.push((1, deconv(n, 2 * w, w, 2, 2, 0, 16)));
    v.push((1, deconv(n, w, w, 3, 1, 1, 32)));
    v.push((1, deconv(n, w, 6, 2, 2, 0, 32)));
    // Discriminator, twice (fakes + reals; then on detached fakes).
    v.push((2, conv(nd, 6, w, 4, 2, 1, 64, true)));
    v.push((2, conv(nd, w, 2 * w, 4, 2, 1, 32, true)));
    v.push((4, conv(nd, 2 * w, 2 * w, 3, 1, 1, 16, true)));
    v.push((2, conv(nd, 2 * w, 4 * w, 4, 2, 1, 16, true)));
    v.push((4, conv(nd, 4 * w, 4 * w, 3, 1, 1, 8, true)));
    v.push((2, conv(nd, 4 * w, 8 * w, 4, 2, 1, 8, true)));
    v
}

fn vae_layers(width: usize, n: usize) -> Vec<Layer> {
    let ch = [3, width, 2 * width, 4 * width, 8 * width];
    let geom = |c, o, h| Geom {
        n,
        c,
        h,
        w: h,
        o,
        kh: 4,
        kw: 4,
        oh: h / 2,
        ow: h / 2,
        stride: 2,
        pad: 1,
        dil: 1,
    };
    let mut v: Vec<Layer> = (0..4)
        .map(|i| Layer {
            deconv: false,
            g: geom(ch[i], ch[i + 1], 64 >> i),
            need_dx: i > 0,
        })
        .collect();
    // A transposed conv from `ch[4 - i]` channels is the adjoint of a conv
    // whose image has `ch[3 - i]` channels.
    v.extend((0..4).map(|i| Layer {
        deconv: true,
        g: geom(ch[3 - i], ch[4 - i], 8 << i),
        need_dx: true,
    }));
    v
}

fn median_ms<T>(
    mut f: impl FnMut() -> Result<T, KernelError>,
    runs: usize,
) -> Result<f64, KernelError> {
    f()?;
    let mut t = Vec::with_capacity(runs);
    for _ in 0..runs.max(1) {
        let s = Instant::now();
        f()?;
        t.push(s.elapsed().as_secs_f64() * 1e3);
    }
    t.sort_by(f64::total_cmp);
    Ok(t[t.len() / 2])
}

fn fill(len: usize, seed: u32) -> Vec<f32> {
    let mut s = seed.wrapping_mul(2_654_435_761).max(1);
    (0..len)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            s as f32 / u32::MAX as f32 - 0.5
        })
        .collect()
}

/// Prints per-layer kernel times for the VAE of base width `width`, batch
/// 32, or (`width` 0) for the convolutions of an ASOR-EA step.
pub fn run(width: usize, runs: usize) -> Result<(), KernelError> {
    let layers: Vec<(usize, Layer)> = if width == 0 {
        println!(
            "\n== per-layer kernel times, ASOR-EA step (median of {runs}, ms; xN = runs per step)"
        );
        ea_layers()
    } else {
        println!("\n== per-layer kernel times, VAE w{width} b32 (median of {runs}, ms)");
        vae_layers(width, 32).into_iter().map(|l| (1, l)).collect()
    };
    let mut total = (0.0, 0.0);
    for (times, l) in layers {
        let g = &l.g;
        let img = fill(g.image_len(), 1);
        let out = fill(g.out_len(), 2);
        let w = fill(g.weight_len(), 3);
        let (fwd, bwd) = if l.deconv {
            let b = fill(g.c, 4);
            (
                median_ms(
                    || cpu::conv_bwd_data_act(g, &out, &w, Some(&b), Some(cpu::Act::Leaky(0.0))),
                    runs,
                )?,
                median_ms(|| cpu::conv_t_bwd(g, &img, &out, &w, true, true), runs)?,
            )
        } else {
            let b = fill(g.o, 4);
            (
                median_ms(
                    || cpu::conv_fwd_act(g, &img, &w, Some(&b), Some(cpu::Act::Leaky(0.2))),
                    runs,
                )?,
                median_ms(|| cpu::conv_bwd(g, &img, &out, &w, l.need_dx, true), runs)?,
            )
        };
        let (cin, cout, hw) = if l.deconv {
            (g.o, g.c, g.oh)
        } else {
            (g.c, g.o, g.h)
        };
        println!(
            "   {:<6} {cin:>4}->{cout:<4} k{}s{}p{} n{} in {hw:>3} x{times}  fwd {fwd:7.2}  fwd+bwd {:7.2}",
            if l.deconv { "deconv" } else { "conv" },
            g.kh,
            g.stride,
            g.pad,
            g.n,
            fwd + bwd
        );
        total.0 += times as f64 * fwd;
        total.1 += times as f64 * (fwd + bwd);
    }
    println!(
        "   total (x runs per step) fwd {:.1}  fwd+bwd {:.1}",
        total.0, total.1
    );
    Ok(())
}
