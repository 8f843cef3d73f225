use asor_tests::{asor, eventually, scratch};
use std::process::Stdio;
use std::time::Duration;

fn complete_episodes(dir: &std::path::Path) -> usize {
    std::fs::read_dir(dir.join("episodes"))
        .map(|d| d.count())
        .unwrap_or(0)
}

/// SIGKILL in the middle of a recording leaves every earlier episode
/// readable and no half episode behind, and the dataset can be continued.
#[test]
fn sigkill_mid_recording_loses_nothing_finished() {
    let dir = scratch("crash");
    let out = dir.join("od");
    let mut child = asor(&[
        "sim",
        "record",
        "--tasks",
        "pick up the white towel",
        "--episodes",
        "500",
        "--size",
        "64",
        "--out",
        out.to_str().unwrap(),
    ])
    .stdout(Stdio::null())
    .stderr(Stdio::null())
    .spawn()
    .unwrap();
    let started = eventually(Duration::from_secs(180), || complete_episodes(&out) >= 2);
    // Kill while the next episode is being written: wait until its partial
    // directory holds frames.
    eventually(Duration::from_secs(30), || {
        std::fs::read_dir(out.join(".partial"))
            .ok()
            .and_then(|mut d| d.next())
            .and_then(|e| e.ok())
            .and_then(|e| std::fs::read_dir(e.path().join("camera-1")).ok())
            .is_some_and(|d| d.count() > 3)
    });
    child.kill().unwrap(); // SIGKILL on Unix
    let _ = child.wait();
    assert!(started, "the recorder never finished two episodes");

    let n = complete_episodes(&out);
    let ds = asor_data::Dataset::open(&out).expect("dataset opens after SIGKILL");
    assert_eq!(
        ds.len(),
        n,
        "every directory under episodes/ is a complete episode"
    );
    assert!(n >= 2);
    for ep in ds.episodes() {
        ep.verify_frames()
            .expect("every frame of a finished episode decodes");
        assert_eq!(ep.len(), ep.meta().steps);
        ep.frame(ep.len() - 1).unwrap();
    }
    // The writer continues where it stopped and cleans the half episode.
    let w = asor_data::DatasetWriter::append(&out).unwrap();
    assert_eq!(w.next_id(), format!("{n:06}"));
    drop(w);
    assert!(
        std::fs::read_dir(out.join(".partial"))
            .map(|d| d.count() == 0)
            .unwrap_or(true)
    );
}
