//! The evaluation harness end to end: the expert as the ceiling, idle and
//! broken policies at zero, determinism across thread counts, the writers,
//! the chart and the recordings.

use asor_eval::{
    CELLS_HEADER, EvalConfig, EvalError, EvalReport, ExpertPolicy, Observation, Policy,
    PolicyAction, PolicyViz, TRIALS_HEADER, comparison_chart_png, comparison_markdown, evaluate,
    run_trial, trial_seed,
};
use asor_proto::TaskSpec;
use asor_world::{Clutter, Joints, Rng};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

/// One pick-up and one push.
const TASKS: [TaskSpec; 2] = [TaskSpec::PAPER[0], TaskSpec::PAPER[8]];

fn config(trials: usize, max_seconds: f32, threads: usize) -> EvalConfig {
    EvalConfig {
        tasks: TASKS.to_vec(),
        clutter: vec![Clutter::NONE, Clutter::PAPER],
        trials,
        seed: 7,
        max_seconds,
        threads,
        rrd_dir: None,
        rrd_trials: 0,
    }
}

fn no_progress(_: usize, _: usize) {}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("asor-eval-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// Commands the authors' init pose, forever.
struct HoldHome;

impl Policy for HoldHome {
    fn name(&self) -> String {
        "hold-home".into()
    }
    fn input_size(&self) -> u32 {
        16
    }
    fn period_steps(&self) -> u32 {
        5
    }
    fn reset(&mut self, _: TaskSpec, _: u64) -> Result<(), EvalError> {
        Ok(())
    }
    fn act(&mut self, _: &Observation) -> Result<PolicyAction, EvalError> {
        Ok(PolicyAction {
            row: Joints::home().to_pulses().to_dataset_row(1.0),
            viz: PolicyViz::default(),
            ..PolicyAction::default()
        })
    }
}

/// Returns NaN rows, and fails the evaluation if the arm ever moved.
struct NanPolicy(Arc<AtomicUsize>);

impl Policy for NanPolicy {
    fn name(&self) -> String {
        "nan".into()
    }
    fn input_size(&self) -> u32 {
        16
    }
    fn period_steps(&self) -> u32 {
        1
    }
    fn reset(&mut self, _: TaskSpec, _: u64) -> Result<(), EvalError> {
        Ok(())
    }
    fn act(&mut self, obs: &Observation) -> Result<PolicyAction, EvalError> {
        if obs.sim.joints() != obs.sim.spec().arm || obs.sim.target() != obs.sim.spec().arm {
            return Err(EvalError::Policy(format!(
                "the arm moved at step {}",
                obs.step
            )));
        }
        self.0.fetch_add(1, Ordering::SeqCst);
        let mut row = [f32::NAN; 7];
        row[1] = 0.75;
        Ok(PolicyAction {
            row,
            viz: PolicyViz::default(),
            ..PolicyAction::default()
        })
    }
}

/// A random walk around the start pose seeded by the trial seed, with
/// pictures for the recording: exercises determinism of a stochastic policy.
struct Wander {
    rng: Rng,
    row: [f32; 7],
}

impl Policy for Wander {
    fn name(&self) -> String {
        "wander".into()
    }
    fn input_size(&self) -> u32 {
        24
    }
    fn period_steps(&self) -> u32 {
        2
    }
    fn reset(&mut self, _: TaskSpec, trial_seed: u64) -> Result<(), EvalError> {
        self.rng = Rng::new(trial_seed);
        self.row = [f32::NAN; 7];
        Ok(())
    }
    fn act(&mut self, obs: &Observation) -> Result<PolicyAction, EvalError> {
        if obs.step == 0 {
            self.row = obs.sim.joints().to_pulses().to_dataset_row(1.0);
        }
        for v in &mut self.row[1..6] {
            *v += self.rng.range(-0.01, 0.01);
        }
        self.row[0] = f32::from(u8::from(self.rng.chance(0.5)));
        let f = obs.frame;
        Ok(PolicyAction {
            row: self.row,
            viz: PolicyViz {
                attention: Some(image::GrayImage::from_fn(8, 8, |x, y| {
                    image::Luma([(x * 30 + y) as u8])
                })),
                masked: Some(f.clone()),
                reconstruction: Some(image::imageops::flip_horizontal(f)),
            },
            ..PolicyAction::default()
        })
    }
}

fn wander() -> Result<Wander, EvalError> {
    Ok(Wander {
        rng: Rng::new(0),
        row: [0.0; 7],
    })
}

#[test]
fn the_expert_succeeds_and_results_do_not_depend_on_threads() {
    let cfg = config(3, 60.0, 2);
    let calls = AtomicUsize::new(0);
    let a = evaluate(&cfg, || Ok(ExpertPolicy::new(64)), &|done, total| {
        assert!(done <= total && total == 12);
        calls.fetch_add(1, Ordering::SeqCst);
    })
    .unwrap();
    assert_eq!(calls.load(Ordering::SeqCst), 12);
    assert_eq!(a.trials.len(), 12);
    let k = a.trials.iter().filter(|t| t.success).count();
    eprintln!("{}", a.markdown());
    assert!(
        k * 10 >= 9 * a.trials.len(),
        "expert: {k}/12\n{}",
        a.markdown()
    );
    assert!(
        a.trials.iter().all(|t| t.rejected_commands == 0),
        "{:?}",
        a.trials
    );
    // Sorted by (task, clutter, trial) in config order, with real clutter counts.
    let order: Vec<(TaskSpec, String, usize)> = a
        .trials
        .iter()
        .map(|t| (t.task, t.clutter.clone(), t.trial))
        .collect();
    let mut want = Vec::new();
    for task in TASKS {
        for c in ["none", "2-3"] {
            for i in 0..3 {
                want.push((task, c.to_owned(), i));
            }
        }
    }
    assert_eq!(order, want);
    for t in &a.trials {
        let range = if t.clutter == "none" { 0..=0 } else { 2..=3 };
        assert!(range.contains(&t.clutter_count), "{t:?}");
        assert!(t.success == (t.reason == "success"), "{t:?}");
    }
    // Same config on one thread: the same trials, bit for bit.
    let b = evaluate(
        &EvalConfig { threads: 1, ..cfg },
        || Ok(ExpertPolicy::new(64)),
        &no_progress,
    )
    .unwrap();
    assert_eq!(a.trials, b.trials);
    assert_eq!(a.cells, b.cells);
}

#[test]
fn a_tilting_dumbbell_is_not_a_fall() {
    // Under the first rule (`!Outcome::on_table`) this trial ended at 2.3 s as
    // `target off table`: the grasped dumbbell's bounding box dipped to -1.01 cm.
    let task = TaskSpec::PAPER[3];
    let seed = trial_seed(1, &task, Clutter::NONE, 2);
    let mut expert = ExpertPolicy::new(16);
    let r = run_trial(&mut expert, task, Clutter::NONE, 2, seed, 120.0, None).unwrap();
    assert!(r.success, "{r:?}");
    assert_eq!(r.seed, 7_101_001_668_048_254_232);
}

#[test]
fn a_stochastic_policy_is_deterministic_and_trials_are_recorded() {
    let dir = scratch("rrd");
    let cfg = EvalConfig {
        tasks: vec![TASKS[0]],
        clutter: vec![Clutter::PAPER],
        rrd_dir: Some(dir.clone()),
        rrd_trials: 1,
        ..config(3, 3.0, 3)
    };
    let a = evaluate(&cfg, wander, &no_progress).unwrap();
    let b = evaluate(
        &EvalConfig {
            threads: 1,
            rrd_dir: None,
            ..cfg.clone()
        },
        wander,
        &no_progress,
    )
    .unwrap();
    assert_eq!(a.trials, b.trials);
    assert!(
        a.trials.iter().all(|t| t.tool_travel_m > 0.0),
        "{:?}",
        a.trials
    );
    // Trials differ from each other (their seeds do).
    assert_ne!(a.trials[0].seed, a.trials[1].seed);
    assert_ne!(a.trials[0].tool_travel_m, a.trials[1].tool_travel_m);
    let files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(files.len(), 1, "{files:?}");
    assert!(files[0].extension().is_some_and(|e| e == "rrd"));
    let len = std::fs::metadata(&files[0]).unwrap().len();
    assert!(len > 10_000, "{} is {len} bytes", files[0].display());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn holding_home_never_succeeds_and_reports_round_trip() {
    let cfg = config(3, 20.0, 2);
    let r = evaluate(&cfg, || Ok(HoldHome), &no_progress).unwrap();
    assert_eq!(r.trials.len(), 12);
    for t in &r.trials {
        assert!(!t.success, "{t:?}");
        assert_eq!(t.reason, "timeout");
        assert!((t.seconds - 20.0).abs() < 1e-4, "{t:?}");
        assert_eq!(t.policy_steps, 40);
        assert_eq!(t.rejected_commands, 0);
    }
    assert!(r.cells.iter().all(|c| c.successes == 0 && c.trials == 3));
    assert_eq!(r.overall.len(), 2);
    assert_eq!(r.overall[0].1.trials, 6);
    assert!((r.overall[0].1.wilson95.1 - 0.390).abs() < 1e-3);

    let dir = scratch("report");
    r.write_all(&dir).unwrap();
    // trials.csv: a header and one row per trial, every row as wide as the header.
    let text = std::fs::read_to_string(dir.join("trials.csv")).unwrap();
    let rows = parse_csv(&text);
    assert_eq!(rows[0].join(","), TRIALS_HEADER);
    assert_eq!(rows.len(), 1 + r.trials.len());
    assert!(rows.iter().all(|row| row.len() == rows[0].len()));
    let col = |name: &str| rows[0].iter().position(|h| h == name).unwrap();
    assert_eq!(rows[1][col("task")], TASKS[0].slug());
    assert_eq!(rows[1][col("success")], "false");
    assert_eq!(rows[1][col("seed")], r.trials[0].seed.to_string());
    // cells.csv: one row per cell plus one per clutter condition.
    let text = std::fs::read_to_string(dir.join("cells.csv")).unwrap();
    let rows = parse_csv(&text);
    assert_eq!(rows[0].join(","), CELLS_HEADER);
    assert_eq!(rows.len(), 1 + 4 + 2);
    assert_eq!(rows[5][1], "all");
    // report.json reads back to the same report.
    let text = std::fs::read_to_string(dir.join("report.json")).unwrap();
    let back: EvalReport = serde_json::from_str(&text).unwrap();
    assert_eq!(back, r);
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(v["trials"].as_array().unwrap().len(), 12);
    assert_eq!(v["cells"].as_array().unwrap().len(), 4);
    // results.md: a row per task plus the overall row, the seed and trial count stated.
    let md = std::fs::read_to_string(dir.join("results.md")).unwrap();
    assert!(
        md.contains("seed 7") && md.contains("3 trials per cell"),
        "{md}"
    );
    let table_rows = md.lines().filter(|l| l.starts_with("| ")).count();
    assert_eq!(table_rows, 1 + 2 + 1, "{md}");
    assert!(md.contains("0/6 · 0 % [0–39]"), "{md}");
    assert!(md.contains("12 timeout"), "{md}");
    // success.png.
    let png = image::open(dir.join("success.png")).unwrap().to_rgb8();
    assert_eq!(png.dimensions(), (900, 540));
    let _ = std::fs::remove_dir_all(&dir);

    // Comparison of two reports.
    let mut other = r.clone();
    other.policy = "other".into();
    other
        .trials
        .iter_mut()
        .take(2)
        .for_each(|t| t.success = true);
    other.summarise();
    let md = comparison_markdown(&[r.clone(), other.clone()]);
    assert!(md.contains("| hold-home") && md.contains("| other"), "{md}");
    assert!(md.contains("2/6 · 33 %"), "{md}");
    let img = comparison_chart_png(&[r, other], 500, 300);
    assert_eq!(img.dimensions(), (500, 300));
}

#[test]
fn nan_rows_are_all_rejected_and_the_arm_never_moves() {
    let calls = Arc::new(AtomicUsize::new(0));
    let cfg = EvalConfig {
        tasks: vec![TASKS[1]],
        clutter: vec![Clutter::NONE],
        ..config(2, 5.0, 2)
    };
    let c = calls.clone();
    let r = evaluate(&cfg, move || Ok(NanPolicy(c.clone())), &no_progress).unwrap();
    assert_eq!(calls.load(Ordering::SeqCst), 100);
    for t in &r.trials {
        assert_eq!(t.policy_steps, 50);
        assert_eq!(t.rejected_commands, 50, "{t:?}");
        assert_eq!(t.tool_travel_m, 0.0);
        assert!(!t.success && t.reason == "timeout");
    }
}

#[test]
fn the_chart_has_the_requested_size_and_is_drawn() {
    let cfg = EvalConfig {
        tasks: vec![TASKS[0]],
        clutter: vec![Clutter::NONE, Clutter::exactly(1)],
        ..config(2, 0.5, 1)
    };
    let mut r = evaluate(&cfg, || Ok(HoldHome), &no_progress).unwrap();
    r.trials[0].success = true;
    r.summarise();
    for (w, h) in [(640, 400), (300, 200), (1200, 700)] {
        let img = r.chart_png(w, h);
        assert_eq!(img.dimensions(), (w, h));
        let white = img.pixels().filter(|p| p.0 == [255, 255, 255]).count();
        let dark = img.pixels().filter(|p| p.0.iter().all(|&c| c < 80)).count();
        let coloured = img.pixels().filter(|p| p.0 == [60, 60, 60]).count();
        let n = (w * h) as usize;
        assert!(white < n * 98 / 100, "{w}x{h}: almost blank");
        assert!(dark > 200, "{w}x{h}: no text or axes ({dark})");
        assert!(coloured > 100, "{w}x{h}: no bar ({coloured})");
    }
    // Tiny sizes do not panic.
    assert_eq!(r.chart_png(10, 5).dimensions(), (10, 5));
}

#[test]
fn errors_and_bad_configs_are_reported() {
    struct Broken;
    impl Policy for Broken {
        fn name(&self) -> String {
            "broken".into()
        }
        fn input_size(&self) -> u32 {
            8
        }
        fn period_steps(&self) -> u32 {
            1
        }
        fn reset(&mut self, _: TaskSpec, _: u64) -> Result<(), EvalError> {
            Ok(())
        }
        fn act(&mut self, _: &Observation) -> Result<PolicyAction, EvalError> {
            Err(EvalError::Policy("model exploded".into()))
        }
    }
    let cfg = config(2, 1.0, 2);
    match evaluate(&cfg, || Ok(Broken), &no_progress) {
        Err(EvalError::Policy(m)) => assert_eq!(m, "model exploded"),
        other => panic!("{other:?}"),
    }
    match evaluate(
        &cfg,
        || Err::<Broken, _>(EvalError::Policy("no weights".into())),
        &no_progress,
    ) {
        Err(EvalError::Policy(m)) => assert_eq!(m, "no weights"),
        other => panic!("{other:?}"),
    }
    for bad in [
        EvalConfig {
            trials: 0,
            ..cfg.clone()
        },
        EvalConfig {
            tasks: vec![TASKS[0], TASKS[0]],
            ..cfg.clone()
        },
        EvalConfig {
            max_seconds: f32::NAN,
            ..cfg.clone()
        },
        EvalConfig {
            clutter: vec![],
            ..cfg.clone()
        },
    ] {
        assert!(matches!(
            evaluate(&bad, || Ok(HoldHome), &no_progress),
            Err(EvalError::Config(_))
        ));
    }
}

#[test]
fn trial_seeds_are_distinct() {
    let mut seen = std::collections::HashSet::new();
    for task in TaskSpec::PAPER {
        for clutter in [Clutter::NONE, Clutter::PAPER, Clutter::exactly(3)] {
            for trial in 0..50 {
                assert!(seen.insert(trial_seed(1, &task, clutter, trial)));
            }
        }
    }
    assert_ne!(
        trial_seed(1, &TASKS[0], Clutter::NONE, 0),
        trial_seed(2, &TASKS[0], Clutter::NONE, 0)
    );
}

/// A small RFC 4180 reader (quoted fields, doubled quotes).
fn parse_csv(text: &str) -> Vec<Vec<String>> {
    let mut rows = Vec::new();
    for line in text.lines().filter(|l| !l.is_empty()) {
        let mut row = Vec::new();
        let mut field = String::new();
        let mut quoted = false;
        let mut chars = line.chars().peekable();
        while let Some(c) = chars.next() {
            match (c, quoted) {
                ('"', true) if chars.peek() == Some(&'"') => {
                    field.push('"');
                    chars.next();
                }
                ('"', _) => quoted = !quoted,
                (',', false) => row.push(std::mem::take(&mut field)),
                (c, _) => field.push(c),
            }
        }
        row.push(field);
        rows.push(row);
    }
    rows
}
