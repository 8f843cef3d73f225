//! `asor-bus-bench`: what the typed bus costs over raw Zenoh, for RGB camera
//! frames of several sizes.
//!
//! Two paths are measured side by side over the same two sessions:
//!
//! * ours: [`Publisher<Frame>`] with [`Delivery::Reliable`] and a
//!   [`Subscriber<Frame>`], so the strict codec's encode and decode are in
//!   the measurement;
//! * raw: `session.put(key, Vec<u8>)` of the same byte size with
//!   `CongestionControl::Block`, and a default (FIFO) Zenoh subscriber; no
//!   codec.
//!
//! The two sessions live in this process on `tcp/127.0.0.1` with multicast
//! scouting off; one listens, the other dials it. Publishers are on the
//! listening session and subscribers on the dialling one, so every message
//! crosses the TCP loopback once.
//!
//! Hop latency is one-way, ping style: the clock starts before the send (the
//! encode, or the payload copy of the raw path) and stops when the receiving
//! side hands the message back (after the decode), and the next message goes
//! only after the last one arrived, so nothing queues. Throughput is a burst
//! sent back-to-back, timed until the last message is received.
//!
//! The paths take turns in alternating rounds (ours first, then raw first, …)
//! so both see the same background load on a shared machine.
//!
//! Usage: `asor-bus-bench [--messages N] [--min-messages N] [--warmup N]
//! [--sizes 64,128,640x480] [--rounds N] [--budget-s S]`

use asor_proto::{Frame, Header, decode, encode};
use asor_runtime::{Delivery, Node, Publisher, RuntimeConfig, Subscriber};
use std::io::Read;
use std::sync::Arc;
use std::time::{Duration, Instant};
use zenoh::handlers::FifoChannelHandler;
use zenoh::key_expr::KeyExpr;
use zenoh::qos::CongestionControl;
use zenoh::sample::Sample;

type BoxError = Box<dyn std::error::Error + Send + Sync>;
type Res<T> = Result<T, BoxError>;

/// How long one message may take before the run is abandoned as broken.
const LOST: Duration = Duration::from_secs(10);

/// Bytes of a 64×64 RGB image: the size `--messages` is given for.
const REFERENCE_BYTES: usize = 64 * 64 * 3;

#[derive(Debug, clap::Parser)]
#[command(
    about = "Hop latency and throughput of Publisher<Frame>/Subscriber<Frame> against raw Zenoh puts"
)]
struct Args {
    /// Latency samples and burst length per path for a 64×64 frame; larger
    /// frames get proportionally fewer (by bytes), down to --min-messages.
    #[arg(long, default_value_t = 2000)]
    messages: usize,
    /// The fewest messages per case, however large the frame.
    #[arg(long, default_value_t = 200)]
    min_messages: usize,
    /// Unmeasured pings per path and size before timing (at most the case's messages).
    #[arg(long, default_value_t = 200)]
    warmup: usize,
    /// Frame sizes: `N` for N×N, or `WxH`.
    #[arg(long, value_delimiter = ',', default_value = "64,128,640x480")]
    sizes: Vec<Size>,
    /// Interleaved rounds: the latency samples are split over them, and each
    /// round sends one burst per path.
    #[arg(long, default_value_t = 5)]
    rounds: usize,
    /// Seconds per size for latency and again for throughput; later rounds
    /// are skipped once it is spent (both paths always get the same rounds).
    #[arg(long, default_value_t = 3.0)]
    budget_s: f64,
    /// The launch profile of the end-to-end run (the real processes with the
    /// shipped CPU checkpoint); `none` skips it. Run from the repository root.
    #[arg(long, default_value = "deploy/profiles/single-host.json5")]
    e2e_profile: String,
    /// Episodes of the end-to-end run.
    #[arg(long, default_value_t = 3)]
    e2e_episodes: u32,
}

/// An image size in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Size {
    width: u32,
    height: u32,
}

impl std::str::FromStr for Size {
    type Err = String;
    fn from_str(s: &str) -> Result<Size, String> {
        let side = |v: &str| -> Result<u32, String> {
            match v.trim().parse::<u32>() {
                Ok(n) if (1..=asor_proto::codec::MAX_IMAGE_SIDE).contains(&n) => Ok(n),
                _ => Err(format!(
                    "bad image side {v:?} (1 ..= {})",
                    asor_proto::codec::MAX_IMAGE_SIDE
                )),
            }
        };
        let (w, h) = match s.split_once('x') {
            Some((w, h)) => (side(w)?, side(h)?),
            None => (side(s)?, side(s)?),
        };
        Ok(Size {
            width: w,
            height: h,
        })
    }
}

impl std::fmt::Display for Size {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}x{}", self.width, self.height)
    }
}

/// The value below which `p` percent of `sorted` lie, by the nearest-rank
/// method: the smallest sample with at least `p`% of the samples at or below
/// it. `p` is clamped to 0 ..= 100; NaN for no samples.
fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let n = sorted.len();
    let rank = (p.clamp(0.0, 100.0) / 100.0 * n as f64).ceil() as usize;
    sorted[rank.clamp(1, n) - 1]
}

fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    percentile(&v, 50.0)
}

fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "unknown".into())
}

fn cpu_model() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = info
        .lines()
        .find(|l| l.starts_with("model name"))
        .and_then(|l| l.split(':').nth(1))
        .map(|s| s.trim().to_owned())
        .unwrap_or_else(|| "unknown CPU".into());
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    format!("{model}, {cores} cores")
}

fn free_port() -> Res<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

/// The two paths under test.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Path {
    Ours,
    Raw,
}

/// The raw path's subscriber: Zenoh's default FIFO channel, as ours uses.
type RawSub = zenoh::pubsub::Subscriber<FifoChannelHandler<Sample>>;

/// Both paths' senders and receivers, over one pair of sessions.
struct Bus {
    ours_tx: Publisher<Frame>,
    ours_rx: Arc<Subscriber<Frame>>,
    raw_session: zenoh::Session,
    raw_key: KeyExpr<'static>,
    raw_rx: Arc<RawSub>,
    /// The next sequence number of each path; receivers skip anything older
    /// than what they wait for (late warm-up retries).
    seq: [u64; 2],
}

/// What one case sends: the frame (ours) and raw bytes of the same length.
struct Payload {
    frame: Frame,
    raw: Vec<u8>,
}

impl Payload {
    fn new(size: Size) -> Payload {
        let n = size.width as usize * size.height as usize * 3;
        // Not all zeros, so nothing on the way can special-case the content.
        let rgb = (0..n).map(|i| (i * 31 % 251) as u8).collect();
        let frame = Frame {
            header: Header::new("bench"),
            width: size.width,
            height: size.height,
            rgb,
        };
        let raw = encode(&frame);
        Payload { frame, raw }
    }

    fn bytes(&self) -> usize {
        self.raw.len()
    }
}

impl Bus {
    async fn open(port: u16) -> Res<(Bus, Node, Node)> {
        let ep = format!("tcp/127.0.0.1:{port}");
        let listening = RuntimeConfig {
            listen: vec![ep.clone()],
            connect: vec!["none".into()],
            ..RuntimeConfig::loopback("bench")
        };
        let dialling = RuntimeConfig {
            listen: vec!["none".into()],
            connect: vec![ep],
            ..RuntimeConfig::loopback("bench")
        };
        let tx = Node::open(&listening, "bench-tx").await?;
        let rx = Node::open(&dialling, "bench-rx").await?;
        let ours_rx = Arc::new(rx.subscriber(asor_proto::keys::CAMERA_FRAME).await?);
        let ours_tx = tx
            .publisher(asor_proto::keys::CAMERA_FRAME, Delivery::Reliable)
            .await?;
        let raw_key = KeyExpr::try_from(asor_proto::keys::bench_raw(tx.robot(), "frame"))?;
        let raw_rx = Arc::new(rx.session().declare_subscriber(raw_key.clone()).await?);
        let bus = Bus {
            ours_tx,
            ours_rx,
            raw_session: tx.session().clone(),
            raw_key,
            raw_rx,
            seq: [0; 2],
        };
        Ok((bus, tx, rx))
    }

    fn next_seq(&mut self, path: Path) -> u64 {
        let s = &mut self.seq[path as usize];
        *s += 1;
        *s
    }

    /// Sends message `seq` on `path`. Ours encodes the frame; raw copies
    /// the payload into a fresh `Vec` (what any producer of bytes does) and
    /// stamps `seq` into its first 8 bytes.
    async fn send(&self, path: Path, p: &mut Payload, seq: u64) -> Res<()> {
        match path {
            Path::Ours => {
                p.frame.header.seq = seq;
                self.ours_tx.put(&p.frame).await?;
            }
            Path::Raw => {
                let mut b = p.raw.clone();
                b[..8].copy_from_slice(&seq.to_le_bytes());
                self.raw_session
                    .put(&self.raw_key, b)
                    .congestion_control(CongestionControl::Block)
                    .await?;
            }
        }
        Ok(())
    }

    fn rx(&self, path: Path) -> Rx {
        match path {
            Path::Ours => Rx::Ours(self.ours_rx.clone()),
            Path::Raw => Rx::Raw(self.raw_rx.clone()),
        }
    }
}

/// A receiving end that can move into a task.
#[derive(Clone)]
enum Rx {
    Ours(Arc<Subscriber<Frame>>),
    Raw(Arc<RawSub>),
}

impl Rx {
    /// The sequence number of the next message, and its size in bytes
    /// (pixels for ours, payload for raw).
    async fn next(&self) -> Res<(u64, usize)> {
        match tokio::time::timeout(LOST, self.next_unbounded()).await {
            Ok(r) => r,
            Err(_) => Err(format!("no message within {LOST:?}").into()),
        }
    }

    async fn next_unbounded(&self) -> Res<(u64, usize)> {
        match self {
            Rx::Ours(s) => {
                let f = s.recv().await?;
                Ok((f.header.seq, f.rgb.len()))
            }
            Rx::Raw(s) => {
                let sample = s.recv_async().await?;
                let mut seq = [0; 8];
                sample.payload().reader().read_exact(&mut seq)?;
                Ok((u64::from_le_bytes(seq), sample.payload().len()))
            }
        }
    }

    /// Waits for message `seq`, skipping older ones.
    async fn until(&self, seq: u64) -> Res<()> {
        loop {
            let (got, _) = self.next().await?;
            if got == seq {
                return Ok(());
            }
            if got > seq {
                return Err(format!("message {seq} lost (got {got})").into());
            }
        }
    }
}

/// One-way hop latency of `n` messages sent one at a time, in microseconds.
async fn latency(bus: &mut Bus, path: Path, p: &mut Payload, n: usize) -> Res<Vec<f64>> {
    let rx = bus.rx(path);
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        let seq = bus.next_seq(path);
        let t = Instant::now();
        bus.send(path, p, seq).await?;
        rx.until(seq).await?;
        out.push(t.elapsed().as_secs_f64() * 1e6);
    }
    Ok(out)
}

/// Messages per second of a burst of `n` sent back-to-back, from the first
/// send until the last message is received.
async fn burst(bus: &mut Bus, path: Path, p: &mut Payload, n: usize) -> Res<f64> {
    let first = bus.seq[path as usize] + 1;
    let last = first + n as u64 - 1;
    let rx = bus.rx(path);
    let expect = match path {
        Path::Ours => p.frame.rgb.len(),
        Path::Raw => p.bytes(),
    };
    // The receiver runs as its own task, so decoding overlaps sending as it
    // would between two processes; the subscriber's FIFO (256) holds the rest.
    let receiver = tokio::spawn(drain(rx, first, last, expect));
    let t = Instant::now();
    for _ in 0..n {
        let seq = bus.next_seq(path);
        bus.send(path, p, seq).await?;
    }
    let (end, count) = receiver.await??;
    if count != n {
        return Err(format!("burst of {n}: {count} received").into());
    }
    Ok(n as f64 / end.duration_since(t).as_secs_f64())
}

/// Receives messages `first ..= last`, each of `expect` bytes: when the last
/// arrived, and how many did.
async fn drain(rx: Rx, first: u64, last: u64, expect: usize) -> Res<(Instant, usize)> {
    let mut count = 0;
    loop {
        let (seq, len) = rx.next().await?;
        if seq < first {
            continue;
        }
        if len != expect {
            return Err(format!("message {seq}: {len} bytes, want {expect}").into());
        }
        count += 1;
        if seq == last {
            return Ok((Instant::now(), count));
        }
    }
}

/// Pings until the first message gets through (the subscription may still
/// be propagating), then `n` more.
async fn warm_up(bus: &mut Bus, path: Path, p: &mut Payload, n: usize) -> Res<()> {
    let rx = bus.rx(path);
    let start = Instant::now();
    loop {
        let seq = bus.next_seq(path);
        bus.send(path, p, seq).await?;
        let got = tokio::time::timeout(Duration::from_millis(200), rx.until(seq)).await;
        match got {
            Ok(r) => break r?,
            Err(_) if start.elapsed() < LOST => continue,
            Err(_) => return Err(format!("{path:?}: no subscriber matched within {LOST:?}").into()),
        }
    }
    latency(bus, path, p, n).await?;
    Ok(())
}

/// Mean encode + strict decode time of one frame, in microseconds, off the bus.
fn codec_us(p: &Payload, n: usize) -> Res<f64> {
    let t = Instant::now();
    for _ in 0..n {
        let bytes = encode(&p.frame);
        let f: Frame = decode(&bytes)?;
        std::hint::black_box(f);
    }
    Ok(t.elapsed().as_secs_f64() * 1e6 / n as f64)
}

/// Both paths' measurements of one size.
struct Row {
    size: Size,
    bytes: usize,
    messages: usize,
    codec_us: f64,
    /// Latency samples in microseconds, sorted; `[ours, raw]`.
    lat: [Vec<f64>; 2],
    /// Messages per second of each burst; `[ours, raw]`.
    rate: [Vec<f64>; 2],
}

impl Row {
    fn p(&self, path: Path, q: f64) -> f64 {
        percentile(&self.lat[path as usize], q)
    }
    fn rate(&self, path: Path) -> f64 {
        median(&self.rate[path as usize])
    }
}

/// The paths in the order round `r` runs them.
fn order(r: usize) -> [Path; 2] {
    if r.is_multiple_of(2) {
        [Path::Ours, Path::Raw]
    } else {
        [Path::Raw, Path::Ours]
    }
}

async fn bench_size(bus: &mut Bus, a: &Args, size: Size) -> Res<Row> {
    let mut p = Payload::new(size);
    let bytes = p.bytes();
    let messages =
        (a.messages * REFERENCE_BYTES / bytes).clamp(a.min_messages.min(a.messages), a.messages);
    let rounds = a.rounds.max(1);
    let per_round = messages.div_ceil(rounds);
    let codec = codec_us(&p, messages.min(200))?;
    for path in [Path::Ours, Path::Raw] {
        warm_up(bus, path, &mut p, a.warmup.min(messages)).await?;
    }
    let budget = Duration::from_secs_f64(a.budget_s.max(0.0));
    let mut row = Row {
        size,
        bytes,
        messages,
        codec_us: codec,
        lat: [Vec::new(), Vec::new()],
        rate: [Vec::new(), Vec::new()],
    };
    let t = Instant::now();
    let mut lat_rounds = 0;
    for r in 0..rounds {
        for path in order(r) {
            let v = latency(bus, path, &mut p, per_round).await?;
            row.lat[path as usize].extend(v);
        }
        lat_rounds += 1;
        if t.elapsed() > budget {
            break;
        }
    }
    let t = Instant::now();
    for r in 0..rounds {
        for path in order(r) {
            let v = burst(bus, path, &mut p, messages).await?;
            row.rate[path as usize].push(v);
        }
        if t.elapsed() > budget {
            break;
        }
    }
    for v in &mut row.lat {
        v.sort_by(f64::total_cmp);
    }
    println!(
        "{size}: {bytes} B/message; codec (encode + strict decode) {codec:.1} µs; \
         latency {} samples/path in {lat_rounds} rounds, throughput {} bursts of {messages}/path",
        row.lat[0].len(),
        row.rate[0].len()
    );
    Ok(row)
}

fn print_tables(rows: &[Row]) {
    use Path::{Ours, Raw};
    println!("\nhop latency, µs (one-way, one message in flight; ratio = ours/raw)");
    println!(
        "{:<9} {:>8} {:>9} {:>9} {:>7} {:>9} {:>9} {:>7} {:>9}",
        "size", "bytes", "p50 ours", "p50 raw", "ratio", "p99 ours", "p99 raw", "ratio", "codec µs"
    );
    for r in rows {
        println!(
            "{:<9} {:>8} {:>9.1} {:>9.1} {:>6.2}x {:>9.1} {:>9.1} {:>6.2}x {:>9.1}",
            r.size.to_string(),
            r.bytes,
            r.p(Ours, 50.0),
            r.p(Raw, 50.0),
            r.p(Ours, 50.0) / r.p(Raw, 50.0),
            r.p(Ours, 99.0),
            r.p(Raw, 99.0),
            r.p(Ours, 99.0) / r.p(Raw, 99.0),
            r.codec_us
        );
    }
    println!(
        "\nthroughput (burst, reliable + blocking; median over bursts; MB = 10^6 B; ratio = ours/raw)"
    );
    println!(
        "{:<9} {:>8} {:>6} {:>10} {:>10} {:>9} {:>9} {:>7}",
        "size", "bytes", "burst", "msg/s ours", "msg/s raw", "MB/s ours", "MB/s raw", "ratio"
    );
    for r in rows {
        let mb = |rate: f64| rate * r.bytes as f64 / 1e6;
        println!(
            "{:<9} {:>8} {:>6} {:>10.0} {:>10.0} {:>9.1} {:>9.1} {:>6.2}x",
            r.size.to_string(),
            r.bytes,
            r.messages,
            r.rate(Ours),
            r.rate(Raw),
            mb(r.rate(Ours)),
            mb(r.rate(Raw)),
            r.rate(Ours) / r.rate(Raw)
        );
    }
}

/// One line: how far ours is from raw, at the worst size for each measure.
fn verdict(rows: &[Row]) -> String {
    use Path::{Ours, Raw};
    fn worst(rows: &[Row], f: impl Fn(&Row) -> f64, high: bool) -> Option<(f64, &Row)> {
        let key = |r: &&Row| if high { f(r) } else { -f(r) };
        rows.iter()
            .max_by(|a, b| key(a).total_cmp(&key(b)))
            .map(|r| (f(r), r))
    }
    let lat = worst(rows, |r| r.p(Ours, 50.0) / r.p(Raw, 50.0), true);
    let tput = worst(rows, |r| r.rate(Ours) / r.rate(Raw), false);
    let (Some((lr, lrow)), Some((tr, trow))) = (lat, tput) else {
        return "verdict: nothing measured".into();
    };
    let gap = lrow.p(Ours, 50.0) - lrow.p(Raw, 50.0);
    let within = lr <= 1.10 && tr >= 0.90;
    format!(
        "verdict: {}: worst p50 latency {lr:.2}x raw at {} (+{gap:.0} µs; encode + decode alone {:.0} µs), \
         worst throughput {tr:.2}x raw at {}",
        if within {
            "ours is on par with raw Zenoh (within 10 %)"
        } else {
            "ours is measurably slower than raw Zenoh"
        },
        lrow.size,
        lrow.codec_us,
        trow.size
    )
}

#[tokio::main]
async fn main() -> std::process::ExitCode {
    let a = <Args as clap::Parser>::parse();
    asor_runtime::init_tracing();
    match run(&a).await {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("asor-bus-bench: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}

async fn run(a: &Args) -> Res<()> {
    let port = free_port()?;
    println!("machine: {}", cpu_model());
    println!("load average at start: {}", loadavg());
    println!(
        "paths: ours = Publisher<Frame> (Delivery::Reliable) -> Subscriber<Frame>, strict codec; \
         raw = session.put(key, Vec<u8>) with CongestionControl::Block -> FIFO subscriber, no codec"
    );
    println!(
        "bus: two sessions in this process, tcp/127.0.0.1:{port} (one listens, one dials), multicast scouting off"
    );
    let (mut bus, tx, rx) = Bus::open(port).await?;
    let mut rows = Vec::new();
    for &size in &a.sizes {
        rows.push(bench_size(&mut bus, a, size).await?);
    }
    print_tables(&rows);
    println!("\n{}", verdict(&rows));
    drop(bus);
    tx.close().await?;
    rx.close().await?;
    if a.e2e_profile != "none" {
        e2e(a)?;
    }
    println!("load average at end: {}", loadavg());
    Ok(())
}

/// The end-to-end camera → command latency: `asor up` (the `asor` binary
/// beside this one) runs the profile's real processes on a private router
/// for a few episodes; the arm bridge measured every frame's capture →
/// command latency, and the launcher's `summary.json` holds the percentiles.
fn e2e(a: &Args) -> Res<()> {
    let exe = std::env::current_exe()?;
    let asor = exe.with_file_name(format!("asor{}", std::env::consts::EXE_SUFFIX));
    if !asor.is_file() {
        return Err(format!(
            "{} is not built (cargo build --release --workspace)",
            asor.display()
        )
        .into());
    }
    let run_dir = std::env::temp_dir().join(format!("asor-bus-bench-e2e-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&run_dir);
    let router = format!("tcp/127.0.0.1:{}", free_port()?);
    let episodes = a.e2e_episodes.to_string();
    println!(
        "\nend to end: asor up {} --episodes {episodes} (push the red bowl, clutter 2-3, lockstep, CPU checkpoint) ...",
        a.e2e_profile
    );
    let out = std::process::Command::new(&asor)
        .args(["up", &a.e2e_profile, "--router", &router, "--run-dir"])
        .arg(&run_dir)
        .args([
            "--episodes",
            &episodes,
            "--task",
            "push the red bowl from left to right",
            "--clutter",
            "2-3",
            "--seed",
            "1",
            "--max-seconds",
            "12",
            "--rerun",
            "off",
        ])
        .env("RUST_LOG", "warn")
        .output()?;
    if !out.status.success() {
        return Err(format!("asor up failed: {}", String::from_utf8_lossy(&out.stderr)).into());
    }
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("summary.json"))?)?;
    let l = &summary["latency"];
    println!(
        "camera capture -> arm command, {} frames, 7 processes on loopback: p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms ({} of {} episodes succeeded)",
        l["frames"],
        l["p50_ms"].as_f64().unwrap_or(f64::NAN),
        l["p99_ms"].as_f64().unwrap_or(f64::NAN),
        l["max_ms"].as_f64().unwrap_or(f64::NAN),
        summary["successes"],
        summary["episodes"]
    );
    let _ = std::fs::remove_dir_all(&run_dir);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentile_is_nearest_rank() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(percentile(&v, 50.0), 50.0);
        assert_eq!(percentile(&v, 99.0), 99.0);
        assert_eq!(percentile(&v, 99.5), 100.0);
        assert_eq!(percentile(&v, 100.0), 100.0);
        assert_eq!(percentile(&v, 0.0), 1.0);
        assert_eq!(percentile(&v, 150.0), 100.0);

        let odd = [10.0, 20.0, 30.0];
        assert_eq!(percentile(&odd, 50.0), 20.0);
        assert_eq!(percentile(&odd, 99.0), 30.0);
        assert_eq!(percentile(&odd, 33.0), 10.0);
        assert_eq!(percentile(&odd, 34.0), 20.0);
        assert_eq!(percentile(&[7.0], 99.0), 7.0);
        assert!(percentile(&[], 50.0).is_nan());
    }

    #[test]
    fn sizes_parse() {
        let s = |v: &str| v.parse::<Size>();
        assert_eq!(
            s("64"),
            Ok(Size {
                width: 64,
                height: 64
            })
        );
        assert_eq!(
            s("640x480"),
            Ok(Size {
                width: 640,
                height: 480
            })
        );
        assert!(s("0").is_err());
        assert!(s("64x").is_err());
        assert!(s("5000").is_err());
    }
}
