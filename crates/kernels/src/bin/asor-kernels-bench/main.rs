//! `asor-kernels-bench`: times a training step of the VAE and of an
//! ASOR-EA-shaped step three ways — stock candle, candle with asor-kernels,
//! and PyTorch (via `bench/torch_step.py`) — and prints medians, ratios to
//! PyTorch and achieved GFLOP/s against the machine's fp32 peak.
//!
//! Usage: `asor-kernels-bench [--runs N] [--stock-runs N] [--threads N]
//! [--nets vae,vae64,ea] [--ea-per-stream N] [--no-torch]`

mod nets;

use std::process::Command;
use std::time::Instant;

use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};

struct Args {
    runs: usize,
    stock_runs: usize,
    threads: usize,
    nets: Vec<String>,
    ea_per_stream: usize,
    torch: bool,
}

fn parse_args() -> std::result::Result<Args, String> {
    let mut a = Args {
        runs: 5,
        stock_runs: 2,
        threads: 2,
        nets: vec!["vae".into(), "vae64".into(), "ea".into()],
        ea_per_stream: 8,
        torch: true,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut num = |name: &str| -> std::result::Result<usize, String> {
            it.next()
                .and_then(|v| v.parse().ok())
                .ok_or(format!("{name} needs a number"))
        };
        match flag.as_str() {
            "--runs" => a.runs = num("--runs")?.max(1),
            "--stock-runs" => a.stock_runs = num("--stock-runs")?,
            "--threads" => a.threads = num("--threads")?.max(1),
            "--ea-per-stream" => a.ea_per_stream = num("--ea-per-stream")?.max(4),
            "--nets" => {
                a.nets = it
                    .next()
                    .ok_or("--nets needs a list")?
                    .split(',')
                    .map(str::to_string)
                    .collect();
            }
            "--no-torch" => a.torch = false,
            other => return Err(format!("unknown argument {other}")),
        }
    }
    Ok(a)
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// fp32 peak of `threads` cores: 2 FMA units × lanes × 2 flops × GHz.
fn peak_gflops(threads: usize) -> (f64, String) {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let field = |k: &str| {
        info.lines()
            .find(|l| l.starts_with(k))
            .and_then(|l| l.split(':').nth(1))
            .map(|s| s.trim().to_string())
            .unwrap_or_default()
    };
    let model = field("model name");
    let mhz: f64 = field("cpu MHz").parse().unwrap_or(2000.0);
    let flags = field("flags");
    let lanes = if flags.split(' ').any(|f| f == "avx512f") {
        16.0
    } else if flags.split(' ').any(|f| f == "avx2") {
        8.0
    } else {
        4.0
    };
    let peak = threads as f64 * 2.0 * lanes * 2.0 * mhz / 1000.0;
    let desc = format!(
        "{model} @ {mhz:.0} MHz, {threads} cores x 2 FMA x {lanes} fp32 lanes x 2 flops = {peak:.1} GFLOP/s"
    );
    (peak, desc)
}

/// This process's user + system CPU seconds (all threads), from /proc/self/stat.
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // Fields after the parenthesised command name; utime and stime are the
    // 12th and 13th of those, in USER_HZ ticks (100 per second on Linux/x86).
    let rest = stat.rsplit_once(')').map(|(_, r)| r).unwrap_or("");
    let f: Vec<&str> = rest.split_whitespace().collect();
    let tick = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (tick(11) + tick(12)) / 100.0
}

/// Times `runs` calls of `step` after one warm-up; returns the wall times and
/// the CPU seconds per step.
fn time_steps(
    runs: usize,
    mut step: Box<dyn FnMut() -> Result<()> + '_>,
) -> Result<(Vec<f64>, f64)> {
    step()?;
    let mut t = Vec::with_capacity(runs);
    let c0 = cpu_seconds();
    for _ in 0..runs {
        let s = Instant::now();
        step()?;
        t.push(s.elapsed().as_secs_f64());
    }
    Ok((t, (cpu_seconds() - c0) / runs as f64))
}

/// candle_nn's AdamW for the stock column, the fused one for ours.
enum Opt {
    Stock(AdamW),
    Ours(asor_kernels::AdamW),
}

impl Opt {
    fn new(vars: Vec<candle_core::Var>, lr: f64) -> Result<Self> {
        let p = ParamsAdamW {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 1e-5,
        };
        Ok(if asor_kernels::enabled() {
            Opt::Ours(asor_kernels::AdamW::new(vars, p)?)
        } else {
            Opt::Stock(AdamW::new(vars, p)?)
        })
    }
    fn step(&mut self, g: &candle_core::backprop::GradStore) -> Result<()> {
        match self {
            Opt::Stock(o) => o.step(g),
            Opt::Ours(o) => o.step(g),
        }
    }
}

/// Times `runs` steps with the kernels on or off.
fn time_mode<'a>(
    on: bool,
    runs: usize,
    make: impl Fn() -> Result<Box<dyn FnMut() -> Result<()> + 'a>> + Copy,
) -> Result<(Vec<f64>, f64)> {
    asor_kernels::set_enabled(on);
    let step = make()?;
    let r = time_steps(runs, step);
    asor_kernels::set_enabled(true);
    r
}

/// One network's measurements.
struct Row {
    name: String,
    flops: f64,
    stock: Option<f64>,
    ours: f64,
    torch: Option<f64>,
    runs: (usize, usize, usize),
}

fn bench_vae(width: usize, a: &Args) -> Result<Row> {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let net = nets::Vae::new(VarBuilder::from_varmap(&vm, DType::F32, &dev), width)?;
    let batch = 32;
    println!("\n== {}", net.describe(batch));
    let x = Tensor::rand(-1f32, 1f32, (batch, 3, 64, 64), &dev)?;
    let make = || -> Result<Box<dyn FnMut() -> Result<()> + '_>> {
        let mut opt = Opt::new(vm.all_vars(), 1e-4)?;
        let (net, x) = (&net, &x);
        Ok(Box::new(move || opt.step(&net.loss(x)?.backward()?)))
    };
    nets::reset_flops();
    asor_kernels::cpu::profile::report();
    let ours = time_mode(true, a.runs, make)?;
    print_profile(a.runs + 1);
    let flops = 3.0 * nets::flops() / (a.runs + 1) as f64;
    let stock = if a.stock_runs > 0 {
        Some(time_mode(false, a.stock_runs, make)?)
    } else {
        None
    };
    let torch = run_torch(
        a,
        &[
            "--net",
            "vae",
            "--width",
            &width.to_string(),
            "--batch",
            &batch.to_string(),
        ],
    );
    Ok(finish(
        format!("VAE w{width} b{batch}"),
        flops,
        stock,
        ours,
        torch,
        a,
    ))
}

fn bench_ea(a: &Args) -> Result<Row> {
    let dev = Device::Cpu;
    let vm_net = VarMap::new();
    let vm_dis = VarMap::new();
    let (w, dz, size, seq) = (32, 64, 64, 4);
    let per = a.ea_per_stream / seq * seq;
    let net = nets::Asor::new(
        VarBuilder::from_varmap(&vm_net, DType::F32, &dev),
        VarBuilder::from_varmap(&vm_dis, DType::F32, &dev),
        w,
        dz,
        size,
        per,
        seq,
    )?;
    println!("\n== {}", net.describe());
    let b = net.batch(&dev)?;
    let make = || -> Result<Box<dyn FnMut() -> Result<()> + '_>> {
        let mut opt_net = Opt::new(vm_net.all_vars(), 1e-5)?;
        let mut opt_dis = Opt::new(vm_dis.all_vars(), 1e-5)?;
        let (net, b) = (&net, &b);
        Ok(Box::new(move || {
            let (loss_net, loss_dis) = net.losses(b)?;
            opt_net.step(&loss_net.backward()?)?;
            opt_dis.step(&loss_dis.backward()?)
        }))
    };
    nets::reset_flops();
    asor_kernels::cpu::profile::report();
    let ours = time_mode(true, a.runs, make)?;
    print_profile(a.runs + 1);
    let flops = 3.0 * nets::flops() / (a.runs + 1) as f64;
    let stock = if a.stock_runs > 0 {
        Some(time_mode(false, a.stock_runs, make)?)
    } else {
        None
    };
    let torch = run_torch(a, &["--net", "ea", "--per-stream", &per.to_string()]);
    Ok(finish(
        format!("ASOR-EA {}x5", per),
        flops,
        stock,
        ours,
        torch,
        a,
    ))
}

fn finish(
    name: String,
    flops: f64,
    stock: Option<(Vec<f64>, f64)>,
    ours: (Vec<f64>, f64),
    torch: Option<(f64, usize)>,
    a: &Args,
) -> Row {
    let fmt = |v: &[f64]| {
        v.iter()
            .map(|t| format!("{t:.3}"))
            .collect::<Vec<_>>()
            .join(" ")
    };
    let (mut ours, ours_cpu) = ours;
    println!("   ours  runs: {}  (CPU s/step {ours_cpu:.3})", fmt(&ours));
    let stock = stock.map(|(mut s, cpu)| {
        println!("   stock runs: {}  (CPU s/step {cpu:.3})", fmt(&s));
        median(&mut s)
    });
    Row {
        name,
        flops,
        stock,
        ours: median(&mut ours),
        torch: torch.map(|t| t.0),
        runs: (
            if stock.is_some() { a.stock_runs } else { 0 },
            a.runs,
            torch.map_or(0, |t| t.1),
        ),
    }
}

/// Prints the kernel phase times per step when `ASOR_KERNEL_PROFILE` is set.
fn print_profile(steps: usize) {
    let r = asor_kernels::cpu::profile::report();
    if r.iter().any(|(_, t)| *t > 0.0) {
        let parts: Vec<String> = r
            .iter()
            .map(|(n, t)| format!("{n} {:.1} ms", 1e3 * t / steps as f64))
            .collect();
        println!("   ours kernel phases per step: {}", parts.join(", "));
    }
}

/// Runs the PyTorch twin; `None` (with a message) when torch is unavailable.
fn run_torch(a: &Args, extra: &[&str]) -> Option<(f64, usize)> {
    if !a.torch {
        println!("   PyTorch column skipped (--no-torch)");
        return None;
    }
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/bench/torch_step.py");
    let runs = a.runs.to_string();
    let threads = a.threads.to_string();
    let mut args = vec![script, "--runs", &runs, "--threads", &threads];
    args.extend_from_slice(extra);
    let out = match Command::new("python3").args(&args).output() {
        Ok(o) => o,
        Err(e) => {
            println!("   torch not installed: PyTorch column skipped (python3: {e})");
            return None;
        }
    };
    let text = String::from_utf8_lossy(&out.stdout);
    if text.contains("TORCH_MISSING") {
        println!("   torch not installed: PyTorch column skipped");
        return None;
    }
    for l in text.lines().filter(|l| l.starts_with('#')) {
        println!("   torch {l}");
    }
    let med = text
        .lines()
        .find_map(|l| l.strip_prefix("MEDIAN_S "))
        .and_then(|v| v.trim().parse().ok());
    if med.is_none() {
        println!(
            "   PyTorch column skipped: script failed: {}",
            String::from_utf8_lossy(&out.stderr)
                .lines()
                .last()
                .unwrap_or("")
        );
    }
    med.map(|m| (m, a.runs))
}

/// candle's element-wise ops run on their own spinning, core-pinned thread
/// pool, which fights rayon (gemm and these kernels) for the two cores; with
/// `CANDLE_NUM_THREADS=1` they run on the calling thread and both candle
/// columns get faster. candle reads the variable once, at pool creation, so
/// the benchmark re-runs itself with it set unless the caller chose a value.
fn reexec_with_candle_threads() -> Option<std::process::ExitCode> {
    if std::env::var_os("CANDLE_NUM_THREADS").is_some() {
        return None;
    }
    let exe = std::env::current_exe().ok()?;
    let status = Command::new(exe)
        .args(std::env::args().skip(1))
        .env("CANDLE_NUM_THREADS", "1")
        .status()
        .ok()?;
    Some(std::process::ExitCode::from(
        status.code().unwrap_or(1).clamp(0, 255) as u8,
    ))
}

fn main() -> std::process::ExitCode {
    if let Some(code) = reexec_with_candle_threads() {
        return code;
    }
    let a = match parse_args() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("{e}");
            return std::process::ExitCode::from(2);
        }
    };
    if let Err(e) = rayon::ThreadPoolBuilder::new()
        .num_threads(a.threads)
        .build_global()
    {
        eprintln!("rayon pool: {e}");
    }
    match std::env::var("RAYON_NUM_THREADS") {
        Ok(v) if v != a.threads.to_string() => {
            println!(
                "warning: RAYON_NUM_THREADS={v} differs from --threads {}; candle's matmul follows RAYON_NUM_THREADS",
                a.threads
            )
        }
        _ => {}
    }
    let (peak, desc) = peak_gflops(a.threads);
    println!("machine: {desc}");
    println!(
        "threads: {} (rayon pool, asor-kernels {}, candle gemm {}); CANDLE_NUM_THREADS={} (candle element-wise pool)",
        a.threads,
        asor_kernels::num_threads(),
        candle_core::utils::get_num_threads(),
        std::env::var("CANDLE_NUM_THREADS").unwrap_or_default()
    );
    let mut rows = Vec::new();
    for n in &a.nets {
        let r = match n.as_str() {
            "vae" => bench_vae(32, &a),
            "vae64" => bench_vae(64, &a),
            "ea" => bench_ea(&a),
            other => {
                eprintln!("unknown net {other} (vae, vae64, ea)");
                return std::process::ExitCode::from(2);
            }
        };
        match r {
            Ok(r) => rows.push(r),
            Err(e) => {
                eprintln!("{n}: {e}");
                return std::process::ExitCode::FAILURE;
            }
        }
    }
    println!(
        "\nmedian step time in s (runs), ratio to PyTorch, model GFLOP/s (3 x forward conv+linear FLOPs) and % of peak"
    );
    println!(
        "{:<18} {:>10} {:>16} {:>16} {:>16} {:>9} {:>9}",
        "network", "GFLOP", "stock candle", "asor-kernels", "PyTorch", "stock/pt", "ours/pt"
    );
    for r in &rows {
        let gf = r.flops / 1e9;
        let cell = |t: Option<f64>, n: usize| match t {
            Some(t) => format!("{t:.3} ({n})"),
            None => "-".into(),
        };
        let ratio = |t: Option<f64>| match (t, r.torch) {
            (Some(t), Some(p)) => format!("{:.2}x", t / p),
            _ => "-".into(),
        };
        println!(
            "{:<18} {:>10.2} {:>16} {:>16} {:>16} {:>9} {:>9}",
            r.name,
            gf,
            cell(r.stock, r.runs.0),
            cell(Some(r.ours), r.runs.1),
            cell(r.torch, r.runs.2),
            ratio(r.stock),
            ratio(Some(r.ours))
        );
        let pct = |t: f64| {
            format!(
                "{:.1} GFLOP/s = {:.1}% of peak",
                gf / t,
                100.0 * gf / t / peak
            )
        };
        println!(
            "{:<18} ours {}{}{}",
            "",
            pct(r.ours),
            r.stock
                .map(|t| format!("; stock {}", pct(t)))
                .unwrap_or_default(),
            r.torch
                .map(|t| format!("; PyTorch {}", pct(t)))
                .unwrap_or_default()
        );
    }
    std::process::ExitCode::SUCCESS
}
