//! `asor replay`: a dataset's episodes and a recorded pipeline run through
//! the shipped checkpoints, with deadlines.

use crate::pipeline::{Up, repo};
use asor_tests::{asor, run, scratch};
use std::path::Path;
use std::time::Duration;

const T: Duration = Duration::from_secs(300);
const EA: &str = "models/asor-ea-cpu";
const NA: &str = "models/no-attention-cpu";

fn stderr(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// `asor replay` from the repository root; its `replay.json`.
fn replay(args: &[&str]) -> serde_json::Value {
    let mut cmd = asor(args);
    cmd.current_dir(repo());
    let o = run(cmd, T);
    assert!(o.status.success(), "asor {args:?}: {}", stderr(&o));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("| joint1 |"), "no table:\n{stdout}");
    let out = args
        .windows(2)
        .find(|w| w[0] == "--out")
        .map(|w| w[1])
        .expect("--out");
    serde_json::from_str(&std::fs::read_to_string(Path::new(out).join("replay.json")).unwrap())
        .unwrap()
}

/// The largest per-joint statistic `what` of a report.
fn largest(r: &serde_json::Value, what: &str) -> f64 {
    r["joints"]
        .as_array()
        .unwrap()
        .iter()
        .map(|j| j[what].as_f64().unwrap())
        .fold(0.0, f64::max)
}

/// A recorded dataset's episodes: a checkpoint against itself differs by
/// nothing, against the other shipped checkpoint by something; the same
/// replay twice gives the same bytes; the recording holds both sides.
#[test]
fn replay_of_a_dataset_compares_checkpoints_and_repeats_bit_for_bit() {
    let dir = scratch("replay-dataset");
    let ds = dir.join("od");
    let o = run(
        asor(&[
            "sim",
            "record",
            "--tasks",
            "pick up the red bowl, push the red bowl from left to right",
            "--episodes",
            "1",
            "--size",
            "64",
            "--out",
            ds.to_str().unwrap(),
        ]),
        T,
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let ds = ds.to_str().unwrap();

    let same = dir.join("same");
    let r = replay(&[
        "replay",
        ds,
        "--checkpoint",
        EA,
        "--against",
        EA,
        "--episodes",
        "1",
        "--out",
        same.to_str().unwrap(),
    ]);
    assert_eq!(r["episodes"].as_array().unwrap().len(), 1, "{r}");
    assert_eq!(r["episodes"][0]["index"], 1);
    assert!(r["steps"].as_u64().unwrap() > 20, "{r}");
    assert_eq!(largest(&r, "max"), 0.0, "a checkpoint against itself: {r}");

    let other = dir.join("other");
    let r = replay(&[
        "replay",
        ds,
        "--checkpoint",
        EA,
        "--against",
        NA,
        "--out",
        other.to_str().unwrap(),
    ]);
    assert_eq!(r["episodes"].as_array().unwrap().len(), 2, "{r}");
    assert!(
        largest(&r, "mean") > 1e-4,
        "two checkpoints agree exactly? {r}"
    );
    let paths = crate::rrd::entity_paths(&other.join("replay.rrd"));
    for want in [
        "frame",
        "new/attention",
        "new/masked",
        "new/reconstruction",
        "old/reconstruction",
        "command/joint1/new",
        "command/joint1/old",
        "command/joint1/recorded",
    ] {
        assert!(
            paths.iter().any(|p| p.trim_start_matches('/') == want),
            "{want} missing from replay.rrd: {paths:?}"
        );
    }
    // No attention network, no attention pictures.
    assert!(
        !paths
            .iter()
            .any(|p| p.trim_start_matches('/') == "old/attention")
    );

    // Against the recorded (expert) rows, twice: the same bytes.
    let (a, b) = (dir.join("a"), dir.join("b"));
    for out in [&a, &b] {
        replay(&[
            "replay",
            ds,
            "--checkpoint",
            NA,
            "--out",
            out.to_str().unwrap(),
        ]);
    }
    let read = |d: &Path| std::fs::read(d.join("replay.json")).unwrap();
    assert_eq!(read(&a), read(&b), "two replays differ");
    assert!(
        std::fs::read_to_string(a.join("replay.md"))
            .unwrap()
            .contains("| gripper |")
    );
}

/// `asor up` records its inputs; `asor replay` of the run through the
/// checkpoint that drove it gives the pipeline's commands back.
#[test]
fn a_run_replayed_through_its_own_checkpoint_gives_its_commands_back() {
    let up = Up::start(
        "replay-run",
        &[
            "--episodes",
            "2",
            "--task",
            "push the red bowl from left to right",
            "--clutter",
            "2-3",
            "--seed",
            "1",
            "--max-seconds",
            "6",
        ],
    );
    let run_dir = up.run_dir.clone();
    let (ok, stdout, stderr) = up.wait(Duration::from_secs(600));
    assert!(ok, "asor up failed\nstdout:\n{stdout}\nstderr:\n{stderr}");
    assert!(stdout.contains("inputs: 2 episodes"), "{stdout}");

    // The inputs read back: two episodes of the task, every row a 64² frame
    // and a command, the frame ids of the rows increasing.
    let inputs = run_dir.join("inputs");
    let ds = asor_data::Dataset::open(&inputs).unwrap();
    assert_eq!(ds.len(), 2);
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("summary.json")).unwrap())
            .unwrap();
    for (ep, s) in ds
        .episodes()
        .iter()
        .zip(summary["rows"].as_array().unwrap())
    {
        let meta = ep.meta();
        assert_eq!(meta.sentence, "push the red bowl from left to right");
        assert_eq!(meta.success, Some(s["outcome"] == "success"), "{s}");
        assert!(ep.len() >= 3, "{} rows", ep.len());
        // At most the frames the simulator published.
        assert!(ep.len() as u64 <= s["frames"].as_u64().unwrap(), "{s}");
        assert_eq!(ep.frame(0).unwrap().dimensions(), (64, 64));
        let ids: Vec<u64> = meta.extra["frame_ids"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap())
            .collect();
        assert_eq!(ids.len(), ep.len());
        assert!(ids.windows(2).all(|w| w[0] < w[1]), "{ids:?}");
        for st in ep.steps() {
            assert!(
                st.joints[..5].iter().all(|j| (0.2..=1.3).contains(j)),
                "{st:?}"
            );
        }
        assert_eq!(meta.extra["complete"], true, "{}", meta.extra);
    }
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(inputs.join("recorder.json")).unwrap())
            .unwrap();
    assert_eq!(report["counts"]["commands_missed"], 0, "{report}");

    // The same checkpoint on the same frames: the same commands, exactly
    // (batch 1, the same calls and the same machine as the services).
    let out = run_dir.join("replay-self");
    let r = replay(&[
        "replay",
        run_dir.to_str().unwrap(),
        "--checkpoint",
        EA,
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(r["steps"].as_u64().unwrap(), ds.total_steps() as u64);
    assert_eq!(largest(&r, "max"), 0.0, "self-replay of the run: {r}");
    assert!(out.join("replay.rrd").is_file());
}
