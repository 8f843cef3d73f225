//! The `asor` command line: recording simulated datasets, viewing them in
//! Rerun, checking the expert, importing the authors' data, and measuring the
//! pasted-versus-rendered gap ASOR relies on; the distributed pipeline's
//! commands are dispatched to `asor_launch`.

pub mod calibrate;
pub mod diagnose;
pub mod evaluate;
pub mod expert_check;
pub mod frames;
pub mod inspect;
pub mod policy;
pub mod premise;
pub mod record;
pub mod replay;
pub mod rrd;
pub mod train;

use anyhow::{Context, Result, bail};
use asor_augment::REAL_CLUTTER_CLEAN_DIR;
use asor_launch as launch;
use asor_proto::TaskSpec;
use asor_world::Clutter;
use clap::{Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Sets up `tracing` once for the process (`RUST_LOG` overrides the
/// level): the runtime's setup, which every service shares.
pub fn init_tracing() {
    asor_runtime::init_tracing();
}

#[derive(Debug, Parser)]
#[command(
    name = "asor",
    version,
    about = "Accept Synthetic Objects as Real: simulator, datasets, tools"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// The main job on embedded defaults: record a few demonstrations of every
    /// task (clean and cluttered), the O_E, cut-out and O_RC sets, and a Rerun
    /// recording of the demonstrations.
    Quickstart {
        /// Output directory (must be missing or empty).
        #[arg(long, default_value = "runs/quickstart")]
        out: PathBuf,
        /// Image size.
        #[arg(long, default_value_t = 64, value_parser = parse_size)]
        size: u32,
        /// Episodes per task and clutter level.
        #[arg(long, default_value_t = 1)]
        episodes: usize,
    },
    /// The simulator's datasets and tools.
    Sim {
        #[command(subcommand)]
        command: SimCommand,
    },
    /// Train one method's networks on a data directory (as `quickstart` lays it out).
    Train(TrainArgs),
    /// Run trained checkpoints closed-loop in the simulator and tabulate success.
    Eval(EvalArgs),
    /// Compare finished evaluations (their report.json) in one table and chart.
    Compare {
        /// Evaluation directories holding report.json, comma separated.
        #[arg(long)]
        reports: String,
        /// Output directory (comparison.md, comparison.png).
        #[arg(long)]
        out: PathBuf,
    },
    /// Picture what a checkpoint's vision sees: frame, attention, masked frame, reconstruction.
    Inspect {
        /// Run or checkpoint directory.
        #[arg(long)]
        checkpoint: PathBuf,
        /// Data directory (real-clutter/ and demos-clean/).
        #[arg(long)]
        data: PathBuf,
        /// PNG to write.
        #[arg(long)]
        out: PathBuf,
        /// Frames of each kind.
        #[arg(long, default_value_t = 4)]
        rows: usize,
    },
    /// Measure offline, on held-out simulated scenes, what ASOR should
    /// change: attention accuracy and mask coverage, latent invariance to
    /// pasted and rendered clutter, the motor network's NLL.
    Diagnose {
        /// Run or checkpoint directories, comma separated.
        #[arg(long)]
        checkpoint: String,
        /// Data directory (its cutouts/ serve the pasted clutter).
        #[arg(long)]
        data: PathBuf,
        /// Output directory: one subdirectory per checkpoint with
        /// diagnose.json and diagnose.rrd, and diagnose.md for all.
        #[arg(long)]
        out: PathBuf,
        /// Held-out seed of every scene.
        #[arg(long, default_value_t = 9001)]
        seed: u64,
        /// O_RC scenes for the attention figures.
        #[arg(long, default_value_t = 200)]
        rc_scenes: usize,
        /// Evaluation scenes per task for the invariance figures.
        #[arg(long, default_value_t = 6)]
        scenes_per_task: usize,
        /// Held-out demonstrations per task for the motor NLL.
        #[arg(long, default_value_t = 3)]
        demos_per_task: usize,
        /// Attention and invariance figures with batch statistics
        /// (training-mode batch norm) instead of the running averages.
        #[arg(long)]
        batch_stats: bool,
    },
    /// Calibrate a checkpoint's confidence on held-out clean
    /// demonstrations: the 99th percentiles of the motor mixture's spread
    /// and of the generator's input error, written to `confidence.json`
    /// beside the weights (the motor service and `asor eval
    /// --confidence-gate` read it).
    Calibrate {
        /// Run or checkpoint directories, comma separated.
        #[arg(long)]
        checkpoint: String,
        /// Held-out seed of the demonstrations' scenes.
        #[arg(long, default_value_t = calibrate::SEED)]
        seed: u64,
        /// Held-out demonstrations per task.
        #[arg(long, default_value_t = 5)]
        demos_per_task: usize,
    },
    /// Launch the pipeline of a profile: router, services in order, supervision.
    Up(launch::UpArgs),
    /// Ask the running launcher of a robot to stop, and wait until it has.
    Down(launch::DownArgs),
    /// The services of a robot: alive, rates, drop counters.
    Status(launch::StatusArgs),
    /// Replace services of the running pipeline, one step, while the robot
    /// runs: `asor replace motor --set checkpoint=DIR` starts the new
    /// attention, vision and motor of that checkpoint beside the old ones,
    /// hands the arm to the new motor, then stops the old instances.
    Replace(launch::ReplaceArgs),
    /// Publish a task (the episode driver's job, by hand).
    Task(launch::TaskArgs),
    /// The pipeline's main job: the single-host profile with the shipped
    /// checkpoint runs a few episodes in clutter and writes one recording.
    Demo(launch::DemoArgs),
    /// Run a recorded run's inputs (`asor up` / `asor demo` write them to
    /// RUN/inputs) or a dataset's episodes through a checkpoint, and compare
    /// its commands with the recorded ones (or another checkpoint's) per
    /// joint.
    Replay {
        /// A run directory (its inputs/), or an episodic dataset directory.
        run: PathBuf,
        /// The checkpoint to run (or a training run holding one).
        #[arg(long)]
        checkpoint: PathBuf,
        /// Compare with this checkpoint's commands instead of the recorded ones.
        #[arg(long)]
        against: Option<PathBuf>,
        /// Episode indices to replay, comma separated (default: all).
        #[arg(long, value_delimiter = ',')]
        episodes: Vec<usize>,
        /// Every N-th row of an episode (1: every row, a recorded run's rows
        /// being the policy's steps; a demonstration's rows are 0.1 s apart,
        /// the policy steps every `step_size` of them, 5 for the shipped
        /// checkpoints).
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
        stride: u64,
        /// Output directory: replay.json, replay.md, replay.rrd.
        #[arg(long, default_value = "runs/replay")]
        out: PathBuf,
    },
    /// The deployment's certificates (mutual TLS, access control by name).
    Certs {
        #[command(subcommand)]
        command: CertsCommand,
    },
}

#[derive(Debug, Subcommand)]
enum CertsCommand {
    /// Make a CA and one certificate per identity (each service, launcher,
    /// operator, and router-HOST per host) in DIR (missing or empty).
    Init {
        /// The directory.
        dir: PathBuf,
        /// A host of the deployment: NAME, or NAME=ADDR[,ADDR…] with the
        /// addresses other hosts dial its router on (repeatable).
        #[arg(long = "host", value_name = "NAME[=ADDR,…]")]
        hosts: Vec<String>,
    },
    /// Write a `zenohd` configuration for HOST's router (the systemd path,
    /// where `zenohd` runs instead of the router `asor up` hosts): TLS only
    /// with router-HOST's certificate, the access control of every host in
    /// DIR, deny by default.
    Zenohd {
        /// The certificate directory (`asor certs init`).
        dir: PathBuf,
        /// The host whose router this is (its certificate: router-HOST).
        #[arg(long)]
        host: String,
        /// The robot name.
        #[arg(long, default_value = "al5d")]
        robot: String,
        /// Endpoints to listen on (comma separated; `tcp/` becomes `tls/`).
        #[arg(long, value_delimiter = ',', default_value = "tcp/127.0.0.1:7447")]
        listen: Vec<String>,
        /// Another host's router to dial (comma separated).
        #[arg(long, value_delimiter = ',')]
        connect: Vec<String>,
        /// Where DIR will sit on that host (default: DIR here, made absolute).
        #[arg(long)]
        certs_at: Option<PathBuf>,
        /// The file to write (default: standard output).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Add one certificate (a new host's router: router-HOST) signed by DIR's CA.
    Add {
        /// The directory (holds ca.key).
        dir: PathBuf,
        /// The identity: the certificate's common name.
        identity: String,
        /// Addresses (IP or DNS) other hosts dial it on, comma separated.
        #[arg(long, value_delimiter = ',')]
        addr: Vec<String>,
    },
}

/// `asor train`.
#[derive(Debug, clap::Args)]
struct TrainArgs {
    /// no-attention, tfa, asor-ia or asor-ea.
    #[arg(long, default_value = "asor-ea")]
    method: String,
    /// Network size: cpu (64², trains here), paper (128², the authors' widths) or tiny (tests).
    #[arg(long, default_value = "cpu")]
    config: String,
    /// Data directory: demos-clean/, empty/, cutouts/, real-clutter/.
    #[arg(long)]
    data: Option<PathBuf>,
    /// Run directory (checkpoint/, train.rrd, metrics.csv).
    #[arg(long)]
    out: PathBuf,
    /// Sample each joint step's batch on the step's own thread, after the
    /// step before it, instead of beside it (the batches are the same).
    #[arg(long)]
    no_prefetch: bool,
    /// Joint training steps.
    #[arg(long)]
    steps: Option<u64>,
    /// Motor fine-tuning steps on cached latents afterwards.
    #[arg(long)]
    motor_steps: Option<u64>,
    /// Sequences per batch.
    #[arg(long, default_value_t = 2)]
    seqs: usize,
    /// Learning rate (all networks but D).
    #[arg(long, default_value_t = 2e-4)]
    lr: f64,
    /// Discriminator learning rate.
    #[arg(long, default_value_t = 2e-4)]
    dis_lr: f64,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Steps between checkpoints.
    #[arg(long, default_value_t = 250)]
    checkpoint_every: u64,
    /// Steps between logged pictures.
    #[arg(long, default_value_t = 100)]
    image_every: u64,
    /// Continue the run in --out exactly where its checkpoint left off
    /// (alone, or with a larger --steps / --motor-steps).
    #[arg(long)]
    resume: bool,
    /// Steps at the start with the attention L1 and similarity terms off.
    #[arg(long, default_value_t = 0)]
    att_warmup: u64,
    /// Steps over which those terms then ramp to full weight.
    #[arg(long, default_value_t = 0)]
    att_ramp: u64,
    /// Gradient through the attention mask: exact (the authors') or
    /// straight-through (sigmoid's gradient in every cell).
    #[arg(long, default_value = "exact")]
    mask_grad: String,
    /// Keep the masked-frame reconstruction out of the attention network's
    /// gradient (the authors' unchain_backward).
    #[arg(long)]
    cut_rec_att: bool,
    /// With --cut-rec-att: backpropagate the cut term through every network
    /// and drop its attention share, as runs started before 2026-12-22 did
    /// (the same gradients up to rounding, one attention backward more a
    /// step), so that such a run's recipe reproduces bit for bit.
    #[arg(long)]
    no_cut_split: bool,
    /// Sequences per motor fine-tuning batch.
    #[arg(long, default_value_t = 16)]
    motor_batch: usize,
    /// Augmented copies of each demonstration in the motor fine-tuning
    /// (ASOR methods; 2 unless given). May change at a resume: the motor
    /// fine-tuning then runs again from the joint steps' motor network.
    #[arg(long)]
    motor_copies: Option<usize>,
    /// Target noise σ of the motor fine-tuning (the authors' 0.05; 0 for none).
    #[arg(long, default_value_t = 0.0)]
    motor_target_noise: f64,
    /// Steps of the attention network alone (classification, L1,
    /// similarity) before the joint steps (explicit attention only).
    #[arg(long, default_value_t = 0)]
    att_pretrain: u64,
    /// Sequences per batch of those steps (0: --seqs).
    #[arg(long, default_value_t = 0)]
    att_seqs: usize,
    /// Also classify clean frames under an absent object's code as "not
    /// here" (closes the attention network's shortcut through a fixed background).
    #[arg(long)]
    att_negatives: bool,
    /// Also classify cluttered frames (O_EAC, O_RC) under the code of a
    /// paper object absent from them as "not here" (closes the shortcut of
    /// a mask placed by the code over whatever object lies there).
    #[arg(long)]
    att_clutter_negatives: bool,
    /// The attention classifier reads the masked frame (a second pass of
    /// its trunk), so it sees only what the mask lets through.
    #[arg(long)]
    att_classify_masked: bool,
    /// The attention classifier reads a mask-weighted mean of local
    /// features of the frame (new `att.local.*` networks), so neither the
    /// mask's place nor its size can tell it the answer.
    #[arg(long)]
    att_classify_local: bool,
    /// With --att-classify-local: sum the features under the mask (the
    /// authors' pooling) instead of averaging them.
    #[arg(long)]
    att_local_sum: bool,
    /// Factor on the attention L1 term (the authors' weight is 1×).
    #[arg(long, default_value_t = 1.0)]
    att_l1_scale: f64,
    /// Attention-only steps (the --att-pretrain kind, on --att-seqs
    /// sequences) after each joint step, so the attention's own terms keep
    /// holding while the joint terms train it; may change on --resume.
    #[arg(long)]
    att_interleave: Option<u64>,
    /// With --att-interleave: its steps follow every N-th joint step.
    #[arg(long)]
    att_interleave_every: Option<u64>,
    /// The similarity term also on rendered pairs: an O_RC still masked
    /// must equal its clean twin masked (needs the data's
    /// `real-clutter-clean`, `asor sim record --clean-twins`); may be
    /// turned on at a --resume.
    #[arg(long)]
    att_rc_pairs: bool,
    /// Factor on the rendered-pair term (1: the similarity weight); may
    /// change on --resume.
    #[arg(long)]
    att_rc_weight: Option<f64>,
    /// Freeze the attention network from this joint step on: it runs as at
    /// run time and no longer trains (nor do interleaved attention steps),
    /// while the encoder, generator and motor network go on; may be set or
    /// changed at a --resume.
    #[arg(long)]
    att_freeze_at: Option<u64>,
    /// A floor under each frame's open share of the attention mask, in
    /// [0, 1) (0: none): a frame's shortfall below it costs 10× the L1's
    /// slope, so the mask cannot shut.
    #[arg(long, default_value_t = 0.0)]
    att_area_floor: f64,
    /// A ceiling over each frame's open share of the attention mask, in
    /// (0, 1] and above --att-area-floor: a frame's excess above it costs
    /// 10× the L1's slope, so the mask cannot open on most of a frame;
    /// may be set or changed at a --resume.
    #[arg(long)]
    att_area_ceiling: Option<f64>,
}

/// `asor eval`.
#[derive(Debug, clap::Args)]
struct EvalArgs {
    /// Run or checkpoint directories, comma separated (one report each, plus a comparison).
    #[arg(long)]
    checkpoint: String,
    /// `all`, or task sentences separated by commas.
    #[arg(long, default_value = "all")]
    tasks: String,
    /// Clutter conditions separated by commas.
    #[arg(long, default_value = "none,2-3")]
    clutter: String,
    /// Trials per task and clutter condition.
    #[arg(long, default_value_t = 20)]
    trials: usize,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Output directory for the tables and the chart.
    #[arg(long)]
    out: PathBuf,
    /// Record the first N trials of each cell to .rrd files under OUT/rrd.
    #[arg(long, default_value_t = 0)]
    record: usize,
    /// Worker threads (0: one per core).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Time limit per trial in simulated seconds.
    #[arg(long, default_value_t = 120.0)]
    max_seconds: f32,
    /// Apply the arm bridge's confidence gate in the closed loop (needs
    /// the checkpoint's `confidence.json`, from `asor calibrate`); the
    /// trials' CSV counts the steps held and those below the margin.
    #[arg(long)]
    confidence_gate: bool,
    /// The gate's commands in a row (as `asor-arm-bridge --confidence-frames`;
    /// 0: measure the confidence, never hold).
    #[arg(long, default_value_t = 3)]
    confidence_frames: u32,
    /// The gate's threshold on the margin (as `asor-arm-bridge --confidence-min`).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    confidence_min: f32,
    /// What the camera shows the policy instead of the scene (to measure
    /// the gate on inputs no demonstration looked like).
    #[arg(long, value_enum, default_value_t = policy::CameraFault::None)]
    camera_fault: policy::CameraFault,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Set {
    /// O_D: expert demonstrations.
    Demos,
    /// O_E: the arm alone in random poses.
    Empty,
    /// The cut-out library: every object at each of 16 grid cells, RGBA.
    Cutouts,
    /// O_RC: random rendered objects at random places, the target among them.
    RealClutter,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum ExportFormat {
    /// The LeRobot dataset format, codebase version v3.0 (`LeRobotDataset(repo_id, root=OUT)`).
    Lerobot,
}

#[derive(Debug, Subcommand)]
enum SimCommand {
    /// Record a dataset.
    Record {
        /// Which set.
        #[arg(long, value_enum, default_value_t = Set::Demos)]
        set: Set,
        /// `all`, or task sentences separated by commas.
        #[arg(long, default_value = "all")]
        tasks: String,
        /// Demonstrations per task (demos).
        #[arg(long, default_value_t = 10)]
        episodes: usize,
        /// Frames (empty, real-clutter).
        #[arg(long, default_value_t = 1000)]
        frames: usize,
        /// Distractors beside the target: `none`, `N` or `N-M` (demos).
        #[arg(long, default_value = "none")]
        clutter: String,
        /// Image size in pixels (square).
        #[arg(long, default_value_t = 64, value_parser = parse_size)]
        size: u32,
        /// Master seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Output directory (must be missing or empty).
        #[arg(long)]
        out: PathBuf,
        /// Also write a Rerun recording of the episodes here (demos).
        #[arg(long)]
        rrd: Option<PathBuf>,
        /// Keep episodes in which the expert failed (default: retry with another seed).
        #[arg(long)]
        keep_failures: bool,
        /// Disturb the executed command (demos, DART): offsets of this
        /// standard deviation in metres swell and fade over about a second
        /// while the rows keep the expert's command; 0 for none.
        #[arg(long, default_value_t = 0.0)]
        perturb: f32,
        /// Chance per control step that a disturbance starts (with --perturb).
        #[arg(long, default_value_t = 0.04)]
        perturb_rate: f32,
        /// Also write each O_RC still's clean twin (the same scene with the
        /// target alone) to this directory (real-clutter; the data
        /// directory's `real-clutter-clean` is where training finds them).
        #[arg(long)]
        clean_twins: Option<PathBuf>,
    },
    /// Write a Rerun recording (`.rrd`) of a recorded dataset.
    View {
        /// Dataset directory.
        #[arg(long)]
        data: PathBuf,
        /// The `.rrd` file to write.
        #[arg(long)]
        out: PathBuf,
        /// At most this many episodes.
        #[arg(long, default_value_t = 10)]
        episodes: usize,
    },
    /// The scripted expert's success per task and clutter level (no rendering).
    Expert {
        /// `all`, or task sentences separated by commas.
        #[arg(long, default_value = "all")]
        tasks: String,
        /// Episodes per task and clutter level.
        #[arg(long, default_value_t = 50)]
        episodes: usize,
        /// Clutter levels separated by commas.
        #[arg(long, default_value = "none,2-3")]
        clutter: String,
        /// Master seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// Import the authors' public layout (`5001/<demo>/camera-1/<t>.jpg` + `<demo>.txt`).
    Import {
        /// Root holding the `5001`, `5002` folders.
        #[arg(long)]
        from: PathBuf,
        /// Output directory (must be missing or empty).
        #[arg(long)]
        out: PathBuf,
        /// Image size in pixels (square).
        #[arg(long, default_value_t = 64, value_parser = parse_size)]
        size: u32,
    },
    /// Write an episodic dataset in another tool's format (LeRobot v3.0:
    /// parquet frames with embedded PNG images, meta/info.json, tasks, episodes, stats).
    Export {
        /// Target format.
        #[arg(long, value_enum)]
        format: ExportFormat,
        /// Episodic dataset directory (demos or imported).
        data: PathBuf,
        /// Output directory (must be missing or empty).
        out: PathBuf,
        /// Export only the first N episodes.
        #[arg(long)]
        episodes: Option<usize>,
        /// `robot_type` recorded in meta/info.json.
        #[arg(long, default_value = asor_data::lerobot::ROBOT_TYPE)]
        robot_type: String,
        /// Start a new data file when the next episode would take one past this size (MB).
        #[arg(long, default_value_t = asor_data::lerobot::DATA_FILE_MB)]
        file_mb: u64,
    },
    /// Measure how separable pasted cut-outs are from rendered objects.
    Premise {
        /// Rendered/pasted pairs.
        #[arg(long, default_value_t = 120)]
        pairs: usize,
        /// Image size.
        #[arg(long, default_value_t = 64, value_parser = parse_size)]
        size: u32,
        /// Seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
}

fn parse_size(s: &str) -> std::result::Result<u32, String> {
    let v: u32 = s.parse().map_err(|_| format!("{s:?} is not a number"))?;
    if !(16..=512).contains(&v) || !v.is_multiple_of(16) {
        return Err(format!(
            "image size {v} must be a multiple of 16 between 16 and 512 (the paper uses 128; 64 for CPU training)"
        ));
    }
    Ok(v)
}

/// Parses `--tasks`: `all` or comma-separated sentences.
pub fn parse_tasks(s: &str) -> Result<Vec<TaskSpec>> {
    if s.trim() == "all" {
        return Ok(TaskSpec::PAPER.to_vec());
    }
    let tasks = s
        .split(',')
        .filter(|t| !t.trim().is_empty())
        .map(|t| {
            t.trim()
                .parse::<TaskSpec>()
                .with_context(|| format!("--tasks: {t:?}"))
        })
        .collect::<Result<Vec<_>>>()?;
    for t in &tasks {
        if asor_world::ObjectKind::find(t.shape, t.colour).is_none() {
            bail!(
                "--tasks: there is no {} {} in the object set",
                t.colour.name(),
                t.shape.name()
            );
        }
    }
    if tasks.is_empty() {
        bail!("--tasks: no task given");
    }
    Ok(tasks)
}

fn parse_clutter(s: &str) -> Result<Clutter> {
    s.parse::<Clutter>().with_context(|| "--clutter")
}

fn refuse_non_empty(dir: &Path) -> Result<()> {
    if let Ok(mut rd) = std::fs::read_dir(dir) {
        if rd.next().is_some() {
            bail!(
                "output directory {} exists and is not empty; choose another --out or remove it",
                dir.display()
            );
        }
    } else if dir.exists() {
        bail!("{} exists and is not a directory", dir.display());
    }
    Ok(())
}

fn bar(what: &str) -> ProgressBar {
    let pb = ProgressBar::new(0);
    pb.set_style(
        ProgressStyle::with_template("{msg:>12} [{bar:30}] {pos}/{len} {per_sec} ETA {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    pb.set_message(what.to_owned());
    pb
}

fn with_bar<T>(what: &str, f: impl FnOnce(record::Progress<'_>) -> Result<T>) -> Result<T> {
    let pb = bar(what);
    let r = f(&mut |done, total| {
        pb.set_length(total);
        pb.set_position(done);
    });
    pb.finish_and_clear();
    r
}

fn command_line() -> String {
    std::env::args().collect::<Vec<_>>().join(" ")
}

/// Runs the command line.
pub fn run(args: impl IntoIterator<Item = OsString>) -> Result<()> {
    let cli = Cli::parse_from(args);
    match cli.command {
        Command::Quickstart {
            out,
            size,
            episodes,
        } => quickstart(&out, size, episodes),
        Command::Sim { command } => sim(command),
        Command::Train(a) => train_cmd(a),
        Command::Eval(a) => eval_cmd(a),
        Command::Compare { reports, out } => {
            let dirs: Vec<PathBuf> = reports
                .split(',')
                .map(|p| PathBuf::from(p.trim()))
                .collect();
            evaluate::compare(&dirs, &out)?;
            println!(
                "wrote {} and {}",
                out.join("comparison.md").display(),
                out.join("comparison.png").display()
            );
            Ok(())
        }
        Command::Inspect {
            checkpoint,
            data,
            out,
            rows,
        } => {
            let ck = evaluate::resolve_checkpoint(&checkpoint)?;
            inspect::inspect(&ck, &data, &out, rows, 2)?;
            println!("wrote {}", out.display());
            Ok(())
        }
        Command::Diagnose {
            checkpoint,
            data,
            out,
            seed,
            rc_scenes,
            scenes_per_task,
            demos_per_task,
            batch_stats,
        } => {
            let plan = diagnose::DiagnosePlan {
                seed,
                rc_scenes,
                scenes_per_task,
                demos_per_task,
                batch_stats,
                ..diagnose::DiagnosePlan::default()
            };
            let mut text = String::new();
            if batch_stats {
                text.push_str("(batch statistics: training-mode batch norm over chunks of 32 frames of one kind)\n");
                print!("{text}");
            }
            for (i, dir) in checkpoint
                .split(',')
                .map(|p| PathBuf::from(p.trim()))
                .enumerate()
            {
                let ck = evaluate::resolve_checkpoint(&dir)?;
                let name = dir
                    .file_name()
                    .map_or_else(|| format!("ck{i}"), |n| n.to_string_lossy().into_owned());
                let d = diagnose::diagnose(&ck, &data, &out.join(&name), &plan)?;
                print!("{}", d.table());
                text.push_str(&d.table());
            }
            std::fs::write(out.join("diagnose.md"), format!("```\n{text}```\n"))
                .with_context(|| format!("writing {}", out.join("diagnose.md").display()))?;
            Ok(())
        }
        Command::Calibrate {
            checkpoint,
            seed,
            demos_per_task,
        } => {
            for dir in checkpoint.split(',').map(|p| PathBuf::from(p.trim())) {
                let ck = evaluate::resolve_checkpoint(&dir)?;
                let c = calibrate::calibrate(&ck, seed, demos_per_task)?;
                println!(
                    "{}: {} frames of {} demonstrations; 99th percentiles: spread {:.5}, input error {:.5} (written {})",
                    ck.display(),
                    c.frames,
                    c.episodes,
                    c.spread_q,
                    c.input_error_q,
                    ck.join(asor_model::CALIBRATION_FILE).display()
                );
            }
            Ok(())
        }
        Command::Up(a) => launch::up_cmd(a),
        Command::Down(a) => launch::down_cmd(a),
        Command::Status(a) => launch::status_cmd(a),
        Command::Replace(a) => launch::replace_cmd(a),
        Command::Task(a) => launch::task_cmd(a),
        Command::Demo(a) => launch::demo_cmd(a),
        Command::Replay {
            run,
            checkpoint,
            against,
            episodes,
            stride,
            out,
        } => {
            let a = replay::ReplayArgs {
                run,
                checkpoint,
                against,
                episodes,
                stride: usize::try_from(stride).context("--stride")?,
                out,
            };
            let r = replay::run(&a)?;
            print!("{}", r.table());
            println!(
                "wrote {}, {} and {}",
                a.out.join("replay.json").display(),
                a.out.join("replay.md").display(),
                a.out.join("replay.rrd").display()
            );
            Ok(())
        }
        Command::Certs { command } => certs_cmd(command),
    }
}

fn certs_cmd(c: CertsCommand) -> Result<()> {
    use launch::certs;
    match c {
        CertsCommand::Init { dir, hosts } => {
            let hosts = hosts
                .iter()
                .map(|h| certs::Host::parse(h))
                .collect::<Result<Vec<_>, _>>()?;
            let names = certs::init(&dir, &hosts)?;
            println!(
                "wrote the CA and {} certificates to {}: {}",
                names.len(),
                dir.display(),
                names.join(", ")
            );
            println!(
                "copy the directory without {} to every host; keep {} where new certificates are made",
                certs::CA_KEY,
                certs::CA_KEY
            );
        }
        CertsCommand::Zenohd {
            dir,
            host,
            robot,
            listen,
            connect,
            certs_at,
            out,
        } => {
            let robot = asor_proto::keys::Name::new(&robot).context("--robot")?;
            let text = certs::zenohd(&dir, &host, &robot, &listen, &connect, certs_at.as_deref())?;
            match out {
                Some(p) => {
                    std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))?;
                    println!("wrote {}: run `zenohd -c {}`", p.display(), p.display());
                }
                None => print!("{text}"),
            }
        }
        CertsCommand::Add {
            dir,
            identity,
            addr,
        } => {
            certs::add(&dir, &identity, &addr)?;
            println!("wrote {}/{identity}.pem and .key", dir.display());
        }
    }
    Ok(())
}

fn train_cmd(a: TrainArgs) -> Result<()> {
    // Before any thread exists (policy::train_threads).
    let set = policy::train_threads();
    tracing::debug!("thread variables set: {set:?}");
    let cl = command_line();
    let plan = match &a.data {
        Some(data) => {
            let method: asor_model::Method = a.method.parse()?;
            let mut p = train::default_plan(method, &a.config, data)?;
            p.seqs = a.seqs;
            p.lr = a.lr;
            p.dis_lr = a.dis_lr;
            p.seed = a.seed;
            p.checkpoint_every = a.checkpoint_every.max(1);
            p.image_every = a.image_every.max(1);
            if let Some(s) = a.steps {
                p.steps = s;
            }
            if let Some(s) = a.motor_steps {
                p.motor_steps = s;
            }
            p.att_warmup = a.att_warmup;
            p.att_ramp = a.att_ramp;
            p.mask_grad = match a.mask_grad.as_str() {
                "exact" => asor_model::MaskGrad::Exact,
                "straight-through" => asor_model::MaskGrad::StraightThrough,
                other => bail!("--mask-grad {other:?}: expected exact or straight-through"),
            };
            p.cut_rec_att = a.cut_rec_att;
            p.cut_split = !a.no_cut_split;
            p.motor_batch = a.motor_batch.max(1);
            p.motor_copies = a.motor_copies.unwrap_or(2);
            p.motor_target_noise = a.motor_target_noise;
            p.att_pretrain = a.att_pretrain;
            p.att_seqs = a.att_seqs;
            p.att_negatives = a.att_negatives;
            p.att_clutter_negatives = a.att_clutter_negatives;
            p.att_classify_masked = a.att_classify_masked;
            p.model.local_classifier = a.att_classify_local;
            p.model.local_sum_pooling = a.att_local_sum;
            if a.att_local_sum && !a.att_classify_local {
                bail!("--att-local-sum needs --att-classify-local");
            }
            p.att_l1_scale = a.att_l1_scale;
            p.att_interleave = a.att_interleave.unwrap_or(0);
            p.att_interleave_every = a.att_interleave_every.unwrap_or(1).max(1);
            p.att_rc_pairs = a.att_rc_pairs;
            p.att_rc_scale = a.att_rc_weight.unwrap_or(1.0);
            p.att_freeze_at = a.att_freeze_at;
            if !(0.0..1.0).contains(&a.att_area_floor) {
                bail!("--att-area-floor must lie in [0, 1)");
            }
            p.att_area_floor = a.att_area_floor;
            if let Some(c) = a.att_area_ceiling
                && !(c > a.att_area_floor && c <= 1.0)
            {
                bail!("--att-area-ceiling must lie in (--att-area-floor, 1]");
            }
            p.att_area_ceiling = a.att_area_ceiling;
            Some(p)
        }
        // A resume without --data keeps the run's settings; only the step
        // budgets may change.
        None if a.resume
            && (a.steps.is_some()
                || a.motor_steps.is_some()
                || a.att_pretrain > 0
                || a.att_interleave.is_some()
                || a.att_interleave_every.is_some()
                || a.att_rc_pairs
                || a.att_rc_weight.is_some()
                || a.att_freeze_at.is_some()
                || a.att_area_ceiling.is_some()
                || a.motor_copies.is_some()) =>
        {
            let mut p = train::stored_plan(&a.out)?;
            if let Some(k) = a.motor_copies {
                p.motor_copies = k;
            }
            p.att_rc_pairs |= a.att_rc_pairs;
            if let Some(w) = a.att_rc_weight {
                p.att_rc_scale = w;
            }
            if let Some(f) = a.att_freeze_at {
                p.att_freeze_at = Some(f);
            }
            if let Some(c) = a.att_area_ceiling {
                if !(c > p.att_area_floor && c <= 1.0) {
                    bail!("--att-area-ceiling must lie in (the run's area floor, 1]");
                }
                p.att_area_ceiling = Some(c);
            }
            if let Some(k) = a.att_interleave {
                p.att_interleave = k;
            }
            if let Some(n) = a.att_interleave_every {
                p.att_interleave_every = n.max(1);
            }
            if a.att_pretrain > 0 {
                p.att_pretrain = a.att_pretrain;
            }
            if let Some(s) = a.steps {
                p.steps = s;
            }
            if let Some(s) = a.motor_steps {
                p.motor_steps = s;
            }
            Some(p)
        }
        None if a.resume => None,
        None => bail!("--data is required for a new run"),
    };
    let pb = bar("train");
    let t = Instant::now();
    let ck = train::train(
        &a.out,
        plan,
        a.resume,
        !a.no_prefetch,
        &cl,
        &mut |done, total, msg| {
            pb.set_length(total);
            pb.set_position(done);
            pb.set_message(msg.to_owned());
        },
    )?;
    pb.finish_and_clear();
    println!(
        "checkpoint: {} ({:.0} s)",
        ck.display(),
        t.elapsed().as_secs_f64()
    );
    Ok(())
}

fn eval_cmd(a: EvalArgs) -> Result<()> {
    let tasks = parse_tasks(&a.tasks)?;
    let clutter = a
        .clutter
        .split(',')
        .map(|c| parse_clutter(c.trim()))
        .collect::<Result<Vec<_>>>()?;
    let dirs: Vec<PathBuf> = a
        .checkpoint
        .split(',')
        .map(|p| PathBuf::from(p.trim()))
        .collect();
    let plan = evaluate::EvalPlan {
        tasks,
        clutter,
        trials: a.trials,
        seed: a.seed,
        record: a.record,
        threads: a.threads,
        max_seconds: a.max_seconds,
        gate: a
            .confidence_gate
            .then_some((a.confidence_min, a.confidence_frames)),
        fault: a.camera_fault,
    };
    let pb = bar("eval");
    let reports = evaluate::run(&dirs, &plan, &a.out, &|done, total| {
        pb.set_length(total as u64);
        pb.set_position(done as u64);
    })?;
    pb.finish_and_clear();
    for r in &reports {
        for (clutter, tally) in &r.overall {
            println!(
                "{}: {clutter}: {}/{} succeeded",
                r.policy, tally.successes, tally.trials
            );
        }
    }
    println!("tables and chart: {}", a.out.display());
    Ok(())
}

fn sim(command: SimCommand) -> Result<()> {
    match command {
        SimCommand::Record {
            set,
            tasks,
            episodes,
            frames,
            clutter,
            size,
            seed,
            out,
            rrd,
            keep_failures,
            perturb,
            perturb_rate,
            clean_twins,
        } => {
            let tasks = parse_tasks(&tasks)?;
            let clutter = parse_clutter(&clutter)?;
            refuse_non_empty(&out)?;
            if let Some(dir) = &clean_twins {
                if set != Set::RealClutter {
                    bail!("--clean-twins applies to --set real-clutter");
                }
                refuse_non_empty(dir)?;
            }
            if episodes == 0 || frames == 0 {
                bail!("--episodes and --frames must be at least 1");
            }
            let t = Instant::now();
            let s = match set {
                Set::Demos => {
                    let plan = record::DemoPlan {
                        tasks,
                        episodes,
                        clutter,
                        size,
                        seed,
                        keep_failures,
                        perturb: (perturb > 0.0).then_some((perturb, perturb_rate)),
                        command_line: command_line(),
                    };
                    with_bar("episodes", |p| record::record_demos(&out, &plan, p))?
                }
                Set::Empty => with_bar("frames", |p| {
                    record::record_empty(&out, frames, size, seed, &command_line(), p)
                })?,
                Set::Cutouts => with_bar("cut-outs", |p| {
                    record::record_cutouts(&out, size, &command_line(), p)
                })?,
                Set::RealClutter => with_bar("frames", |p| {
                    record::record_real_clutter(
                        (&out, clean_twins.as_deref()),
                        &tasks,
                        frames,
                        size,
                        seed,
                        &command_line(),
                        p,
                    )
                })?,
            };
            println!(
                "wrote {} {} ({} frames) to {} in {:.1} s{}",
                s.written,
                if set == Set::Demos {
                    "episodes"
                } else {
                    "items"
                },
                s.frames,
                out.display(),
                t.elapsed().as_secs_f32(),
                if s.failures > 0 {
                    format!("; {} expert failures retried or kept", s.failures)
                } else {
                    String::new()
                }
            );
            if let Some(path) = rrd {
                if set != Set::Demos {
                    bail!("--rrd applies to --set demos");
                }
                let n = rrd::view_datasets(&[&out], &path, usize::MAX)?;
                println!(
                    "wrote a Rerun recording of {n} episodes to {}",
                    path.display()
                );
            }
            Ok(())
        }
        SimCommand::View {
            data,
            out,
            episodes,
        } => {
            let n = rrd::view_datasets(&[&data], &out, episodes)?;
            println!(
                "wrote a Rerun recording of {n} episodes to {} (open with: rerun {})",
                out.display(),
                out.display()
            );
            Ok(())
        }
        SimCommand::Expert {
            tasks,
            episodes,
            clutter,
            seed,
        } => {
            let tasks = parse_tasks(&tasks)?;
            let levels = clutter
                .split(',')
                .map(parse_clutter)
                .collect::<Result<Vec<_>>>()?;
            let t = Instant::now();
            let pb = bar("episodes");
            pb.set_length((tasks.len() * levels.len() * episodes) as u64);
            let mut cells = Vec::new();
            for level in &levels {
                for task in &tasks {
                    cells.push(expert_check::check(*task, *level, episodes, seed)?);
                    pb.inc(episodes as u64);
                }
            }
            pb.finish_and_clear();
            print!("{}", expert_check::table(&cells, t.elapsed()));
            for c in cells.iter().filter(|c| !c.failed_seeds.is_empty()) {
                println!(
                    "failed seeds for {} at clutter {}: {:?}",
                    c.task, c.clutter, c.failed_seeds
                );
            }
            Ok(())
        }
        SimCommand::Import { from, out, size } => {
            refuse_non_empty(&out)?;
            let opts = asor_data::ImportOptions {
                command_line: command_line(),
                ..Default::default()
            };
            let r = asor_data::import_authors(&from, &out, size, &opts)?;
            println!(
                "imported {} episodes ({} frames) to {}; {} rows without image, {} demos skipped",
                r.episodes,
                r.frames,
                out.display(),
                r.rows_without_image,
                r.skipped.len()
            );
            for s in &r.skipped {
                println!("skipped {}/{}: {}", s.task_code, s.demo, s.reason);
            }
            Ok(())
        }
        SimCommand::Export {
            format: ExportFormat::Lerobot,
            data,
            out,
            episodes,
            robot_type,
            file_mb,
        } => {
            if file_mb == 0 {
                bail!("--file-mb must be at least 1");
            }
            let opts = asor_data::LeRobotOptions {
                robot_type,
                max_episodes: episodes,
                data_file_bytes: file_mb.saturating_mul(1024 * 1024),
            };
            let t = Instant::now();
            let r = asor_data::export_lerobot(&data, &out, &opts)
                .with_context(|| format!("exporting {} to LeRobot", data.display()))?;
            println!(
                "wrote a LeRobot v3.0 dataset of {} episodes ({} frames, {} tasks, {} fps, {} data files) to {} in {:.1} s",
                r.episodes,
                r.frames,
                r.tasks.len(),
                r.fps,
                r.data_files,
                out.display(),
                t.elapsed().as_secs_f32()
            );
            Ok(())
        }
        SimCommand::Premise { pairs, size, seed } => {
            let r = premise::measure(pairs, size, seed)?;
            println!(
                "pasted vs rendered: held-out accuracy {:.1} % ({} test / {} train samples, {size}x{size})",
                100.0 * r.accuracy,
                r.test_samples,
                r.train_samples
            );
            for k in 0..3 {
                println!(
                    "  {:<32} rendered {:>7.3}  pasted {:>7.3}  alone {:.1} %",
                    premise::FEATURES[k],
                    r.rendered_mean[k],
                    r.pasted_mean[k],
                    100.0 * r.single_feature_accuracy[k]
                );
            }
            Ok(())
        }
    }
}

fn quickstart(out: &Path, size: u32, episodes: usize) -> Result<()> {
    refuse_non_empty(out)?;
    let t = Instant::now();
    let cl = command_line();
    for (name, clutter) in [
        ("demos-clean", Clutter::NONE),
        ("demos-clutter", Clutter::PAPER),
    ] {
        let plan = record::DemoPlan {
            tasks: TaskSpec::PAPER.to_vec(),
            episodes,
            clutter,
            size,
            seed: 1,
            keep_failures: false,
            perturb: None,
            command_line: cl.clone(),
        };
        let s = with_bar(name, |p| record::record_demos(&out.join(name), &plan, p))?;
        println!("{name}: {} episodes, {} frames", s.written, s.frames);
    }
    with_bar("empty", |p| {
        record::record_empty(&out.join("empty"), 50, size, 1, &cl, p)
    })?;
    with_bar("cut-outs", |p| {
        record::record_cutouts(&out.join("cutouts"), size, &cl, p)
    })?;
    with_bar("real-clutter", |p| {
        record::record_real_clutter(
            (
                &out.join("real-clutter"),
                Some(&out.join(REAL_CLUTTER_CLEAN_DIR)),
            ),
            &TaskSpec::PAPER,
            50,
            size,
            1,
            &cl,
            p,
        )
    })?;
    let rrd_path = out.join("episodes.rrd");
    let n = rrd::view_datasets(
        &[&out.join("demos-clean"), &out.join("demos-clutter")],
        &rrd_path,
        usize::MAX,
    )?;
    println!(
        "done in {:.1} s: datasets in {}; Rerun recording of {n} episodes in {} (open with `rerun {}`)",
        t.elapsed().as_secs_f32(),
        out.display(),
        rrd_path.display(),
        rrd_path.display()
    );
    Ok(())
}
