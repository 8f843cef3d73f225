use asor_tests::{asor, run, scratch};
use rerun::external::re_log_encoding::DecoderApp;
use rerun::log::{Chunk, LogMsg};
use std::collections::BTreeMap;
use std::time::Duration;

/// `record --rrd` writes a Rerun file that decodes, with the camera frames,
/// the seven command series and the task text of every episode.
#[test]
fn rrd_reads_back_with_frames_commands_and_task() {
    let dir = scratch("rrd");
    let out = dir.join("od");
    let rrd = dir.join("episodes.rrd");
    let o = run(
        asor(&[
            "sim",
            "record",
            "--tasks",
            "push the red bowl",
            "--episodes",
            "2",
            "--out",
            out.to_str().unwrap(),
            "--rrd",
            rrd.to_str().unwrap(),
        ]),
        Duration::from_secs(180),
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let ds = asor_data::Dataset::open(&out).unwrap();
    let frames: usize = ds.episodes().iter().map(|e| e.len()).sum();

    let reader = std::io::BufReader::new(std::fs::File::open(&rrd).unwrap());
    let mut rows: BTreeMap<String, usize> = BTreeMap::new();
    for msg in DecoderApp::decode_lazy(reader) {
        if let LogMsg::ArrowMsg(_, arrow) = msg.unwrap() {
            let chunk = Chunk::from_arrow_msg(&arrow).unwrap();
            if chunk.is_static() {
                continue;
            }
            *rows.entry(chunk.entity_path().to_string()).or_default() += chunk.num_rows();
        }
    }
    assert_eq!(rows.get("/camera/rgb"), Some(&frames), "{rows:?}");
    for ch in asor_cli::rrd::CHANNELS {
        assert_eq!(
            rows.get(&format!("/command/{ch}")),
            Some(&frames),
            "{ch}: {rows:?}"
        );
    }
    assert_eq!(rows.get("/task"), Some(&2), "{rows:?}");
}

/// The entity paths with at least one temporal row in a `.rrd` file
/// (each with a leading `/`).
pub fn entity_paths(rrd: &std::path::Path) -> Vec<String> {
    let reader = std::io::BufReader::new(
        std::fs::File::open(rrd).unwrap_or_else(|e| panic!("{}: {e}", rrd.display())),
    );
    let mut paths = std::collections::BTreeSet::new();
    for msg in DecoderApp::decode_lazy(reader) {
        if let LogMsg::ArrowMsg(_, arrow) = msg.unwrap() {
            let chunk = Chunk::from_arrow_msg(&arrow).unwrap();
            if !chunk.is_static() {
                paths.insert(chunk.entity_path().to_string());
            }
        }
    }
    paths.into_iter().collect()
}
