//! The pipeline launcher: `asor up`, `asor down`, `asor status`,
//! `asor task` and `asor demo` (the `asor` command dispatches to it).
//!
//! `asor up PROFILE` hosts the Zenoh router in-process (unless the profile
//! names none), starts the profile's services one after the other (each once
//! the previous one's liveliness token is seen), restarts those that exit
//! with a back-off, and stops them in reverse order on Ctrl-C / SIGTERM, on
//! `asor down`, or when `--episodes` are done. A hosted router may also
//! listen for, and dial, other hosts' routers (`router_listen`,
//! `router_connect`); its services are then its clients. The decisions are pure
//! ([`supervisor`], [`driver`]); this module does the I/O.

pub mod certs;
mod children;
pub mod driver;
pub mod hang;
pub mod inputs;
pub mod merge;
pub use asor_profile as profile;
pub mod recorder;
pub mod replace;
pub mod status;
pub mod supervisor;

use anyhow::{Context, Result, bail};
use asor_proto::acl;
use asor_proto::keys::{self, Name};
use asor_proto::{Header, TaskMsg, TaskSpec};
use asor_runtime::{Delivery, Mode, Node, RuntimeConfig, Shutdown, VizTarget, WebArgs, WebViewer};
use children::{ChildHandle, Exited};
use clap::ValueEnum;
use profile::{CommonFlags, Profile, ServiceSpec};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime};
use supervisor::{Action, Exit, Supervisor};
use tokio::sync::mpsc;
use zenoh::sample::SampleKind;

/// How long a stopped child may take before it is killed.
pub const STOP_GRACE: Duration = Duration::from_secs(5);

/// `asor up`.
#[derive(Debug, Clone, clap::Args)]
pub struct UpArgs {
    /// Launch profile (JSON5), e.g. deploy/profiles/single-host.json5.
    pub profile: PathBuf,
    /// Run directory: logs/, the services' .rrd files, pipeline.rrd, summary.json.
    #[arg(long, default_value = "runs/latest")]
    pub run_dir: PathBuf,
    /// Host the router on this endpoint instead of the profile's.
    #[arg(long)]
    pub router: Option<String>,
    /// Let the hosted router also listen here, for other hosts' routers
    /// (replaces the profile's `router_listen`; comma-separated or repeated;
    /// `none` for none). E.g. tcp/192.168.1.10:7447 on the robot host.
    #[arg(long, value_delimiter = ',', value_name = "ENDPOINT")]
    pub router_listen: Option<Vec<String>>,
    /// Let the hosted router dial these routers of other hosts, and redial
    /// them after a cut (replaces the profile's `router_connect`; `none` for
    /// none). E.g. tcp/192.168.1.10:7447 on the compute host.
    #[arg(long, value_delimiter = ',', value_name = "ENDPOINT")]
    pub router_connect: Option<Vec<String>>,
    /// Certificates of the deployment (`asor certs init DIR`), or `auto`
    /// (a CA made for the run in RUN_DIR/certs); replaces the profile's
    /// `tls`. TLS is on unless the profile or --plain-tcp turns it off.
    #[arg(long, value_name = "DIR|auto", conflicts_with = "plain_tcp")]
    pub tls: Option<String>,
    /// Plain TCP, no TLS and no authentication: anyone who reaches the
    /// router may drive the arm. Loopback endpoints only.
    #[arg(long)]
    pub plain_tcp: bool,
    /// Where the services' Rerun logs go; `web`: the launcher serves the
    /// Rerun web viewer and every service streams to it live.
    #[arg(long, value_enum, default_value = "save")]
    pub rerun: VizTarget,
    /// Where `--rerun web` serves.
    #[command(flatten)]
    pub web: WebArgs,
    /// Log images only for every n-th frame.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
    pub image_every: u64,
    /// Override a service flag: SERVICE.FLAG=VALUE (e.g. motor.checkpoint=runs/x); repeatable.
    #[arg(long = "set", value_name = "SERVICE.FLAG=VALUE")]
    pub set: Vec<String>,
    /// Run this many episodes, print the results and stop.
    #[arg(long)]
    pub episodes: Option<u64>,
    /// The task of the episodes.
    #[arg(long, default_value = "pick up the red bowl")]
    pub task: String,
    /// Distractors beside the target (passed to the sim service): `none`, `N` or `N-M`.
    #[arg(long)]
    pub clutter: Option<String>,
    /// Scene seed (passed to the sim service).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Simulated time limit per episode (passed to the sim service; the driver waits 3x + 60 s).
    #[arg(long)]
    pub max_seconds: Option<f64>,
    /// Do not record the pipeline's inputs. By default the frames the policy
    /// reads, each with the command that answered it, and the episodes'
    /// tasks go to RUN_DIR/inputs, a dataset `asor replay` runs another
    /// checkpoint on (a PNG of about 9 KB a frame at 64², written off the pipeline's
    /// path: the recorder drops what it cannot keep up with, and counts it).
    #[arg(long)]
    pub no_record: bool,
    /// Directory of the service binaries (default: next to the `asor` executable).
    #[arg(long, hide = true)]
    pub bin_dir: Option<PathBuf>,
}

/// The certificate directory of a TLS profile, as an absolute path (the
/// children get it): the profile's, or for `auto` the run directory's
/// `certs/`, made on first use. `None` on plain TCP.
fn tls_dir(profile: &Profile, run_dir: &Path) -> Result<Option<PathBuf>> {
    let dir = match &profile.security {
        profile::Security::PlainTcp => return Ok(None),
        profile::Security::Tls(profile::TlsSource::Dir(d)) => {
            if !d.join(asor_runtime::tls::CA_FILE).is_file() {
                bail!(
                    "TLS: {} holds no {} (make the certificates with `asor certs init {}`)",
                    d.display(),
                    asor_runtime::tls::CA_FILE,
                    d.display()
                );
            }
            d.clone()
        }
        profile::Security::Tls(profile::TlsSource::Auto) => {
            let d = run_dir.join("certs");
            if !d.join(asor_runtime::tls::CA_FILE).is_file() {
                let host = certs::Host {
                    name: profile.host.clone(),
                    addresses: Vec::new(),
                };
                certs::init(&d, &[host])
                    .with_context(|| format!("making certificates in {}", d.display()))?;
            }
            d
        }
    };
    Ok(Some(
        std::path::absolute(&dir).with_context(|| dir.display().to_string())?,
    ))
}

/// `asor down`.
#[derive(Debug, Clone, clap::Args)]
pub struct DownArgs {
    #[command(flatten)]
    pub bus: RuntimeConfig,
    /// Seconds to wait for a launcher to hear the request and to stop.
    #[arg(long, default_value_t = 60.0)]
    pub wait: f64,
}

/// `asor status`.
#[derive(Debug, Clone, clap::Args)]
pub struct StatusArgs {
    #[command(flatten)]
    pub bus: RuntimeConfig,
    /// Seconds to listen to health reports.
    #[arg(long, default_value_t = 2.0)]
    pub seconds: f64,
}

/// `asor replace`.
#[derive(Debug, Clone, clap::Args)]
pub struct ReplaceArgs {
    /// The services, by their profile names (comma-separated or repeated).
    #[arg(value_delimiter = ',', required = true)]
    pub services: Vec<String>,
    /// Change a flag of the new instances: FLAG=VALUE (each named service
    /// whose profile args have it, else each named service) or
    /// SERVICE.FLAG=VALUE; repeatable. A new `checkpoint` replaces every
    /// stage of the old checkpoint together.
    #[arg(long = "set", value_name = "[SERVICE.]FLAG=VALUE")]
    pub set: Vec<String>,
    /// Seconds to wait for the launcher's answer.
    #[arg(long, default_value_t = 180.0)]
    pub wait: f64,
    #[command(flatten)]
    pub bus: RuntimeConfig,
}

/// `asor task`.
#[derive(Debug, Clone, clap::Args)]
pub struct TaskArgs {
    /// The task sentence, e.g. "pick up the red bowl".
    pub task: String,
    /// Episode id of the task.
    #[arg(long, default_value_t = 1)]
    pub episode: u64,
    /// Republish every second for this many seconds (0: once).
    #[arg(long, default_value_t = 0.0)]
    pub repeat_for: f64,
    /// Seconds to wait for a subscriber.
    #[arg(long, default_value_t = 10.0)]
    pub wait: f64,
    #[command(flatten)]
    pub bus: RuntimeConfig,
}

/// `asor demo`.
#[derive(Debug, Clone, clap::Args)]
pub struct DemoArgs {
    /// Episodes.
    #[arg(long, default_value_t = 3)]
    pub episodes: u64,
    /// The task (the shipped checkpoint's best in clutter: 8/20 in `asor eval`).
    #[arg(long, default_value = "push the red bowl from left to right")]
    pub task: String,
    /// Distractors beside the target.
    #[arg(long, default_value = "2-3")]
    pub clutter: String,
    /// Simulated time limit per episode (s).
    #[arg(long, default_value_t = 30.0)]
    pub max_seconds: f64,
    /// Scene seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Run directory (recreated).
    #[arg(long, default_value = "runs/demo")]
    pub run_dir: PathBuf,
    /// The profile.
    #[arg(long, default_value = "deploy/profiles/single-host.json5")]
    pub profile: PathBuf,
    /// Where the log goes: `save` (one merged `.rrd`), or `web` (watch it
    /// live in a browser; the viewer stays up after the episodes until Ctrl-C).
    #[arg(long, value_enum, default_value = "save")]
    pub rerun: VizTarget,
    /// Where `--rerun web` serves.
    #[command(flatten)]
    pub web: WebArgs,
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")
}

fn secs(s: f64, what: &str) -> Result<Duration> {
    Duration::try_from_secs_f64(s).map_err(|_| anyhow::anyhow!("{what}: {s} is not a duration"))
}

/// Runs `asor up` until a signal, `asor down` or the episodes' end.
pub fn up_cmd(args: UpArgs) -> Result<()> {
    runtime()?.block_on(async {
        let shutdown = asor_runtime::shutdown_on_signal();
        up(args, shutdown).await.map(|_| ())
    })
}

/// `asor demo`: the single-host profile, a few episodes in clutter, one recording.
pub fn demo_cmd(a: DemoArgs) -> Result<()> {
    if !a.profile.is_file() {
        bail!(
            "{} not found: run `asor demo` from the repository root",
            a.profile.display()
        );
    }
    let ck = Path::new("models/asor-ea-cpu");
    if !ck.join("config.json").is_file() {
        bail!(
            "the shipped checkpoint {} is missing: run `asor demo` from the repository root",
            ck.display()
        );
    }
    if a.run_dir.exists() {
        std::fs::remove_dir_all(&a.run_dir)
            .with_context(|| format!("removing {}", a.run_dir.display()))?;
    }
    let args = UpArgs {
        profile: a.profile,
        run_dir: a.run_dir.clone(),
        router: None,
        router_listen: None,
        router_connect: None,
        tls: None,
        plain_tcp: false,
        rerun: a.rerun,
        web: a.web,
        image_every: 1,
        set: Vec::new(),
        episodes: Some(a.episodes),
        task: a.task,
        clutter: Some(a.clutter),
        seed: Some(a.seed),
        max_seconds: Some(a.max_seconds),
        no_record: false,
        bin_dir: None,
    };
    let rrd = runtime()?.block_on(async {
        let shutdown = asor_runtime::shutdown_on_signal();
        up(args, shutdown).await
    })?;
    match rrd {
        Some(p) => println!(
            "recording: {p}\nopen it with: pip install rerun-sdk==0.36.3; rerun {p}",
            p = p.display()
        ),
        None => println!("no recording was written"),
    }
    Ok(())
}

/// Why `up` stopped.
#[derive(Debug)]
enum Stopped {
    Signal,
    Down,
    EpisodesDone,
}

fn unix_ms() -> u128 {
    SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .map(|d| d.as_millis())
        .unwrap_or(0)
}

fn unix_ns() -> u64 {
    SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

/// One task sentence, of an object the simulator has.
fn parse_task(s: &str) -> Result<TaskSpec> {
    let parts: Vec<&str> = s
        .split(',')
        .map(str::trim)
        .filter(|t| !t.is_empty())
        .collect();
    let [one] = parts[..] else {
        bail!("give one task, not {}", parts.len());
    };
    let t: TaskSpec = one.parse().with_context(|| format!("{one:?}"))?;
    if asor_world::ObjectKind::find(t.shape, t.colour).is_none() {
        bail!(
            "there is no {} {} in the object set",
            t.colour.name(),
            t.shape.name()
        );
    }
    Ok(t)
}

fn bin_dir(args: &UpArgs) -> Result<PathBuf> {
    if let Some(d) = &args.bin_dir {
        return Ok(d.clone());
    }
    let exe = std::env::current_exe().context("finding the asor executable")?;
    Ok(exe
        .parent()
        .context("the asor executable has no directory")?
        .to_path_buf())
}

/// The profile as this run will use it: overrides applied, episode flags
/// passed to the simulator.
pub fn prepare_profile(args: &UpArgs) -> Result<Profile> {
    let mut p = Profile::load(&args.profile)?;
    if let Some(r) = &args.router {
        profile::check_endpoint(r).map_err(|e| anyhow::anyhow!("--router: {e}"))?;
        p.router = Some(r.clone());
    }
    let none_is_empty = |v: &Option<Vec<String>>| {
        v.as_ref()
            .map(|l| l.iter().filter(|e| e.as_str() != "none").cloned().collect())
    };
    p.set_links(
        none_is_empty(&args.router_listen),
        none_is_empty(&args.router_connect),
    )
    .map_err(anyhow::Error::msg)?;
    if args.tls.is_some() || args.plain_tcp {
        let s = profile::Security::from_fields(args.tls.as_deref(), args.plain_tcp)
            .map_err(anyhow::Error::msg)?;
        p.set_security(s).map_err(anyhow::Error::msg)?;
    }
    p.apply_overrides(&args.set).map_err(anyhow::Error::msg)?;
    let passed = [
        ("clutter", args.clutter.clone()),
        ("seed", args.seed.map(|s| s.to_string())),
        ("max-seconds", args.max_seconds.map(|s| s.to_string())),
    ];
    if let Some(c) = &args.clutter {
        c.parse::<asor_world::Clutter>().context("--clutter")?;
    }
    // The simulator is whatever joins the bus as `sim` (a stand-in in tests).
    match p.service_named("sim") {
        Some(sim) => {
            for (flag, v) in &passed {
                if let Some(v) = v {
                    profile::set_flag(&mut sim.args, flag, v);
                }
            }
        }
        None if passed.iter().any(|(_, v)| v.is_some()) => {
            tracing::warn!(
                "this profile runs no simulator: --clutter, --seed and --max-seconds go to the sim service elsewhere"
            );
        }
        None => {}
    }
    Ok(p)
}

/// `asor up`; returns the merged recording's path, if one was written.
pub async fn up(args: UpArgs, mut shutdown: Shutdown) -> Result<Option<PathBuf>> {
    let profile = prepare_profile(&args)?;
    let task = match args.episodes {
        Some(0) => bail!("--episodes must be at least 1"),
        Some(_) => Some(parse_task(&args.task).context("--task")?),
        None => None,
    };
    let bins = bin_dir(&args)?;
    let launch_start = SystemTime::now();
    let run_dir = &args.run_dir;
    let logs = run_dir.join("logs");
    std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
    let recording_id = format!("{}-{}", profile.name, unix_ms());
    // Under `--rerun web` the launcher serves the viewer and the services
    // stream to it (kept alive to the end of `up`).
    let web = if args.rerun == VizTarget::Web {
        let w = WebViewer::serve(&args.web, &recording_id, &recording_id)?;
        println!("Rerun web viewer: {}", w.url);
        Some(w)
    } else {
        None
    };
    let (rerun, rerun_url) = match &web {
        Some(_) => ("connect".to_owned(), Some(args.web.grpc_url())),
        None => (
            VizTarget::to_possible_value(&args.rerun)
                .map(|v| v.get_name().to_owned())
                .unwrap_or_else(|| "save".into()),
            None,
        ),
    };

    let tls_dir = tls_dir(&profile, run_dir)?;
    // The launcher's own node: the router itself, or a peer of an external one.
    let mut bus = match &profile.router {
        Some(ep) => RuntimeConfig {
            mode: Some(Mode::Router),
            listen: std::iter::once(ep.clone())
                .chain(profile.router_listen.iter().cloned())
                .collect(),
            connect: if profile.router_connect.is_empty() {
                vec!["none".into()]
            } else {
                profile.router_connect.clone()
            },
            // Clients need no gossip; off, no peer that joins (`asor status`)
            // is told the other host's loopback addresses.
            gossip: (profile.service_mode == profile::ServiceMode::Client).then_some(false),
            ..RuntimeConfig::loopback(profile.robot.as_str())
        },
        None => RuntimeConfig {
            zenoh_config: profile.zenoh_config.clone(),
            ..RuntimeConfig::loopback(profile.robot.as_str())
        },
    };
    if let Some(dir) = &tls_dir {
        bus.tls_dir = Some(dir.clone());
        if profile.router.is_some() {
            // The hosted router presents its host's certificate (other
            // hosts' routers are granted relaying by that name) and
            // enforces the grants, deny by default.
            bus.tls_identity = Some(format!("{}{}", acl::ROUTER_PREFIX, profile.host));
            let hosts = certs::router_hosts(dir)?;
            bus.acl = Some(asor_runtime::tls::acl_json(&profile.robot, &hosts));
        } else {
            bus.tls_identity = Some(acl::LAUNCHER.to_owned());
        }
    }
    let node = Arc::new(Node::open(&bus, "launcher").await.with_context(
        || match &profile.router {
            Some(ep) if profile.router_listen.is_empty() => {
                format!("hosting the router on {ep} (is another launcher or zenohd running?)")
            }
            Some(ep) => format!(
                "hosting the router on {ep} and {} (is another launcher or zenohd running, and is each address this host's?)",
                profile.router_listen.join(", ")
            ),
            None => "joining the bus".to_owned(),
        },
    )?);
    // A router that enforces access control reports what it refused
    // (`acl_denied` in `asor status`).
    let _health = match bus.acl {
        Some(_) => Some(
            node.spawn_health(Duration::from_secs(1), shutdown.clone())
                .await?,
        ),
        None => None,
    };
    match &profile.router {
        Some(ep) => println!(
            "router on {ep}{}{}; profile {}; run dir {}",
            links("listening also on", &profile.router_listen),
            links("dialling", &profile.router_connect),
            profile.name,
            run_dir.display()
        ),
        None => println!(
            "joined the bus; profile {}; run dir {}",
            profile.name,
            run_dir.display()
        ),
    }
    match &tls_dir {
        Some(dir) => println!(
            "mutual TLS on every link, access control by certificate name (certificates in {}; operator commands take --tls-dir {} or ASOR_TLS_DIR)",
            dir.display(),
            dir.display()
        ),
        None => {
            let warning = "WARNING: plain TCP: no TLS, no authentication; any process that reaches the router can drive the arm (loopback only)";
            eprintln!("{warning}");
            tracing::warn!("{warning}");
        }
    }
    let connect = profile.router.as_deref().map(profile::dial_endpoint);
    let zenoh_config = match (&connect, profile.service_mode) {
        (Some(router), profile::ServiceMode::Client) => {
            let path = run_dir.join("zenoh-client.json5");
            std::fs::write(&path, profile::client_zenoh_config(router))
                .with_context(|| format!("writing {}", path.display()))?;
            Some(path)
        }
        _ => profile.zenoh_config.clone(),
    };
    let common = CommonFlags {
        robot: profile.robot.to_string(),
        connect,
        zenoh_config,
        tls_dir: tls_dir.clone(),
        run_dir: run_dir.clone(),
        recording_id: recording_id.clone(),
        rerun: rerun.clone(),
        rerun_url,
        image_every: args.image_every,
    };
    let mut children: Vec<Child<'_>> = profile
        .services
        .iter()
        .map(|s| Child {
            program: s.bin.program(&bins),
            args: s.args.clone(),
            argv: profile::child_args(&common, s),
            log: logs.join(format!("{}.log", s.name)),
            spec: s,
            handle: None,
            generation: 0,
            instance: String::new(),
        })
        .collect();
    for c in &children {
        if !c.program.is_file() {
            bail!(
                "service `{}`: {} not found (build the services: cargo build --release --workspace)",
                c.spec.name,
                c.program.display()
            );
        }
    }

    // The recorder listens before the first service starts.
    let recording = if args.no_record {
        None
    } else {
        Some(inputs::Recording::start(&node, run_dir.join(inputs::INPUTS_DIR)).await?)
    };
    let result = supervise(
        &node,
        &profile,
        &common,
        &mut children,
        task.map(|t| {
            (
                t,
                args.episodes.unwrap_or(0),
                args.max_seconds.unwrap_or(60.0),
            )
        }),
        &mut shutdown,
    )
    .await;
    // The services are stopped: what they sent is in.
    let recorded = match recording {
        Some(r) => match r.finish().await {
            Ok(report) => Some(report),
            Err(e) => {
                tracing::warn!(error = %e, "recording the inputs failed");
                None
            }
        },
        None => None,
    };
    if let Ok(n) = Arc::try_unwrap(node) {
        let _ = n.close().await;
    }
    let outcome = result?;
    if let Some(r) = &recorded {
        println!("{}", r.line());
    }

    if let Some((rows, mut lat)) = outcome.episodes {
        let task = task.unwrap_or(TaskSpec::PAPER[0]);
        let s = driver::Summary::new(
            &profile.name,
            &task,
            &recording_id,
            args.episodes.unwrap_or(0),
            &rows,
            driver::latency(&mut lat),
        );
        print!("{}", s.table());
        let path = run_dir.join("summary.json");
        std::fs::write(&path, serde_json::to_string_pretty(&s)?)
            .with_context(|| format!("writing {}", path.display()))?;
        println!("summary: {}", path.display());
    }
    let rrd = if args.rerun == VizTarget::Save {
        let inputs: Vec<PathBuf> = merge::service_rrds(run_dir)?
            .into_iter()
            .filter(|p| {
                std::fs::metadata(p)
                    .and_then(|m| m.modified())
                    .is_ok_and(|t| t >= launch_start)
            })
            .collect();
        if inputs.is_empty() {
            None
        } else {
            let out = run_dir.join(merge::PIPELINE_RRD);
            merge::merge(&inputs, &out, &recording_id)?;
            println!("merged {} recordings into {}", inputs.len(), out.display());
            Some(out)
        }
    } else {
        None
    };
    println!("stopped ({:?})", outcome.why);
    if let Some(w) = &web
        && !matches!(outcome.why, Stopped::Signal)
    {
        println!("the Rerun web viewer stays up at {} until Ctrl-C", w.url);
        shutdown.wait().await;
    }
    drop(web);
    Ok(rrd)
}

fn links(what: &str, eps: &[String]) -> String {
    if eps.is_empty() {
        String::new()
    } else {
        format!(", {what} {}", eps.join(", "))
    }
}

struct Outcome {
    why: Stopped,
    episodes: Option<(Vec<driver::EpisodeRow>, Vec<u64>)>,
}

type DriverResult = Result<(Vec<driver::EpisodeRow>, Vec<u64>)>;

/// One child of the launcher: its command line, its log, and its current start.
struct Child<'p> {
    spec: &'p ServiceSpec,
    program: PathBuf,
    /// The service's own args (the profile's, after `asor replace`'s changes).
    args: Vec<String>,
    /// The whole command line but `--instance`.
    argv: Vec<String>,
    log: PathBuf,
    handle: Option<ChildHandle>,
    /// Which start is the current one (1 for the first).
    generation: u32,
    /// The current start's instance id (`--instance`, its bus origin).
    instance: String,
}

impl Child<'_> {
    /// Starts the child again (service `index` of the profile).
    fn spawn(&mut self, index: usize, exits: &mpsc::UnboundedSender<Exited>) -> Result<()> {
        self.generation += 1;
        self.instance = replace::new_instance(unix_ns().into());
        let h = start_child(
            index,
            self.generation,
            &self.program,
            &self.argv,
            &self.instance,
            &self.log,
            exits,
        )?;
        tracing::info!(service = %self.spec.name, pid = h.pid, start = self.generation, instance = %self.instance, "started");
        self.handle = Some(h);
        Ok(())
    }

    /// The current instance's origin on the bus.
    fn origin(&self) -> Option<asor_proto::Origin> {
        asor_proto::Origin::from_hex(&self.instance)
    }

    /// Takes in an exit; whether it was the current start's (an older
    /// start's exit changes nothing).
    fn exited(&mut self, e: &Exited) -> bool {
        let current = e.generation == self.generation;
        if current {
            self.handle = None;
        }
        current
    }

    /// An error for a child that failed to start, with its log's tail.
    fn startup_error(&self, why: &str) -> anyhow::Error {
        anyhow::anyhow!(
            "service `{}` {why}; its log {} ends:\n{}",
            self.spec.name,
            self.log.display(),
            children::log_tail(&self.log, 15)
        )
    }
}

/// Starts `program` with `argv` and `--instance instance`.
fn start_child(
    index: usize,
    generation: u32,
    program: &Path,
    argv: &[String],
    instance: &str,
    log: &Path,
    exits: &mpsc::UnboundedSender<Exited>,
) -> Result<ChildHandle> {
    let mut argv = argv.to_vec();
    argv.extend(["--instance".to_owned(), instance.to_owned()]);
    children::spawn(index, generation, program, &argv, log, exits.clone())
        .map_err(|e| anyhow::anyhow!("starting {}: {e}", program.display()))
}

/// Stops the children in `order`: SIGTERM, then SIGKILL after [`STOP_GRACE`].
async fn stop_all(
    kids: &mut [Child<'_>],
    order: Vec<usize>,
    exits: &mut mpsc::UnboundedReceiver<Exited>,
) {
    for i in order {
        let Some(h) = kids[i].handle.take() else {
            continue;
        };
        h.terminate();
        let generation = h.generation;
        if wait_exit(exits, i, generation, STOP_GRACE, kids).await {
            tracing::info!(service = %kids[i].spec.name, "stopped");
            continue;
        }
        tracing::warn!(service = %kids[i].spec.name, "did not stop within {} s; killing it", STOP_GRACE.as_secs());
        h.kill();
        wait_exit(exits, i, generation, Duration::from_secs(2), kids).await;
    }
}

/// The episode driver's state as the supervisor sees it.
enum Drive {
    /// The services are not all up yet.
    Waiting,
    /// Episodes run.
    Running(tokio::task::JoinHandle<DriverResult>),
    /// No episodes were asked for: supervise until stopped.
    Supervising,
    /// The episodes are done.
    Done((Vec<driver::EpisodeRow>, Vec<u64>)),
}

async fn supervise(
    node: &Arc<Node>,
    profile: &Profile,
    common: &CommonFlags,
    kids: &mut [Child<'_>],
    episodes: Option<(TaskSpec, u64, f64)>,
    shutdown: &mut Shutdown,
) -> Result<Outcome> {
    let robot = &profile.robot;
    let alive_sub = node
        .session()
        .liveliness()
        .declare_subscriber(keys::alive_all(robot))
        .history(true)
        .await
        .map_err(|e| anyhow::anyhow!("liveliness subscriber: {e}"))?;
    let down = node.raw_subscriber(keys::launcher_down(robot)).await?;
    let health = node.subscriber_at(keys::health_all(robot)).await?;
    let requests = node.subscriber_at(keys::launcher_replace(robot)).await?;
    let bus = ReplaceBus {
        reports: node
            .publisher_at(keys::launcher_replace_report(robot), Delivery::Reliable)
            .await?,
        handovers: node
            .publisher_at(keys::launcher_handover(robot), Delivery::Reliable)
            .await?,
    };
    let mut deferred: std::collections::VecDeque<Exited> = std::collections::VecDeque::new();
    let (exit_tx, mut exit_rx) = mpsc::unbounded_channel::<Exited>();
    let mut sv = Supervisor::new(kids.iter().map(|c| (c.spec.restart, c.spec.ready_timeout)));
    let mut hangs = hang::HangWatch::new(kids.iter().map(|c| c.spec.hang_timeout));
    let mut hang_tick = tokio::time::interval(Duration::from_millis(500));
    // Instances alive, by service.
    let mut alive: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    let is_alive = |alive: &BTreeMap<String, BTreeSet<String>>, n: &str| {
        alive.get(n).is_some_and(|s| !s.is_empty())
    };
    let index_of: BTreeMap<String, usize> = kids
        .iter()
        .enumerate()
        .map(|(i, c)| (c.spec.name.to_string(), i))
        .collect();
    let t0 = Instant::now();
    let mut drive = Drive::Waiting;
    let (driver_stop, driver_shutdown) = asor_runtime::shutdown();

    let why: Result<Stopped> = loop {
        let now = Instant::now();
        let mut failed = None;
        for action in sv.poll(now) {
            match action {
                Action::Spawn(i) => {
                    let name = &kids[i].spec.name;
                    if !sv.started_up() && is_alive(&alive, name.as_str()) {
                        failed = Some(anyhow::anyhow!(
                            "a `{name}` of robot {robot} is already on the bus (another launcher, or a leftover process?)"
                        ));
                        break;
                    }
                    if let Err(e) = kids[i].spawn(i, &exit_tx) {
                        failed = Some(e);
                        break;
                    }
                    sv.spawned(i, now);
                    hangs.forget(i);
                }
                Action::Fail(i, f) => {
                    let supervisor::Failure::ReadyTimeout(d) = f;
                    let why = format!("was not alive within {:.0} s", d.as_secs_f64());
                    failed = Some(kids[i].startup_error(&why));
                    break;
                }
            }
        }
        if let Some(e) = failed {
            break Err(e);
        }
        if sv.started_up() && matches!(drive, Drive::Waiting) {
            println!(
                "{} services alive in {:.1} s",
                kids.len(),
                t0.elapsed().as_secs_f64()
            );
            drive = match episodes {
                Some((task, n, max_s)) => Drive::Running(tokio::spawn(drive_episodes(
                    Arc::clone(node),
                    task,
                    n,
                    max_s,
                    driver_shutdown.clone(),
                ))),
                None => {
                    println!("supervising; stop with Ctrl-C or `asor down --robot {robot}`");
                    Drive::Supervising
                }
            };
        }
        let deadline = sv
            .next_deadline()
            .unwrap_or_else(|| now + Duration::from_secs(3600));
        let running = matches!(drive, Drive::Running(_));
        // Exits that came in during a replacement, as if they came now.
        if let Some(e) = deferred.pop_front() {
            if let Err(e) = on_exit(kids, &mut sv, &e) {
                break Err(e);
            }
            continue;
        }
        tokio::select! {
            () = shutdown.wait() => break Ok(Stopped::Signal),
            r = down.recv() => match r {
                Ok(_) => {
                    println!("`asor down` received");
                    break Ok(Stopped::Down);
                }
                Err(e) => break Err(anyhow::anyhow!("launcher-down subscriber: {e}")),
            },
            s = alive_sub.recv_async() => {
                let Ok(s) = s else { break Err(anyhow::anyhow!("liveliness subscriber closed")) };
                let Some((name, instance)) = keys::parse_alive(s.key_expr().as_str()) else { continue };
                let (name, instance) = (name.to_owned(), instance.to_owned());
                let idx = index_of.get(&name).copied();
                match s.kind() {
                    SampleKind::Put => {
                        if let Some(i) = idx && kids[i].handle.is_some() && kids[i].instance == instance {
                            if sv.started_up() {
                                tracing::info!(service = %name, %instance, "alive again");
                            } else {
                                tracing::info!(service = %name, %instance, after_s = t0.elapsed().as_secs_f64(), "alive");
                            }
                            sv.alive(i);
                        }
                        alive.entry(name).or_default().insert(instance);
                    }
                    SampleKind::Delete => {
                        if let Some(i) = idx && sv.started_up() && kids[i].instance == instance {
                            tracing::warn!(service = %name, %instance, "left the bus");
                        }
                        if let Some(set) = alive.get_mut(&name) {
                            set.remove(&instance);
                        }
                    }
                }
            }
            e = exit_rx.recv() => {
                let Some(e) = e else { continue };
                if let Err(e) = on_exit(kids, &mut sv, &e) {
                    break Err(e);
                }
            }
            r = requests.recv() => {
                let Ok(req) = r else { break Err(anyhow::anyhow!("replace-request subscriber closed")) };
                let mine: Vec<&str> = kids.iter().map(|k| k.spec.name.as_str()).collect();
                if !req.services.iter().any(|n| mine.contains(&n.as_str())) {
                    let text = format!(
                        "the launcher of profile {} runs none of {} (it runs {})",
                        profile.name,
                        req.services.join(", "),
                        mine.join(", ")
                    );
                    bus.not_here(&req, &text).await;
                    continue;
                }
                if !sv.started_up() {
                    bus.say(&req, true, false, "the pipeline is still starting; ask again once it runs").await;
                    continue;
                }
                let mut ctx = ReplaceCtx {
                    common,
                    bus: &bus,
                    health: &health,
                    exits: &mut exit_rx,
                    exit_tx: &exit_tx,
                    deferred: &mut deferred,
                    shutdown,
                };
                match replace_services(&mut ctx, kids, &req).await {
                    Ok(text) => bus.say(&req, true, true, &text).await,
                    Err(e) => bus.say(&req, true, false, &format!("{e:#}")).await,
                }
                for i in 0..kids.len() {
                    hangs.forget(i);
                }
            }
            r = async {
                match &mut drive {
                    Drive::Running(t) => t.await,
                    _ => unreachable!("guarded by `running`"),
                }
            }, if running => {
                match r {
                    Ok(Ok(v)) => {
                        drive = Drive::Done(v);
                        break Ok(Stopped::EpisodesDone);
                    }
                    Ok(Err(e)) => break Err(e.context("episode driver")),
                    Err(e) => break Err(anyhow::anyhow!("episode driver panicked: {e}")),
                }
            }
            h = health.recv() => {
                let Ok(h) = h else { break Err(anyhow::anyhow!("health subscriber closed")) };
                if let Some(&i) = index_of.get(&h.service) && kids[i].handle.is_some() {
                    let busy = h.extra.iter().find(|(k, _)| k == asor_runtime::BUSY_MS).map_or(0, |(_, v)| *v);
                    hangs.report(i, Instant::now(), Duration::from_millis(busy));
                }
            }
            _ = hang_tick.tick(), if sv.started_up() => {
                let now = Instant::now();
                for (i, why) in hangs.hung(now, |i| is_alive(&alive, kids[i].spec.name.as_str())) {
                    let Some(h) = &kids[i].handle else { continue };
                    tracing::warn!(service = %kids[i].spec.name, pid = h.pid, %why, "hung: killing it (restarted as after a crash)");
                    h.kill();
                    hangs.forget(i);
                }
            }
            () = tokio::time::sleep_until(deadline.into()) => {}
        }
    };

    // Stop: the driver first, then the services, last started first.
    driver_stop.fire();
    let drive = match drive {
        Drive::Running(t) => match t.await {
            Ok(Ok(v)) => Drive::Done(v),
            _ => Drive::Waiting,
        },
        d => d,
    };
    stop_all(kids, sv.stop(), &mut exit_rx).await;
    let why = why?;
    Ok(Outcome {
        why,
        episodes: match drive {
            Drive::Done(v) => Some(v),
            _ => None,
        },
    })
}

/// Takes in a child's exit: restarts it (after the back-off), leaves it
/// down, or fails the start-up. An older start's exit changes nothing.
fn on_exit(kids: &mut [Child<'_>], sv: &mut Supervisor, e: &Exited) -> Result<()> {
    let kid = &mut kids[e.index];
    if !kid.exited(e) {
        return Ok(());
    }
    let status = e
        .status
        .map_or("unknown status".to_owned(), |s| s.to_string());
    let (name, log) = (&kid.spec.name, kid.log.display());
    match sv.exited(e.index, Instant::now()) {
        Exit::Restart { after, attempt } => tracing::warn!(
            service = %name, %status, restart = attempt,
            in_s = after.as_secs_f64(), %log, "exited; restarting"
        ),
        Exit::StayDown => tracing::warn!(
            service = %name, %status, %log,
            "exited; not restarted (restart: false)"
        ),
        Exit::Fail => return Err(kid.startup_error(&format!("exited during start-up ({status})"))),
        Exit::Stopping => {}
    }
    Ok(())
}

/// The launcher's side of `asor replace`: its reports and the hand-over.
struct ReplaceBus {
    reports: asor_runtime::Publisher<asor_proto::ReplaceReport>,
    handovers: asor_runtime::Publisher<asor_proto::Handover>,
}

impl ReplaceBus {
    /// Tells the operator (and the launcher's log).
    async fn say(&self, req: &asor_proto::ReplaceRequest, done: bool, ok: bool, text: &str) {
        if done && !ok {
            tracing::warn!(request = req.request, "replace: {text}");
        } else {
            tracing::info!(request = req.request, "replace: {text}");
        }
        self.send(req, done, ok, true, text).await;
    }

    /// Tells the operator this launcher runs none of the named services
    /// (another host's launcher may).
    async fn not_here(&self, req: &asor_proto::ReplaceRequest, text: &str) {
        tracing::info!(request = req.request, "replace: {text}");
        self.send(req, true, false, false, text).await;
    }

    async fn send(
        &self,
        req: &asor_proto::ReplaceRequest,
        done: bool,
        ok: bool,
        here: bool,
        text: &str,
    ) {
        let m = asor_proto::ReplaceReport {
            header: Header {
                capture_ns: unix_ns(),
                ..Header::new(acl::LAUNCHER)
            },
            request: req.request,
            done,
            ok,
            here,
            text: text.to_owned(),
        };
        if let Err(e) = self.reports.put(&m).await {
            tracing::warn!(error = %e, "replace report not sent");
        }
    }

    async fn handover(
        &self,
        stage: asor_proto::HandoverStage,
        from: Option<asor_proto::Origin>,
        to: asor_proto::Origin,
    ) -> Result<()> {
        let m = asor_proto::Handover {
            header: Header {
                seq: self.handovers.next_seq(),
                capture_ns: unix_ns(),
                ..Header::new(acl::LAUNCHER)
            },
            stage,
            from,
            to,
        };
        self.handovers.put(&m).await?;
        Ok(())
    }
}

/// What a replacement borrows from the supervisor.
struct ReplaceCtx<'a> {
    common: &'a CommonFlags,
    bus: &'a ReplaceBus,
    health: &'a asor_runtime::Subscriber<asor_proto::Health>,
    exits: &'a mut mpsc::UnboundedReceiver<Exited>,
    exit_tx: &'a mpsc::UnboundedSender<Exited>,
    /// Exits of children outside the replacement, for the supervisor.
    deferred: &'a mut std::collections::VecDeque<Exited>,
    shutdown: &'a mut Shutdown,
}

/// How long the new motor may take for its first command while the old
/// one commands the arm, before the replacement is called off.
const FIRST_COMMAND_WAIT: Duration = Duration::from_secs(20);

/// A new instance of a member, until it is the service's instance.
struct Incoming {
    index: usize,
    handle: ChildHandle,
    generation: u32,
    instance: String,
    origin: asor_proto::Origin,
    args: Vec<String>,
    argv: Vec<String>,
    ready_after: Option<Duration>,
}

/// `asor replace`: starts the new instances, waits until each reports its
/// health (its ports are declared), hands the arm to the new motor once its
/// first command came (if the old one is commanding), stops the old
/// instances, and says how long it all took and what the arm bridge
/// measured as the gap between the two motors' commands.
async fn replace_services(
    ctx: &mut ReplaceCtx<'_>,
    kids: &mut [Child<'_>],
    req: &asor_proto::ReplaceRequest,
) -> Result<String> {
    let t0 = Instant::now();
    let specs: Vec<ServiceSpec> = kids.iter().map(|k| k.spec.clone()).collect();
    let current: Vec<Vec<String>> = kids.iter().map(|k| k.args.clone()).collect();
    let plan =
        replace::plan(&specs, &current, &req.services, &req.set).map_err(|e| anyhow::anyhow!(e))?;
    let all_names: Vec<String> = kids.iter().map(|k| k.spec.name.to_string()).collect();
    let names = |ix: &[usize]| -> String {
        ix.iter()
            .map(|&i| all_names[i].as_str())
            .collect::<Vec<_>>()
            .join(", ")
    };
    let mut line = format!("replacing {}", names(&plan.members));
    if !plan.joined.is_empty() {
        line += &format!(
            " ({} run the same checkpoint and change with it)",
            names(&plan.joined)
        );
    }
    ctx.bus.say(req, false, true, &line).await;
    let motor = plan
        .members
        .iter()
        .position(|&i| kids[i].spec.name.as_str() == keys::MOTOR.name);
    let handovers_before = match motor {
        Some(_) => last_extra(ctx, bridge_handovers_key()).await,
        None => None,
    };

    // Stop-first members go down now; the supervisor does not see their exits.
    for (k, &i) in plan.members.iter().enumerate() {
        if plan.exclusive[k] {
            stop_child(ctx, kids, i).await;
        }
    }
    // Start every new instance.
    let mut incoming: Vec<Incoming> = Vec::new();
    let mut fail: Option<anyhow::Error> = None;
    for (k, &i) in plan.members.iter().enumerate() {
        let kid = &kids[i];
        let mut spec = kid.spec.clone();
        spec.args = plan.args[k].clone();
        let generation = kid.generation + 1;
        let mut argv = profile::child_args(ctx.common, &spec);
        argv.push(format!("--rrd-suffix=-{generation}"));
        let instance = replace::new_instance(unix_ns().into());
        let Some(origin) = asor_proto::Origin::from_hex(&instance) else {
            fail = Some(anyhow::anyhow!("instance id {instance} does not parse"));
            break;
        };
        if Some(k) == motor && !plan.exclusive[k] {
            ctx.bus
                .handover(asor_proto::HandoverStage::Expect, kid.origin(), origin)
                .await?;
        }
        match start_child(
            i,
            generation,
            &kid.program,
            &argv,
            &instance,
            &kid.log,
            ctx.exit_tx,
        ) {
            Ok(handle) => {
                tracing::info!(service = %kid.spec.name, pid = handle.pid, %instance, "replacement started");
                incoming.push(Incoming {
                    index: i,
                    handle,
                    generation,
                    instance,
                    origin,
                    args: plan.args[k].clone(),
                    argv,
                    ready_after: None,
                });
            }
            Err(e) => {
                fail = Some(e);
                break;
            }
        }
    }
    // Ready: a health report from each (it reports once its ports are declared).
    if fail.is_none() {
        let limit = plan
            .members
            .iter()
            .map(|&i| kids[i].spec.ready_timeout)
            .max()
            .unwrap_or(Duration::from_secs(30));
        let deadline = tokio::time::Instant::now() + limit;
        while fail.is_none() && incoming.iter().any(|n| n.ready_after.is_none()) {
            tokio::select! {
                () = ctx.shutdown.wait() => fail = Some(anyhow::anyhow!("stopped while replacing")),
                h = ctx.health.recv_from() => {
                    let Ok((_, Some(o))) = h else { continue };
                    if let Some(n) = incoming.iter_mut().find(|n| n.origin == o && n.ready_after.is_none()) {
                        n.ready_after = Some(t0.elapsed());
                    }
                }
                e = ctx.exits.recv() => {
                    let Some(e) = e else { continue };
                    if let Some(n) = incoming.iter().find(|n| n.index == e.index && n.generation == e.generation) {
                        fail = Some(anyhow::anyhow!(
                            "the new `{}` exited during start-up ({}); its log {} ends:\n{}",
                            kids[n.index].spec.name,
                            e.status.map_or("unknown status".to_owned(), |s| s.to_string()),
                            kids[n.index].log.display(),
                            children::log_tail(&kids[n.index].log, 15)
                        ));
                    } else {
                        ctx.deferred.push_back(e);
                    }
                }
                () = tokio::time::sleep_until(deadline) => {
                    let late: Vec<usize> = incoming.iter().filter(|n| n.ready_after.is_none()).map(|n| n.index).collect();
                    fail = Some(anyhow::anyhow!("{} did not report within {:.0} s", names(&late), limit.as_secs_f64()));
                }
            }
        }
    }
    // The new motor's first commands (its health report counts them; no
    // subscription to the commands, which would hold up the router it
    // shares a session with), while the old one commands the arm.
    let mut first_command = None;
    if fail.is_none()
        && let Some(k) = motor
        && !plan.exclusive[k]
    {
        let new = incoming[k].origin;
        let old = kids[plan.members[k]].origin();
        let deadline = tokio::time::Instant::now() + FIRST_COMMAND_WAIT;
        let mut old_active = false;
        loop {
            tokio::select! {
                h = ctx.health.recv_from() => match h {
                    Ok((h, Some(o))) if o == new && h.counters.published > 0 => {
                        first_command = Some(t0.elapsed());
                        break;
                    }
                    Ok((h, o)) => old_active |= o.is_some() && o == old && h.out_hz > 0.0,
                    Err(_) => break,
                },
                () = tokio::time::sleep_until(deadline) => {
                    if old_active {
                        fail = Some(anyhow::anyhow!(
                            "the new motor sent no command within {:.0} s while the old one commanded the arm (is the new checkpoint's chain complete?)",
                            FIRST_COMMAND_WAIT.as_secs_f64()
                        ));
                    }
                    break;
                }
            }
        }
    }
    if let Some(e) = fail {
        let new_motor = motor.and_then(|k| incoming.get(k)).map(|n| n.origin);
        for n in incoming {
            n.handle.kill();
            if Some(n.origin) == new_motor {
                let _ = ctx
                    .bus
                    .handover(asor_proto::HandoverStage::Cancel, None, n.origin)
                    .await;
            }
            wait_exit_deferring(ctx, n.index, n.generation, Duration::from_secs(2)).await;
        }
        // Stop-first members were stopped: start the old ones again.
        for (k, &i) in plan.members.iter().enumerate() {
            if plan.exclusive[k] && kids[i].handle.is_none() {
                kids[i].spawn(i, ctx.exit_tx)?;
            }
        }
        return Err(e.context("nothing was replaced (the old instances run on)"));
    }
    // Switch the arm to the new motor, then retire the old instances.
    if let Some(k) = motor {
        ctx.bus
            .handover(
                asor_proto::HandoverStage::Switch,
                kids[plan.members[k]].origin(),
                incoming[k].origin,
            )
            .await?;
    }
    let switched = t0.elapsed();
    for n in &incoming {
        if !plan.exclusive[plan.members.iter().position(|&i| i == n.index).unwrap_or(0)] {
            stop_child(ctx, kids, n.index).await;
        }
    }
    let mut lines = vec![line];
    for n in incoming {
        let kid = &mut kids[n.index];
        lines.push(format!(
            "{}: pid {} instance {} ready after {} ms{}",
            kid.spec.name,
            n.handle.pid,
            n.instance,
            n.ready_after.map_or(0, |d| d.as_millis()),
            flag_note(&n.args)
        ));
        kid.handle = Some(n.handle);
        kid.generation = n.generation;
        kid.instance = n.instance;
        kid.args = n.args;
        kid.argv = n.argv;
    }
    if let Some(t) = first_command {
        lines.push(format!(
            "the new motor's first commands seen (its health report) after {} ms",
            t.as_millis()
        ));
    }
    if motor.is_some() {
        lines.push(format!(
            "the arm was handed to the new motor after {} ms",
            switched.as_millis()
        ));
        let gap = wait_gap(ctx, handovers_before).await;
        match gap {
            Some(ms) => lines.push(format!("swap gap at the arm: {ms} ms from the old motor's last command to the new one's first")),
            None => lines.push("swap gap at the arm: not measured (no command reached the arm from the new motor within 10 s, or no arm bridge reports)".into()),
        }
    }
    lines.push(format!("done in {} ms", t0.elapsed().as_millis()));
    Ok(lines.join("\n"))
}

fn flag_note(args: &[String]) -> String {
    match replace::flag_value(args, replace::CHECKPOINT_FLAG) {
        Some(c) => format!(", checkpoint {c}"),
        None => String::new(),
    }
}

fn bridge_handovers_key() -> &'static str {
    "handovers"
}

/// The value of extra `key` in the next health report of the arm bridge
/// (within 3 s): this launcher's, or another host's (`asor replace` on the
/// compute host of a two-host deployment).
async fn last_extra(ctx: &mut ReplaceCtx<'_>, key: &str) -> Option<u64> {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(3);
    loop {
        let h = tokio::time::timeout_at(deadline, ctx.health.recv())
            .await
            .ok()?;
        if let Ok(h) = h
            && h.service == keys::ARM.name
        {
            return Some(
                h.extra
                    .iter()
                    .find(|(k, _)| k == key)
                    .map_or(0, |(_, v)| *v),
            );
        }
    }
}

/// The arm bridge's gap for the hand-over after `before` hand-overs (within 10 s).
async fn wait_gap(ctx: &mut ReplaceCtx<'_>, before: Option<u64>) -> Option<u64> {
    let before = before.unwrap_or(0);
    let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
    loop {
        let h = tokio::time::timeout_at(deadline, ctx.health.recv())
            .await
            .ok()?;
        let Ok(h) = h else { continue };
        if h.service != keys::ARM.name {
            continue;
        }
        let get = |k: &str| h.extra.iter().find(|(n, _)| n == k).map(|(_, v)| *v);
        if get(bridge_handovers_key()).unwrap_or(0) > before
            && let Some(g) = get("handover_gap_ms")
        {
            return Some(g);
        }
    }
}

/// Stops child `i`'s current start (SIGTERM, SIGKILL after [`STOP_GRACE`])
/// without the supervisor seeing the exit.
async fn stop_child(ctx: &mut ReplaceCtx<'_>, kids: &mut [Child<'_>], i: usize) {
    let Some(h) = kids[i].handle.take() else {
        return;
    };
    h.terminate();
    let generation = h.generation;
    if !wait_exit_deferring(ctx, i, generation, STOP_GRACE).await {
        tracing::warn!(service = %kids[i].spec.name, "did not stop within {} s; killing it", STOP_GRACE.as_secs());
        h.kill();
        wait_exit_deferring(ctx, i, generation, Duration::from_secs(2)).await;
    }
    tracing::info!(service = %kids[i].spec.name, pid = h.pid, "old instance stopped");
}

/// Waits for one exit; every other exit goes to the supervisor afterwards.
async fn wait_exit_deferring(
    ctx: &mut ReplaceCtx<'_>,
    i: usize,
    generation: u32,
    t: Duration,
) -> bool {
    let deadline = tokio::time::Instant::now() + t;
    loop {
        match tokio::time::timeout_at(deadline, ctx.exits.recv()).await {
            Ok(Some(e)) if e.index == i && e.generation == generation => return true,
            Ok(Some(e)) => ctx.deferred.push_back(e),
            Ok(None) | Err(_) => return false,
        }
    }
}

/// Waits up to `t` for the exit of start `generation` of child `i`; other
/// exits that arrive meanwhile are taken in by their children.
async fn wait_exit(
    rx: &mut mpsc::UnboundedReceiver<Exited>,
    i: usize,
    generation: u32,
    t: Duration,
    kids: &mut [Child<'_>],
) -> bool {
    let deadline = tokio::time::Instant::now() + t;
    loop {
        match tokio::time::timeout_at(deadline, rx.recv()).await {
            Ok(Some(e)) if e.index == i && e.generation == generation => return true,
            Ok(Some(e)) => {
                if let Some(k) = kids.get_mut(e.index) {
                    k.exited(&e);
                }
            }
            Ok(None) | Err(_) => return false,
        }
    }
}

/// The episode driver: episodes 1..=n of `task`, the simulator's reports and
/// every executed command's latency.
async fn drive_episodes(
    node: Arc<Node>,
    task: TaskSpec,
    n: u64,
    max_seconds: f64,
    mut stop: Shutdown,
) -> DriverResult {
    let publisher = node.publisher(keys::TASK_SPEC, Delivery::Reliable).await?;
    let episodes = node.subscriber(keys::SIM_EPISODE).await?;
    let states = node.subscriber(keys::ARM_STATE).await?;
    let mut d = driver::Driver::new(n, driver::episode_timeout(max_seconds));
    let mut latencies = Vec::new();
    let mut announced = 0;
    loop {
        let now = Instant::now();
        match d.poll(now) {
            driver::Step::Done => break,
            driver::Step::Publish(k) => {
                if k != announced {
                    println!("episode {k}/{n}: {task}");
                    announced = k;
                }
                let seq = publisher.next_seq();
                let msg = TaskMsg {
                    header: Header {
                        episode_id: k,
                        capture_ns: unix_ns(),
                        ..node.header(seq)
                    },
                    task,
                };
                publisher.put(&msg).await?;
                continue;
            }
            driver::Step::Wait => {}
        }
        let deadline = d.next_deadline().unwrap_or(now + driver::REPUBLISH);
        // Biased: arm states sent before an episode's report are counted
        // before the report can end the run.
        tokio::select! {
            biased;
            () = stop.wait() => break,
            st = states.recv() => {
                if let Some(ns) = st?.latency_ns {
                    latencies.push(ns);
                }
            }
            ep = episodes.recv() => {
                let ep = ep?;
                if d.on_episode(&ep)
                    && let Some(r) = d.rows().last()
                {
                    println!(
                        "episode {}/{n}: {} after {:.1} s ({} frames, {} late)",
                        r.episode, r.outcome, r.seconds, r.frames, r.late_frames
                    );
                }
            }
            () = tokio::time::sleep_until(deadline.into()) => {}
        }
    }
    Ok((d.rows().to_vec(), latencies))
}

fn bus_node_name(base: &str) -> String {
    format!("{base}-{}", std::process::id())
}

/// `asor down`: asks every launcher of the robot to stop and waits until it has.
pub fn down_cmd(a: DownArgs) -> Result<()> {
    runtime()?.block_on(async {
        let wait = secs(a.wait, "--wait")?;
        let node = Node::open(&operator(&a.bus), &bus_node_name("down")).await?;
        let robot = node.robot().clone();
        let launcher = keys::alive_of(&robot, &Name::new("launcher")?);
        let gone = node
            .session()
            .liveliness()
            .declare_subscriber(launcher.as_str())
            .history(true)
            .await
            .map_err(|e| anyhow::anyhow!("liveliness subscriber: {e}"))?;
        let p = node.raw_publisher(keys::launcher_down(&robot)).await?;
        let deadline = tokio::time::Instant::now() + wait;
        while !p.has_subscribers().await? {
            if tokio::time::Instant::now() >= deadline {
                bail!("no launcher of robot {robot} is listening (is `asor up` running, and on this bus?)");
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        p.put(&[]).await?;
        println!("asked the launcher of {robot} to stop");
        let stopped = tokio::time::timeout_at(deadline, async {
            while let Ok(s) = gone.recv_async().await {
                if s.kind() == SampleKind::Delete {
                    return true;
                }
            }
            false
        })
        .await;
        let _ = node.close().await;
        match stopped {
            Ok(true) => {
                println!("launcher stopped");
                Ok(())
            }
            _ => bail!("the launcher did not stop within {:.0} s", a.wait),
        }
    })
}

/// An operator command's bus: under TLS it presents the `operator`
/// certificate unless told otherwise.
fn operator(bus: &RuntimeConfig) -> RuntimeConfig {
    let mut b = bus.clone();
    if b.tls_identity.is_none() {
        b.tls_identity = Some(acl::OPERATOR.to_owned());
    }
    b
}

/// `asor status`: alive services and their last health report.
pub fn status_cmd(a: StatusArgs) -> Result<()> {
    runtime()?.block_on(async {
        let listen = secs(a.seconds, "--seconds")?;
        let me = bus_node_name("status");
        let node = Node::open(&operator(&a.bus), &me).await?;
        let robot = node.robot().clone();
        let health = node.subscriber_at(keys::health_all(&robot)).await?;
        let mut reports = BTreeMap::new();
        let deadline = tokio::time::Instant::now() + listen;
        while let Ok(h) = tokio::time::timeout_at(deadline, health.recv_from()).await {
            let (h, origin) = h?;
            let instance = origin.map_or_else(|| "-".to_owned(), |o| o.to_string());
            reports.insert((h.service.clone(), instance), h);
        }
        let replies = node
            .session()
            .liveliness()
            .get(keys::alive_all(&robot))
            .timeout(Duration::from_secs(2))
            .await
            .map_err(|e| anyhow::anyhow!("liveliness query: {e}"))?;
        let mut alive = BTreeSet::new();
        while let Ok(r) = replies.recv_async().await {
            if let Ok(s) = r.result()
                && let Some((name, instance)) = asor_proto::keys::parse_alive(s.key_expr().as_str())
                && name != me
                && !["down-", "status-", "replace-"]
                    .iter()
                    .any(|p| name.starts_with(p))
            {
                alive.insert((name.to_owned(), instance.to_owned()));
            }
        }
        let _ = node.close().await;
        println!("robot {robot}:");
        print!("{}", status::table(&alive, &reports));
        Ok(())
    })
}

/// How long `asor replace` waits for another launcher's answer after one
/// said it runs none of the services.
const NOT_HERE_GRACE: Duration = Duration::from_secs(3);

/// `asor replace`: asks the launcher and prints its reports until the last.
pub fn replace_cmd(a: ReplaceArgs) -> Result<()> {
    runtime()?.block_on(async {
        let wait = secs(a.wait, "--wait")?;
        let node = Node::open(&operator(&a.bus), &bus_node_name("replace")).await?;
        let robot = node.robot().clone();
        let reports = node.subscriber_at(keys::launcher_replace_report(&robot)).await?;
        let p = node
            .publisher_at(keys::launcher_replace(&robot), Delivery::Reliable)
            .await?;
        let deadline = tokio::time::Instant::now() + wait;
        while !p.has_subscribers().await? {
            if tokio::time::Instant::now() >= deadline {
                bail!("no launcher of robot {robot} is listening (is `asor up` running, and on this bus?)");
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        let request = u64::from(std::process::id()) << 32 | (unix_ns() & 0xffff_ffff);
        p.put(&asor_proto::ReplaceRequest {
            header: Header {
                capture_ns: unix_ns(),
                ..node.header(p.next_seq())
            },
            request,
            services: a.services.clone(),
            set: a.set.clone(),
        })
        .await?;
        // Every launcher of the robot hears the request (one per host); the
        // one that runs the services answers, the others say they do not.
        let mut elsewhere: Vec<String> = Vec::new();
        let outcome = loop {
            let until = if elsewhere.is_empty() {
                deadline
            } else {
                deadline.min(tokio::time::Instant::now() + NOT_HERE_GRACE)
            };
            match tokio::time::timeout_at(until, reports.recv()).await {
                Err(_) if !elsewhere.is_empty() => {
                    for t in &elsewhere {
                        println!("{t}");
                    }
                    break Err(anyhow::anyhow!("no launcher of robot {robot} runs {}", a.services.join(", ")));
                }
                Err(_) => break Err(anyhow::anyhow!("no answer from the launcher within {:.0} s", a.wait)),
                Ok(Err(e)) => break Err(e.into()),
                Ok(Ok(r)) if r.request != request => {}
                Ok(Ok(r)) if !r.here => elsewhere.push(r.text),
                Ok(Ok(r)) => {
                    println!("{}", r.text);
                    if r.done {
                        break if r.ok { Ok(()) } else { Err(anyhow::anyhow!("the replacement failed")) };
                    }
                }
            }
        };
        let _ = node.close().await;
        outcome
    })
}

/// `asor task`: publishes a task once a subscriber listens.
pub fn task_cmd(a: TaskArgs) -> Result<()> {
    let task = parse_task(&a.task)?;
    runtime()?.block_on(async {
        let wait = secs(a.wait, "--wait")?;
        let repeat = secs(a.repeat_for, "--repeat-for")?;
        let node = Node::open(&operator(&a.bus), "task").await?;
        let p = node.publisher(keys::TASK_SPEC, Delivery::Reliable).await?;
        let deadline = tokio::time::Instant::now() + wait;
        while !p.has_subscribers().await? {
            if tokio::time::Instant::now() >= deadline {
                bail!(
                    "nothing subscribes to the task of robot {} within {:.0} s",
                    node.robot(),
                    a.wait
                );
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        let start = Instant::now();
        let mut tick = tokio::time::interval(driver::REPUBLISH);
        loop {
            tick.tick().await;
            let msg = TaskMsg {
                header: Header {
                    episode_id: a.episode,
                    capture_ns: unix_ns(),
                    ..node.header(p.next_seq())
                },
                task,
            };
            p.put(&msg).await?;
            if start.elapsed() >= repeat {
                break;
            }
        }
        println!("published \"{task}\" as episode {}", a.episode);
        let _ = node.close().await;
        Ok(())
    })
}

#[cfg(test)]
mod deploy_tests;
