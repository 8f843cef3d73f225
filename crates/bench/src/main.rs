//! `asor-kernels-bench`: times a training step three ways — stock candle,
//! candle with asor-kernels, and PyTorch (via `bench/torch_step.py`) — and
//! prints medians, ratios to PyTorch and achieved GFLOP/s against the
//! machine's fp32 peak. The steps: the real ASOR-EA and no-attention steps
//! of `asor train` (`asor-model`'s networks and losses, see `real.rs`), and
//! the kernels' VAE fixture (`fixtures.rs`). The PyTorch twin reports its
//! parameter count, and a twin that differs from the network timed here is
//! left out rather than compared.
//!
//! The three are timed in interleaved rounds (ours, PyTorch, stock, ours, …;
//! PyTorch runs as a long-lived child process taking one step per request),
//! so on a shared machine all three see the same background load.
//!
//! Usage: `asor-kernels-bench [--runs N] [--stock-runs N] [--threads N]
//! [--nets vae,vae64,ea,ea-unsplit,na] [--ea-per-stream N] [--no-torch]`

mod fixtures;
mod layers;
mod real;

use std::io::{BufRead, BufReader, Write};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::time::Instant;

use candle_core::{DType, Device, Result};
use candle_nn::{Optimizer, ParamsAdamW, VarBuilder, VarMap};

struct Args {
    runs: usize,
    stock_runs: usize,
    threads: usize,
    nets: Vec<String>,
    ea_per_stream: usize,
    torch: bool,
    layers: bool,
}

fn parse_args() -> std::result::Result<Args, String> {
    let mut a = Args {
        runs: 7,
        stock_runs: 2,
        threads: 2,
        nets: vec!["vae".into(), "vae64".into(), "ea".into(), "na".into()],
        ea_per_stream: 8,
        torch: true,
        layers: false,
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
            "--layers" => a.layers = true,
            other => return Err(format!("unknown argument {other}")),
        }
    }
    Ok(a)
}

fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

fn min(v: &[f64]) -> f64 {
    v.iter().copied().fold(f64::INFINITY, f64::min)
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

/// candle_nn's AdamW for the stock column, the fused one for ours.
enum Opt {
    Stock(candle_nn::AdamW),
    Ours(asor_kernels::AdamW),
}

impl Opt {
    fn new(vars: Vec<candle_core::Var>, lr: f64, ours: bool) -> Result<Self> {
        let p = ParamsAdamW {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 1e-5,
        };
        Ok(if ours {
            Opt::Ours(asor_kernels::AdamW::new(vars, p)?)
        } else {
            Opt::Stock(candle_nn::AdamW::new(vars, p)?)
        })
    }
    fn step(&mut self, g: &candle_core::backprop::GradStore) -> Result<()> {
        match self {
            Opt::Stock(o) => o.step(g),
            Opt::Ours(o) => o.step(g),
        }
    }
}

/// One training step of a network, run with the kernels on or off.
type Step<'a> = Box<dyn FnMut() -> Result<()> + 'a>;

/// Wall and CPU seconds of each timed step of one column.
#[derive(Default)]
struct Times {
    wall: Vec<f64>,
    cpu: Vec<f64>,
}

impl Times {
    fn push(&mut self, wall: f64, cpu: f64) {
        self.wall.push(wall);
        self.cpu.push(cpu);
    }
    fn show(&self, name: &str) {
        let runs: Vec<String> = self.wall.iter().map(|t| format!("{t:.3}")).collect();
        println!(
            "   {name:<6} runs: {}  (median {:.3}, min {:.3}; CPU s/step {:.3})",
            runs.join(" "),
            median(&self.wall),
            min(&self.wall),
            median(&self.cpu)
        );
    }
}

fn timed(on: bool, step: &mut Step<'_>) -> Result<(f64, f64)> {
    asor_kernels::set_enabled(on);
    let (t, c) = (Instant::now(), cpu_seconds());
    let r = step();
    asor_kernels::set_enabled(true);
    r?;
    Ok((t.elapsed().as_secs_f64(), cpu_seconds() - c))
}

/// `bench/torch_step.py`: where it was at build time, else under the
/// current directory (a binary built in another checkout that shares the
/// target directory).
fn torch_script() -> String {
    let built = concat!(env!("CARGO_MANIFEST_DIR"), "/bench/torch_step.py");
    let here = "crates/bench/bench/torch_step.py";
    if std::path::Path::new(built).exists() || !std::path::Path::new(here).exists() {
        built.to_string()
    } else {
        here.to_string()
    }
}

/// The PyTorch twin as a child process that takes one step per request.
struct Torch {
    child: Child,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
}

impl Torch {
    fn spawn(a: &Args, extra: &[&str], params: usize) -> Option<Self> {
        if !a.torch {
            println!("   PyTorch column skipped (--no-torch)");
            return None;
        }
        let script = torch_script();
        let threads = a.threads.to_string();
        let spawned = Command::new("python3")
            .arg(&script)
            .args(["--serve", "--threads", &threads])
            .args(extra)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn();
        let mut child = match spawned {
            Ok(c) => c,
            Err(e) => {
                println!("   torch not installed: PyTorch column skipped (python3: {e})");
                return None;
            }
        };
        let (stdin, stdout) = (child.stdin.take()?, child.stdout.take()?);
        let mut t = Torch {
            child,
            stdin,
            stdout: BufReader::new(stdout),
        };
        loop {
            let line = t.line()?;
            if line.starts_with("TORCH_MISSING") {
                println!(
                    "   torch not installed: PyTorch column skipped ({})",
                    line.trim()
                );
                return None;
            }
            if let Some(info) = line.strip_prefix('#') {
                println!("   torch {}", info.trim());
            }
            if let Some(n) = line.strip_prefix("PARAMS ") {
                let n: usize = n.trim().parse().unwrap_or(0);
                if n != params {
                    println!(
                        "   PyTorch column skipped: its twin has {n} parameters, the network timed here {params} (bench/torch_step.py has drifted from it)"
                    );
                    return None;
                }
                println!("   torch twin: {n} parameters, as the network timed here");
            }
            if line.starts_with("READY") {
                return Some(t);
            }
        }
    }
    fn line(&mut self) -> Option<String> {
        let mut s = String::new();
        match self.stdout.read_line(&mut s) {
            Ok(n) if n > 0 => Some(s),
            _ => {
                println!("   PyTorch column skipped: the script stopped (see its error above)");
                None
            }
        }
    }
    /// One timed PyTorch step: (wall, CPU) seconds as the script measured them.
    fn step(&mut self) -> Option<(f64, f64)> {
        writeln!(self.stdin, "step").ok()?;
        self.stdin.flush().ok()?;
        let l = self.line()?;
        let mut it = l
            .strip_prefix("T ")?
            .split_whitespace()
            .map(|v| v.parse::<f64>().ok());
        Some((it.next()??, it.next()??))
    }
}

impl Drop for Torch {
    fn drop(&mut self) {
        let _ = writeln!(self.stdin, "quit");
        let _ = self.child.wait();
    }
}

/// One network's measurements.
struct Row {
    name: String,
    flops: f64,
    stock: Times,
    ours: Times,
    torch: Times,
}

/// Warms every column up, counts FLOPs, then runs the interleaved rounds.
fn compare(
    a: &Args,
    name: String,
    mut ours: Step<'_>,
    mut stock: Step<'_>,
    torch: Option<(&[&str], usize)>,
) -> Result<Row> {
    asor_kernels::reset_forward_flops();
    timed(true, &mut ours)?;
    // Forward FLOPs of the convolution layers, backward counted as twice those.
    let flops = 3.0 * asor_kernels::forward_flops() as f64;
    if a.stock_runs > 0 {
        timed(false, &mut stock)?;
    }
    let mut torch = match torch {
        Some((args, params)) => Torch::spawn(a, args, params),
        None => {
            println!("   PyTorch column skipped: bench/torch_step.py has no twin of this step");
            None
        }
    };
    let mut row = Row {
        name,
        flops,
        stock: Times::default(),
        ours: Times::default(),
        torch: Times::default(),
    };
    asor_kernels::cpu::profile::report();
    for round in 0..a.runs {
        let (w, c) = timed(true, &mut ours)?;
        row.ours.push(w, c);
        if let Some(t) = torch.as_mut() {
            match t.step() {
                Some((w, c)) => row.torch.push(w, c),
                None => torch = None,
            }
        }
        if round < a.stock_runs {
            let (w, c) = timed(false, &mut stock)?;
            row.stock.push(w, c);
        }
    }
    print_profile(a.runs + a.stock_runs.min(a.runs));
    row.ours.show("ours");
    if !row.torch.wall.is_empty() {
        row.torch.show("torch");
    }
    if !row.stock.wall.is_empty() {
        row.stock.show("stock");
    }
    Ok(row)
}

fn bench_vae(width: usize, a: &Args) -> Result<Row> {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let net = fixtures::Vae::new(VarBuilder::from_varmap(&vm, DType::F32, &dev), width)?;
    let batch = 32;
    println!("\n== {}", net.describe(batch));
    let x = fixtures::filled(-1.0, 1.0, (batch, 3, 64, 64), &dev)?;
    let params = vm.all_vars().iter().map(|v| v.elem_count()).sum();
    let make = |ours: bool| -> Result<Step<'_>> {
        let mut opt = Opt::new(vm.all_vars(), 1e-4, ours)?;
        let (net, x) = (&net, &x);
        Ok(Box::new(move || opt.step(&net.loss(x)?.backward()?)))
    };
    let w = width.to_string();
    compare(
        a,
        format!("VAE w{width} b{batch}"),
        make(true)?,
        make(false)?,
        Some((&["--net", "vae", "--width", &w, "--batch", "32"], params)),
    )
}

/// A real training step of `asor train` (ASOR-EA or no-attention) at width
/// 32, d_z 64, 64² frames: the shapes `bench/torch_step.py --net ea` (or
/// `--net na`) builds.
fn bench_real(name: &str, a: &Args) -> Result<Row> {
    let method = real::method(name).expect("a real step's name");
    let split = name != "ea-unsplit";
    // The PyTorch twin's cut stops at the encoder either way.
    let twin = if split { name } else { "ea" };
    let (w, dz, seq) = (32, 64, 4);
    let seqs = (a.ea_per_stream / seq).max(1);
    let step = real::RealStep::new(method, w, dz, seqs)?;
    println!("\n== {}", step.describe());
    let (net_vars, dis_vars) = step.vars();
    let (p_net, p_dis) = step.params();
    let make = |ours: bool| -> Result<Step<'_>> {
        let mut opt_net = Opt::new(
            net_vars.iter().map(|(_, v)| v.clone()).collect(),
            1e-5,
            ours,
        )?;
        let mut opt_dis = Opt::new(dis_vars.clone(), 1e-5, ours)?;
        let (step, net_vars) = (&step, &net_vars);
        Ok(Box::new(move || {
            let l = step.losses(split)?;
            opt_net.step(&l.net_grads(net_vars)?)?;
            opt_dis.step(&l.dis.backward()?)
        }))
    };
    let per = (seqs * seq).to_string();
    let torch_args = ["--net", twin, "--per-stream", per.as_str()];
    compare(
        a,
        format!(
            "{}{} {}x{}",
            step.cfg.method,
            if split { "" } else { " (unsplit cut)" },
            seqs * seq,
            asor_model::streams_for(&step.cfg).len()
        ),
        make(true)?,
        make(false)?,
        Some((&torch_args[..], p_net + p_dis)),
    )
}

/// Prints the kernel phase times per step when `ASOR_KERNEL_PROFILE` is set
/// (summed over threads).
fn print_profile(steps: usize) {
    let r = asor_kernels::cpu::profile::report();
    if r.iter().any(|(_, t)| *t > 0.0) {
        let parts: Vec<String> = r
            .iter()
            .map(|(n, t)| format!("{n} {:.1} ms", 1e3 * t / steps as f64))
            .collect();
        println!(
            "   kernel phases per step (thread-seconds, ours and stock rounds): {}",
            parts.join(", ")
        );
    }
}

/// Process settings the benchmark runs under (for all three columns; the
/// PyTorch child inherits them), unless the caller set them:
///
/// * `GLIBC_TUNABLES` raising malloc's mmap and trim thresholds: every op
///   allocates its output, and glibc otherwise hands multi-MB blocks back to
///   the kernel and page-faults them in again on the next step (~10% of the
///   CPU time of a step).
///
/// * `RAYON_NUM_THREADS` set to `--threads` and `CANDLE_NUM_THREADS` to 1,
///   as `asor train` sets them (`asor_cli::policy::train_threads`): unset,
///   candle-core 0.11 counts the physical cores by parsing `/proc/cpuinfo`
///   for every matmul (not cached; ~100 reads a no-attention step), and
///   runs element-wise ops on a pool that spins between ops on the cores
///   rayon's workers need. The rayon pool is `--threads` either way.
///
/// It is read once at start-up, so the benchmark re-runs itself with it.
///
/// A caller's `CANDLE_NUM_THREADS` or `RAYON_NUM_THREADS` is kept. (The
/// benchmark forced `CANDLE_NUM_THREADS=1` until the second session of
/// 2026-12-15, then left it unset, when 8 paired runs found the pool 1–10 %
/// faster in seven; since the thirteenth and fourteenth sessions of
/// 2026-12-22 measured the opposite on both machines, `asor train` and this
/// benchmark set it to 1: crates/kernels/README.md.)
fn reexec_with_settings(threads: usize) -> Option<std::process::ExitCode> {
    if std::env::var_os("ASOR_BENCH_CHILD").is_some() {
        return None;
    }
    let exe = std::env::current_exe().ok()?;
    let mut cmd = Command::new(exe);
    cmd.args(std::env::args().skip(1))
        .env("ASOR_BENCH_CHILD", "1");
    if std::env::var_os("GLIBC_TUNABLES").is_none() {
        cmd.env(
            "GLIBC_TUNABLES",
            "glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=2147483648:glibc.malloc.top_pad=67108864",
        );
    }
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        cmd.env("RAYON_NUM_THREADS", threads.to_string());
    }
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        cmd.env("CANDLE_NUM_THREADS", "1");
    }
    let status = cmd.status().ok()?;
    Some(std::process::ExitCode::from(
        status.code().unwrap_or(1).clamp(0, 255) as u8,
    ))
}

fn main() -> std::process::ExitCode {
    let a = match parse_args() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("{e}");
            return std::process::ExitCode::from(2);
        }
    };
    if let Some(code) = reexec_with_settings(a.threads) {
        return code;
    }
    if let Err(e) = rayon::ThreadPoolBuilder::new()
        .num_threads(a.threads)
        .build_global()
    {
        eprintln!("rayon pool: {e}");
    }
    if let Ok(v) = std::env::var("RAYON_NUM_THREADS")
        && v != a.threads.to_string()
    {
        println!(
            "warning: RAYON_NUM_THREADS={v} differs from --threads {}; candle's matmul follows RAYON_NUM_THREADS",
            a.threads
        );
    }
    let (peak, desc) = peak_gflops(a.threads);
    println!("machine: {desc}");
    println!(
        "threads: {} (rayon pool, asor-kernels {}, candle gemm {}); CANDLE_NUM_THREADS={}; GLIBC_TUNABLES={}",
        a.threads,
        asor_kernels::num_threads(),
        candle_core::utils::get_num_threads(),
        std::env::var("CANDLE_NUM_THREADS").unwrap_or_default(),
        std::env::var("GLIBC_TUNABLES").unwrap_or_default()
    );
    if a.layers {
        for n in &a.nets {
            let width = match n.as_str() {
                "vae" => 32,
                "vae64" => 64,
                "ea" | "ea-unsplit" | "na" => 0,
                _ => continue,
            };
            if let Err(e) = layers::run(width, a.runs) {
                eprintln!("{n}: {e}");
                return std::process::ExitCode::FAILURE;
            }
            if a.torch {
                // The same table for PyTorch, on the same machine right after.
                let script = torch_script();
                let runs = a.runs.to_string();
                let threads = a.threads.to_string();
                let status = Command::new("python3")
                    .arg(&script)
                    .args([
                        "--layers",
                        "--net",
                        n,
                        "--runs",
                        &runs,
                        "--threads",
                        &threads,
                    ])
                    .status();
                if !matches!(status, Ok(s) if s.success()) {
                    println!("   PyTorch layer table skipped (python3 {script} --layers failed)");
                }
            }
        }
        return std::process::ExitCode::SUCCESS;
    }
    let mut rows = Vec::new();
    for n in &a.nets {
        let r = match n.as_str() {
            "vae" => bench_vae(32, &a),
            "vae64" => bench_vae(64, &a),
            "ea" | "ea-unsplit" | "na" => bench_real(n, &a),
            other => {
                eprintln!("unknown net {other} (vae, vae64, ea, ea-unsplit, na)");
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
        "\nmedian step time in s (runs, interleaved rounds), ratio to PyTorch (median; min in brackets), model GFLOP/s"
    );
    println!(
        "{:<14} {:>7} {:>13} {:>13} {:>13} {:>15} {:>15}",
        "network", "GFLOP", "stock candle", "asor-kernels", "PyTorch", "stock/pt", "ours/pt"
    );
    for r in &rows {
        let gf = r.flops / 1e9;
        let cell = |t: &Times| {
            if t.wall.is_empty() {
                "-".to_string()
            } else {
                format!("{:.3} ({})", median(&t.wall), t.wall.len())
            }
        };
        let ratio = |t: &Times| {
            if t.wall.is_empty() || r.torch.wall.is_empty() {
                "-".to_string()
            } else {
                format!(
                    "{:.2}x ({:.2}x)",
                    median(&t.wall) / median(&r.torch.wall),
                    min(&t.wall) / min(&r.torch.wall)
                )
            }
        };
        println!(
            "{:<14} {:>7.2} {:>13} {:>13} {:>13} {:>15} {:>15}",
            r.name,
            gf,
            cell(&r.stock),
            cell(&r.ours),
            cell(&r.torch),
            ratio(&r.stock),
            ratio(&r.ours)
        );
        let pct = |t: &Times| {
            let s = median(&t.wall);
            format!(
                "{:.1} GFLOP/s = {:.1}% of peak",
                gf / s,
                100.0 * gf / s / peak
            )
        };
        let mut line = format!("{:<14} ours {}", "", pct(&r.ours));
        if !r.stock.wall.is_empty() {
            line += &format!("; stock {}", pct(&r.stock));
        }
        if !r.torch.wall.is_empty() {
            line += &format!("; PyTorch {}", pct(&r.torch));
        }
        println!("{line}");
    }
    std::process::ExitCode::SUCCESS
}
