//! Training and closed-loop evaluation through the real binary: every
//! method trains and evaluates end to end, a resumed run equals an
//! uninterrupted one byte for byte, and bad data stops before training.

use asor_tests::{asor, run, scratch};
use std::path::Path;
use std::sync::OnceLock;
use std::time::Duration;

const T: Duration = Duration::from_secs(600);

fn ok(o: &std::process::Output, what: &str) {
    assert!(
        o.status.success(),
        "{what} failed:\n{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

/// One small 32² data directory shared by the tests of this module.
fn data() -> &'static Path {
    static DATA: OnceLock<std::path::PathBuf> = OnceLock::new();
    DATA.get_or_init(|| {
        let dir = scratch("learn-data").join("data");
        let o = run(
            asor(&[
                "quickstart",
                "--out",
                dir.to_str().unwrap(),
                "--size",
                "32",
                "--episodes",
                "1",
            ]),
            T,
        );
        ok(&o, "quickstart");
        dir
    })
}

fn train(
    method: &str,
    out: &Path,
    steps: &str,
    motor: &str,
    extra: &[&str],
) -> std::process::Output {
    let mut args = vec![
        "train",
        "--method",
        method,
        "--config",
        "tiny",
        "--data",
        data().to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--steps",
        steps,
        "--motor-steps",
        motor,
        "--checkpoint-every",
        "2",
        "--image-every",
        "2",
    ];
    args.extend_from_slice(extra);
    run(asor(&args), T)
}

/// Sampling batch k + 1 beside step k (the default) trains the same
/// network, byte for byte, as sampling it after; both runs write their
/// time split.
#[test]
fn prefetching_the_next_batch_changes_nothing_but_the_time() {
    let root = scratch("learn-prefetch");
    let (a, b) = (root.join("on"), root.join("off"));
    ok(&train("asor-ea", &a, "4", "0", &[]), "prefetch");
    ok(
        &train("asor-ea", &b, "4", "0", &["--no-prefetch"]),
        "no prefetch",
    );
    let w = |d: &Path| std::fs::read(d.join("checkpoint/model.safetensors")).unwrap();
    assert!(
        w(&a) == w(&b),
        "the weights differ with and without prefetch"
    );
    for (d, on) in [(&a, true), (&b, false)] {
        let t: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(d.join("timing.json")).unwrap()).unwrap();
        assert_eq!(t["prefetch"], on);
        assert_eq!(t["steps"], 4);
        assert!(t["images_per_s"].as_f64().unwrap() > 0.0, "{t}");
    }
}

#[test]
fn every_method_trains_then_evaluates_end_to_end() {
    let root = scratch("learn-e2e");
    let mut runs = Vec::new();
    for m in ["no-attention", "tfa", "asor-ia", "asor-ea"] {
        let out = root.join(m);
        ok(&train(m, &out, "3", "3", &[]), m);
        for f in ["config.json", "model.safetensors", "trainer.json"] {
            assert!(out.join("checkpoint").join(f).is_file(), "{m}: {f}");
        }
        let metrics = std::fs::read_to_string(out.join("metrics.csv")).unwrap();
        assert!(metrics.lines().count() >= 2, "{m}: {metrics}");
        assert!(std::fs::metadata(out.join("train.rrd")).unwrap().len() > 1000);
        runs.push(out.to_str().unwrap().to_string());
    }
    let ev = root.join("eval");
    let o = run(
        asor(&[
            "eval",
            "--checkpoint",
            &runs.join(","),
            "--tasks",
            "pick up the red bowl,push the blue box from left to right",
            "--trials",
            "1",
            "--max-seconds",
            "8",
            "--record",
            "1",
            "--out",
            ev.to_str().unwrap(),
        ]),
        T,
    );
    ok(&o, "eval");
    let cmp = std::fs::read_to_string(ev.join("comparison.md")).unwrap();
    for m in ["no-attention", "tfa", "asor-ia", "asor-ea"] {
        assert!(cmp.contains(m), "{cmp}");
        let trials = std::fs::read_to_string(ev.join(m).join("trials.csv")).unwrap();
        // Header + 2 tasks × 2 clutter conditions × 1 trial.
        assert_eq!(trials.lines().count(), 5, "{m}: {trials}");
        assert!(
            ev.join(m).join("rrd").read_dir().unwrap().count() >= 4,
            "{m}: recordings"
        );
    }
    assert!(ev.join("comparison.png").is_file());
}

/// The attention warm-up and ramp, the straight-through mask, the cut
/// masked-frame gradient and the authors' motor fine-tuning settings.
const SCHEDULE: &[&str] = &[
    "--att-warmup",
    "1",
    "--att-ramp",
    "2",
    "--mask-grad",
    "straight-through",
    "--cut-rec-att",
    "--motor-batch",
    "4",
    "--motor-target-noise",
    "0.05",
];

#[test]
fn a_resumed_run_equals_an_uninterrupted_one() {
    let root = scratch("learn-resume");
    let straight = root.join("straight");
    ok(&train("asor-ea", &straight, "4", "3", SCHEDULE), "straight");
    let split = root.join("split");
    ok(&train("asor-ea", &split, "2", "3", SCHEDULE), "first half");
    // The first half saved after its 2 steps (inside the ramp) and a motor
    // fine-tuning; continue to 4 from the joint motor network and fine-tune.
    let mut resume = SCHEDULE.to_vec();
    resume.push("--resume");
    ok(&train("asor-ea", &split, "4", "3", &resume), "resume");
    let a = std::fs::read(straight.join("checkpoint/model.safetensors")).unwrap();
    let b = std::fs::read(split.join("checkpoint/model.safetensors")).unwrap();
    assert!(
        a == b,
        "weights differ after resume ({} vs {} bytes)",
        a.len(),
        b.len()
    );
    let a = std::fs::read(straight.join("checkpoint/optimizer-net.safetensors")).unwrap();
    let b = std::fs::read(split.join("checkpoint/optimizer-net.safetensors")).unwrap();
    assert!(a == b, "optimizer state differs after resume");
}

/// A run started without the cut's split backward, as every run before
/// 2026-12-22 was (their `trainer.json` has no `cut_split`), keeps that
/// backward at a resume, even from a command line without
/// `--no-cut-split`: resumed, it equals the same run uninterrupted.
#[test]
fn a_run_from_before_the_split_backward_resumes_with_its_own() {
    let root = scratch("learn-unsplit");
    let mut unsplit = SCHEDULE.to_vec();
    unsplit.push("--no-cut-split");
    let straight = root.join("straight");
    ok(&train("asor-ea", &straight, "4", "0", &unsplit), "straight");
    let parted = root.join("parted");
    ok(&train("asor-ea", &parted, "2", "0", &unsplit), "first half");
    // Make its plan an old one: no `cut_split` at all.
    let tj = parted.join("checkpoint/trainer.json");
    let mut t: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&tj).unwrap()).unwrap();
    let plan = t["plan"].as_object_mut().unwrap();
    assert_eq!(
        plan.remove("cut_split"),
        Some(serde_json::Value::Bool(false))
    );
    std::fs::write(&tj, serde_json::to_string(&t).unwrap()).unwrap();
    let mut resume = SCHEDULE.to_vec();
    resume.push("--resume");
    ok(&train("asor-ea", &parted, "4", "0", &resume), "resume");
    let a = std::fs::read(straight.join("checkpoint/model.safetensors")).unwrap();
    let b = std::fs::read(parted.join("checkpoint/model.safetensors")).unwrap();
    assert!(a == b, "weights differ after resuming an unsplit run");
    let t: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&tj).unwrap()).unwrap();
    assert_eq!(t["plan"]["cut_split"], serde_json::Value::Bool(false));
}

/// An area ceiling may be set when a finished attention pretraining is
/// resumed for more attention steps (`att-more.sh`): the plan keeps it,
/// a plain resume after that keeps it too, the metrics rows after it
/// follow a header of their own, and a ceiling at or below the run's
/// floor is refused.
#[test]
fn an_area_ceiling_set_at_a_resume_is_kept_and_heads_its_rows() {
    let root = scratch("learn-ceiling");
    let mut sched = SCHEDULE.to_vec();
    sched.extend_from_slice(&["--att-seqs", "2", "--att-area-floor", "0.03"]);
    sched.extend_from_slice(&["--att-pretrain", "2"]);
    let out = root.join("run");
    ok(&train("asor-ea", &out, "0", "0", &sched), "pretraining");
    let out_s = out.to_str().unwrap();
    let resume = |extra: &[&str]| {
        let mut args = vec!["train", "--resume", "--out", out_s];
        args.extend_from_slice(extra);
        run(asor(&args), T)
    };
    let low = resume(&["--att-pretrain", "4", "--att-area-ceiling", "0.02"]);
    assert!(!low.status.success(), "a ceiling under the floor was taken");
    ok(
        &resume(&["--att-pretrain", "4", "--att-area-ceiling", "0.15"]),
        "more steps with a ceiling",
    );
    ok(&resume(&["--att-pretrain", "5"]), "a plain resume");
    let tj = out.join("checkpoint/trainer.json");
    let t: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&tj).unwrap()).unwrap();
    assert_eq!(t["att_step"], serde_json::json!(5));
    assert_eq!(t["plan"]["att_area_ceiling"], serde_json::json!(0.15));
    assert_eq!(t["plan"]["att_area_floor"], serde_json::json!(0.03));
    let metrics = std::fs::read_to_string(out.join("metrics-att.csv")).unwrap();
    let lines: Vec<&str> = metrics.lines().collect();
    let heads: Vec<usize> = (0..lines.len())
        .filter(|&i| lines[i].starts_with("att_step,"))
        .collect();
    assert_eq!(heads.len(), 2, "{metrics}");
    assert!(!lines[heads[0]].contains("att_ceiling"), "{metrics}");
    assert!(lines[heads[1]].contains(",att_ceiling,"), "{metrics}");
    let width = |l: &str| l.split(',').count();
    for (i, l) in lines.iter().enumerate() {
        let head = heads.iter().rev().find(|&&h| h <= i).unwrap();
        assert_eq!(width(l), width(lines[*head]), "row {i}: {l}");
    }
    let steps: Vec<&str> = lines
        .iter()
        .filter(|l| !l.starts_with("att_step,"))
        .map(|l| l.split(',').next().unwrap())
        .collect();
    // Rows every 10 steps and at each invocation's last step.
    assert_eq!(steps, ["0", "1", "3", "4"], "{metrics}");
}

#[test]
fn attention_steps_train_only_the_attention_and_resume_exactly() {
    let root = scratch("learn-att-pretrain");
    let mut sched = SCHEDULE.to_vec();
    // With every attention option on: the extra passes (negatives, clean
    // and cluttered; the masked-frame classifier) keep the run resumable.
    sched.extend_from_slice(&[
        "--att-seqs",
        "2",
        "--att-negatives",
        "--att-clutter-negatives",
        "--att-classify-masked",
    ]);
    let with = |n: &'static str| {
        let mut v = sched.clone();
        v.extend_from_slice(&["--att-pretrain", n]);
        v
    };
    // Attention steps alone change the attention network and nothing else.
    let alone = root.join("alone");
    ok(
        &train("asor-ea", &alone, "0", "0", &with("2")),
        "attention only",
    );
    let fresh = root.join("fresh");
    ok(&train("asor-ea", &fresh, "0", "0", &sched), "no steps");
    let weights = |d: &Path| {
        let bytes = std::fs::read(d.join("checkpoint/model.safetensors")).unwrap();
        safetensors_tensors(&bytes)
    };
    let (a, f) = (weights(&alone), weights(&fresh));
    let mut att_changed = 0;
    for (name, t) in &a {
        let same = f.get(name) == Some(t);
        if name.starts_with("att.") {
            att_changed += usize::from(!same);
        } else if !name.contains("running_") {
            assert!(same, "{name} changed in attention-only steps");
        }
    }
    assert!(
        att_changed > 4,
        "only {att_changed} attention tensors changed"
    );
    let metrics = std::fs::read_to_string(alone.join("metrics-att.csv")).unwrap();
    assert!(metrics.starts_with("att_step,total,"), "{metrics}");
    // 3 attention steps then 2 joint steps equal 1 + (grown to 3) + 2.
    let straight = root.join("straight");
    ok(
        &train("asor-ea", &straight, "2", "3", &with("3")),
        "straight",
    );
    let split = root.join("split");
    ok(
        &train("asor-ea", &split, "0", "3", &with("1")),
        "first part",
    );
    let mut resume = with("3");
    resume.push("--resume");
    ok(&train("asor-ea", &split, "2", "3", &resume), "resume");
    for f in [
        "model.safetensors",
        "optimizer-net.safetensors",
        "optimizer-att.safetensors",
    ] {
        let a = std::fs::read(straight.join("checkpoint").join(f)).unwrap();
        let b = std::fs::read(split.join("checkpoint").join(f)).unwrap();
        assert!(a == b, "{f} differs after resume");
    }
    // Once joint steps ran, the attention steps are fixed.
    let o = train("asor-ea", &split, "2", "3", &{
        let mut v = with("5");
        v.push("--resume");
        v
    });
    assert!(!o.status.success(), "--att-pretrain grew after joint steps");
}

#[test]
fn interleaved_attention_steps_follow_each_joint_step_and_resume_exactly() {
    let root = scratch("learn-att-interleave");
    let mut sched = SCHEDULE.to_vec();
    sched.extend_from_slice(&["--att-seqs", "2", "--att-pretrain", "1"]);
    let with = |k: &'static str, resume: bool| {
        let mut v = sched.clone();
        v.extend_from_slice(&["--att-interleave", k]);
        if resume {
            v.push("--resume");
        }
        v
    };
    let att_steps = |d: &Path| {
        let t = std::fs::read_to_string(d.join("checkpoint/trainer.json")).unwrap();
        let v: serde_json::Value = serde_json::from_str(&t).unwrap();
        v["att_step"].as_u64().unwrap()
    };
    // 1 attention step, then 2 joint steps each followed by one.
    let straight = root.join("straight");
    ok(
        &train("asor-ea", &straight, "2", "0", &with("1", false)),
        "straight",
    );
    assert_eq!(att_steps(&straight), 3);
    // The same stopped after one joint step and resumed.
    let split = root.join("split");
    ok(
        &train("asor-ea", &split, "1", "0", &with("1", false)),
        "first part",
    );
    assert_eq!(att_steps(&split), 2);
    ok(
        &train("asor-ea", &split, "2", "0", &with("1", true)),
        "resume",
    );
    for f in ["model.safetensors", "optimizer-att.safetensors"] {
        let a = std::fs::read(straight.join("checkpoint").join(f)).unwrap();
        let b = std::fs::read(split.join("checkpoint").join(f)).unwrap();
        assert!(a == b, "{f} differs after resume");
    }
}

/// Tensor name → raw bytes of a safetensors file.
fn safetensors_tensors(bytes: &[u8]) -> std::collections::HashMap<String, Vec<u8>> {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let data = &bytes[8 + n..];
    header
        .as_object()
        .unwrap()
        .iter()
        .filter(|(k, _)| *k != "__metadata__")
        .map(|(k, v)| {
            let off = v["data_offsets"].as_array().unwrap();
            let (a, b) = (
                off[0].as_u64().unwrap() as usize,
                off[1].as_u64().unwrap() as usize,
            );
            (k.clone(), data[a..b].to_vec())
        })
        .collect()
}

#[test]
fn a_second_motor_fine_tuning_starts_from_the_joint_motor_network() {
    let root = scratch("learn-refinetune");
    let direct = root.join("direct");
    ok(
        &train("asor-ea", &direct, "2", "3", &["--motor-batch", "4"]),
        "direct",
    );
    let again = root.join("again");
    ok(
        &train("asor-ea", &again, "2", "3", &["--motor-batch", "2"]),
        "first fine-tuning",
    );
    // Only the motor settings change: the joint steps are not rerun and the
    // fine-tuning starts from the motor network they left.
    let first = std::fs::read(again.join("checkpoint/model.safetensors")).unwrap();
    ok(
        &train(
            "asor-ea",
            &again,
            "2",
            "3",
            &["--motor-batch", "4", "--resume"],
        ),
        "second fine-tuning",
    );
    let a = std::fs::read(direct.join("checkpoint/model.safetensors")).unwrap();
    let b = std::fs::read(again.join("checkpoint/model.safetensors")).unwrap();
    assert!(first != b, "the second fine-tuning changed nothing");
    assert!(a == b, "a second fine-tuning differs from a direct one");
    // Other settings still refuse a resume.
    let o = train("asor-ea", &again, "2", "3", &["--lr", "1e-3", "--resume"]);
    assert!(
        !o.status.success(),
        "a resume with another --lr was accepted"
    );
}

#[test]
fn diagnose_measures_a_checkpoint_on_held_out_scenes() {
    let root = scratch("learn-diagnose");
    let run_dir = root.join("asor-ea");
    ok(&train("asor-ea", &run_dir, "2", "2", &[]), "train");
    let data_dir = data();
    let diagnose = |out: &Path, extra: &[&str]| {
        let mut args = vec![
            "diagnose",
            "--checkpoint",
            run_dir.to_str().unwrap(),
            "--data",
            data_dir.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--rc-scenes",
            "6",
            "--scenes-per-task",
            "1",
            "--demos-per-task",
            "1",
        ];
        args.extend_from_slice(extra);
        run(asor(&args), T)
    };
    let out = root.join("diag");
    let o = diagnose(&out, &[]);
    ok(&o, "diagnose");
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains("invariance") && text.contains("motor NLL"),
        "{text}"
    );
    let d: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("asor-ea/diagnose.json")).unwrap()).unwrap();
    let share = |v: &serde_json::Value| {
        let x = v.as_f64().unwrap();
        assert!((0.0..=1.0).contains(&x), "{v}");
    };
    for k in [
        "shape_accuracy",
        "colour_accuracy",
        "target_inside",
        "distractors_outside",
        "open_share",
        "arm_weight",
    ] {
        share(&d["attention_rc"][k]);
        share(&d["attention_eval"][k]);
    }
    assert_eq!(d["attention_rc"]["frames"], 6);
    let inv = &d["invariance"];
    assert!(inv["pairs"].as_u64().unwrap() >= 10, "{inv}");
    for k in ["between_frames", "pasted", "rendered", "pasted_ratio"] {
        let x = inv[k].as_f64().unwrap();
        assert!(x.is_finite() && x >= 0.0, "{k}: {x}");
    }
    let shift = inv["mask_shift_rendered"].as_f64().unwrap();
    assert!(shift.is_finite() && shift >= 0.0, "{inv}");
    // Rendered clutter moves the latent of a real network at least a little.
    assert!(inv["rendered"].as_f64().unwrap() > 0.0, "{inv}");
    let m = &d["motor"];
    assert!(
        m["steps"].as_u64().unwrap() > 0 && m["nll"].as_f64().unwrap().is_finite(),
        "{m}"
    );
    assert!(
        std::fs::metadata(out.join("asor-ea/diagnose.rrd"))
            .unwrap()
            .len()
            > 1000
    );
    assert!(out.join("diagnose.md").is_file());
    // With batch statistics the same scenes give other latents.
    let out2 = root.join("diag-batch");
    let o = diagnose(&out2, &["--batch-stats"]);
    ok(&o, "diagnose --batch-stats");
    let md = std::fs::read_to_string(out2.join("diagnose.md")).unwrap();
    assert!(md.contains("batch statistics"), "{md}");
    let d2: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out2.join("asor-ea/diagnose.json")).unwrap())
            .unwrap();
    assert_ne!(
        d2["invariance"]["between_frames"], d["invariance"]["between_frames"],
        "--batch-stats changed nothing"
    );
}

#[test]
fn the_shipped_checkpoints_load_and_run_closed_loop() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
    let runs: Vec<String> = ["no-attention-cpu", "asor-ea-cpu"]
        .iter()
        .map(|m| root.join(m).to_str().unwrap().to_string())
        .collect();
    let ev = scratch("learn-shipped");
    let o = run(
        asor(&[
            "eval",
            "--checkpoint",
            &runs.join(","),
            "--tasks",
            "push the red bowl from left to right",
            "--trials",
            "2",
            "--max-seconds",
            "20",
            "--out",
            ev.to_str().unwrap(),
        ]),
        T,
    );
    ok(&o, "eval of the shipped checkpoints");
    for m in ["no-attention", "asor-ea"] {
        let trials = std::fs::read_to_string(ev.join(m).join("trials.csv")).unwrap();
        assert_eq!(trials.lines().count(), 5, "{m}: {trials}");
    }
}

#[test]
fn bad_data_stops_before_training() {
    let root = scratch("learn-bad");
    // No cut-out library: a clear error naming it, and no run directory.
    let broken = root.join("broken");
    std::fs::create_dir_all(&broken).unwrap();
    for d in ["demos-clean", "empty", "real-clutter"] {
        copy_dir(&data().join(d), &broken.join(d));
    }
    let out = root.join("run");
    let mut args = vec![
        "train",
        "--config",
        "tiny",
        "--data",
        broken.to_str().unwrap(),
    ];
    args.extend(["--out", out.to_str().unwrap(), "--steps", "2"]);
    let o = run(asor(&args), T);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("cutouts"), "{err}");
    assert!(!out.join("checkpoint").exists());
    // The wrong image size for the configuration.
    let o = run(
        asor(&[
            "train",
            "--config",
            "cpu",
            "--data",
            data().to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--steps",
            "2",
        ]),
        T,
    );
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("32x32") && err.contains("64x64"), "{err}");
    // An unknown method.
    let o = run(
        asor(&[
            "train",
            "--method",
            "asor-xx",
            "--data",
            data().to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]),
        T,
    );
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("unknown method"));
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let p = e.path();
        if p.is_dir() {
            copy_dir(&p, &to.join(e.file_name()));
        } else {
            std::fs::copy(&p, to.join(e.file_name())).unwrap();
        }
    }
}

/// The joint step a run's checkpoint holds (after putting back a checkpoint
/// a kill left moved aside, as `--resume` does), or None before the first.
fn checkpoint_step(run: &Path) -> Option<u64> {
    let ck = run.join("checkpoint");
    let old = run.join(".checkpoint.old");
    let dir = if ck.join("trainer.json").is_file() {
        ck
    } else if old.join("trainer.json").is_file() {
        old
    } else {
        return None;
    };
    let text = std::fs::read_to_string(dir.join("trainer.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text)
        .unwrap_or_else(|e| panic!("{}: torn trainer.json: {e}", dir.display()));
    let motor = v["motor_done"].as_bool().unwrap();
    Some(v["step"].as_u64().unwrap() * 2 + u64::from(motor))
}

#[test]
fn twenty_sigkills_at_random_moments_lose_nothing_beyond_the_last_checkpoint() {
    use asor_world::Rng;
    use std::time::Instant;
    let root = scratch("learn-sigkill");
    let cmd = |out: &Path, resume: bool| {
        let mut args = vec![
            "train",
            "--method",
            "no-attention",
            "--config",
            "tiny",
            "--data",
            data().to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--steps",
            "24",
            "--motor-steps",
            "12",
            "--checkpoint-every",
            "1",
        ];
        if resume {
            args.push("--resume");
        }
        asor(&args)
    };
    let straight = root.join("straight");
    let t0 = Instant::now();
    ok(&run(cmd(&straight, false), T), "uninterrupted run");
    let whole = t0.elapsed();

    // Kill at a moment drawn uniformly over a tenth of the whole run (a
    // start, data loading, steps, checkpoint writes and swaps), then resume.
    let killed = root.join("killed");
    let mut rng = Rng::new(0x5167);
    let (mut kills, mut starts) = (0, 0);
    let mut last: Option<u64> = None;
    while kills < 20 {
        starts += 1;
        assert!(starts < 200, "the run kept finishing before its kill");
        let resume = checkpoint_step(&killed).is_some();
        if !resume && killed.exists() {
            // Killed before its first checkpoint: nothing to keep.
            std::fs::remove_dir_all(&killed).unwrap();
        }
        let mut child = cmd(&killed, resume)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let at = whole.mul_f32(0.1 * rng.unit());
        let deadline = Instant::now() + at;
        let mut finished = false;
        while Instant::now() < deadline {
            if child.try_wait().unwrap().is_some() {
                finished = true;
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        if finished {
            // The run ended before this kill: start it over from nothing.
            std::fs::remove_dir_all(&killed).unwrap();
            last = None;
            continue;
        }
        child.kill().unwrap(); // SIGKILL on Unix
        child.wait().unwrap();
        kills += 1;
        let now = checkpoint_step(&killed);
        assert!(
            now >= last,
            "kill {kills}: the checkpoint went back from {last:?} to {now:?}"
        );
        last = now;
    }
    assert!(last.is_some(), "no kill came after a checkpoint");
    ok(&run(cmd(&killed, true), T), "the resume after 20 kills");
    for file in ["model.safetensors", "optimizer-net.safetensors"] {
        let a = std::fs::read(straight.join("checkpoint").join(file)).unwrap();
        let b = std::fs::read(killed.join("checkpoint").join(file)).unwrap();
        assert!(a == b, "{file} differs from the uninterrupted run's");
    }
}

/// Every file of a checkpoint and the dataset's frames, emptied, cut in
/// half, cut by a byte and overwritten at the front: `asor train --resume`,
/// `asor eval` and a fresh `asor train` never panic, and when they stop the
/// error names the broken file (checkpoint files: `asor-model` wraps every
/// weights error with its path).
#[test]
fn corrupt_or_truncated_checkpoints_and_frames_are_clear_errors() {
    let root = scratch("learn-corrupt");
    let good = root.join("good");
    ok(
        &train("no-attention", &good, "2", "1", &[]),
        "the run to break",
    );
    type Corrupt = fn(&mut Vec<u8>);
    let corruptions: [(&str, Corrupt); 4] = [
        ("emptied", |b| b.clear()),
        ("halved", |b| b.truncate(b.len() / 2)),
        ("cut by a byte", |b| {
            b.pop();
        }),
        ("overwritten at the front", |b| {
            for x in b.iter_mut().take(16) {
                *x = 0xff;
            }
        }),
    ];
    let check = |o: &std::process::Output, file: &str, what: &str| {
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!err.contains("panicked"), "{what}: a panic\n{err}");
        assert!(o.status.code().is_some(), "{what}: killed by a signal");
        if !o.status.success() {
            assert!(
                err.contains(file),
                "{what}: the error does not name {file}\n{err}"
            );
        }
    };
    let mut files: Vec<String> = std::fs::read_dir(good.join("checkpoint"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    files.sort();
    assert!(files.len() >= 4, "{files:?}");
    let mut stopped = 0;
    for file in &files {
        for (how, corrupt) in &corruptions {
            let what = format!("{file} {how}");
            let run_dir = root.join("broken");
            let _ = std::fs::remove_dir_all(&run_dir);
            copy_dir(&good, &run_dir);
            let path = run_dir.join("checkpoint").join(file);
            let mut bytes = std::fs::read(&path).unwrap();
            corrupt(&mut bytes);
            std::fs::write(&path, &bytes).unwrap();
            let o = train("no-attention", &run_dir, "3", "1", &["--resume"]);
            check(&o, file, &format!("resume, {what}"));
            stopped += usize::from(!o.status.success());
            let ck = run_dir.join("checkpoint");
            let o = run(
                asor(&[
                    "eval",
                    "--checkpoint",
                    ck.to_str().unwrap(),
                    "--trials",
                    "1",
                    "--tasks",
                    "push the blue box",
                    "--clutter",
                    "none",
                    "--max-seconds",
                    "2",
                    "--out",
                    root.join("eval").to_str().unwrap(),
                ]),
                T,
            );
            check(&o, file, &format!("eval, {what}"));
        }
    }
    // Every emptied or halved file stops the resume.
    assert!(
        stopped >= 2 * files.len(),
        "{stopped} of {} stopped",
        4 * files.len()
    );

    // Every frame of the demonstrations broken the same way: training stops
    // on the first one it reads, naming it.
    for (how, corrupt) in &corruptions {
        let data_dir = root.join("data");
        let _ = std::fs::remove_dir_all(&data_dir);
        copy_dir(data(), &data_dir);
        let mut n = 0;
        for ep in std::fs::read_dir(data_dir.join("demos-clean/episodes")).unwrap() {
            for cam in std::fs::read_dir(ep.unwrap().path()).unwrap() {
                let cam = cam.unwrap().path();
                if !cam.is_dir() {
                    continue;
                }
                for f in std::fs::read_dir(&cam).unwrap() {
                    let f = f.unwrap().path();
                    let mut bytes = std::fs::read(&f).unwrap();
                    corrupt(&mut bytes);
                    std::fs::write(&f, &bytes).unwrap();
                    n += 1;
                }
            }
        }
        assert!(n > 0);
        let out = root.join(format!("run-{}", how.replace(' ', "-")));
        let o = run(
            asor(&[
                "train",
                "--method",
                "no-attention",
                "--config",
                "tiny",
                "--data",
                data_dir.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
                "--steps",
                "2",
                "--motor-steps",
                "1",
            ]),
            T,
        );
        check(&o, ".png", &format!("frames {how}"));
        // A PNG cut by its last byte (the end chunk's checksum) still holds
        // every pixel, and the decoder may take it; the others must stop.
        if *how != "cut by a byte" {
            let err = String::from_utf8_lossy(&o.stderr);
            assert!(
                !o.status.success(),
                "frames {how}: trained on broken frames"
            );
            assert!(err.contains("demos-clean"), "frames {how}: {err}");
        }
    }
}
