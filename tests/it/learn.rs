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

#[test]
fn a_resumed_run_equals_an_uninterrupted_one() {
    let root = scratch("learn-resume");
    let straight = root.join("straight");
    ok(&train("asor-ea", &straight, "4", "3", &[]), "straight");
    let split = root.join("split");
    ok(&train("asor-ea", &split, "2", "0", &[]), "first half");
    // The first half saved after its 2 steps; continue to 4 and fine-tune.
    ok(&train("asor-ea", &split, "4", "3", &["--resume"]), "resume");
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
