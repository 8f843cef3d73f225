//! One recording of a run: every service's `.rrd` (same recording id) merged
//! into `{run_dir}/pipeline.rrd`, so the viewer opens one file.

use anyhow::{Context, Result};
use rerun::external::re_log_encoding::DecoderApp;
use rerun::log::LogMsg;
use std::path::{Path, PathBuf};

/// The merged file's name in a run directory.
pub const PIPELINE_RRD: &str = "pipeline.rrd";

/// The per-service recordings of a run directory, sorted by name.
pub fn service_rrds(run_dir: &Path) -> Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(run_dir)
        .with_context(|| format!("listing {}", run_dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            asor_runtime::viz::is_rrd(p)
                && p.is_file()
                && p.file_name().is_some_and(|n| n != PIPELINE_RRD)
        })
        .collect();
    v.sort();
    Ok(v)
}

/// Writes every message of `inputs` into a new recording at `out` under
/// `recording_id`. A file cut short (a service killed mid-write) contributes
/// what decodes. Returns the messages copied.
pub fn merge(inputs: &[PathBuf], out: &Path, recording_id: &str) -> Result<usize> {
    let rec = rerun::RecordingStreamBuilder::new(asor_runtime::viz::APP_ID)
        .recording_id(recording_id)
        .save(out)
        .with_context(|| format!("opening {}", out.display()))?;
    let own = rec.store_info().map(|i| i.store_id);
    let mut announced: std::collections::HashSet<rerun::StoreId> = own.into_iter().collect();
    let mut n = 0;
    for path in inputs {
        let reader = std::io::BufReader::new(
            std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?,
        );
        for msg in DecoderApp::decode_lazy(reader) {
            match msg {
                Ok(m @ (LogMsg::ArrowMsg(..) | LogMsg::BlueprintActivationCommand(..))) => {
                    rec.record_msg(m);
                    n += 1;
                }
                // The merged stream announces its own store; every other
                // store (the services' blueprints) is announced once.
                Ok(LogMsg::SetStoreInfo(info)) => {
                    if announced.insert(info.info.store_id.clone()) {
                        rec.record_msg(LogMsg::SetStoreInfo(info));
                        n += 1;
                    }
                }
                Err(e) => {
                    tracing::warn!(file = %path.display(), error = %e, "stopped reading a recording at a bad message");
                    break;
                }
            }
        }
    }
    rec.flush_blocking()
        .with_context(|| format!("writing {}", out.display()))?;
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rerun::log::Chunk;
    use std::collections::BTreeSet;

    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("asor-merge-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn write(path: &Path, entity: &str) {
        let rec = rerun::RecordingStreamBuilder::new("asor")
            .recording_id("run-1")
            .save(path)
            .unwrap();
        for f in 0..3 {
            rec.set_time_sequence("frame", f);
            rec.log(entity, &rerun::Scalars::single(f as f64)).unwrap();
        }
        rec.flush_blocking().unwrap();
    }

    fn entities(path: &Path) -> (BTreeSet<String>, BTreeSet<String>) {
        let reader = std::io::BufReader::new(std::fs::File::open(path).unwrap());
        let (mut paths, mut recordings) = (BTreeSet::new(), BTreeSet::new());
        for msg in DecoderApp::decode_lazy(reader) {
            match msg.unwrap() {
                LogMsg::ArrowMsg(store, arrow) => {
                    let chunk = Chunk::from_arrow_msg(&arrow).unwrap();
                    if !chunk.is_static() {
                        paths.insert(chunk.entity_path().to_string());
                    }
                    recordings.insert(store.recording_id().to_string());
                }
                LogMsg::SetStoreInfo(info) => {
                    recordings.insert(info.info.store_id.recording_id().to_string());
                }
                LogMsg::BlueprintActivationCommand(_) => {}
            }
        }
        (paths, recordings)
    }

    #[test]
    fn merged_recording_holds_every_services_entities() {
        let dir = scratch("ok");
        write(&dir.join("camera.rrd"), "camera/frame");
        write(&dir.join("motor.rrd"), "motor/command/gripper");
        std::fs::write(dir.join("notes.txt"), "x").unwrap();
        let inputs = service_rrds(&dir).unwrap();
        assert_eq!(inputs.len(), 2);
        let out = dir.join(PIPELINE_RRD);
        let n = merge(&inputs, &out, "run-1").unwrap();
        assert!(n >= 2, "{n}");
        let (paths, recordings) = entities(&out);
        assert!(paths.contains("/camera/frame"), "{paths:?}");
        assert!(paths.contains("/motor/command/gripper"), "{paths:?}");
        assert!(recordings.iter().all(|r| r == "run-1"), "{recordings:?}");
        // The merged file is not an input of the next merge.
        assert_eq!(service_rrds(&dir).unwrap().len(), 2);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
