use asor_tests::{asor, run, scratch};
use std::time::Duration;

const T: Duration = Duration::from_secs(120);

fn stderr(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn bad_arguments_fail_with_a_clear_message() {
    let dir = scratch("cli-bad");
    let out = dir.join("x");
    let o = run(
        asor(&[
            "sim",
            "record",
            "--size",
            "100",
            "--out",
            out.to_str().unwrap(),
        ]),
        T,
    );
    assert!(!o.status.success());
    assert!(stderr(&o).contains("multiple of 16"), "{}", stderr(&o));

    let o = run(
        asor(&[
            "sim",
            "record",
            "--tasks",
            "pick up the green bowl",
            "--out",
            out.to_str().unwrap(),
        ]),
        T,
    );
    assert!(!o.status.success());
    assert!(stderr(&o).contains("green"), "{}", stderr(&o));

    let o = run(
        asor(&[
            "sim",
            "record",
            "--clutter",
            "3-1",
            "--out",
            out.to_str().unwrap(),
        ]),
        T,
    );
    assert!(!o.status.success());
    assert!(stderr(&o).contains("clutter"), "{}", stderr(&o));
    assert!(
        !out.exists(),
        "a refused command must not create its output"
    );
}

#[test]
fn refuses_a_non_empty_output_and_keeps_its_contents() {
    let dir = scratch("cli-nonempty");
    std::fs::write(dir.join("keep.txt"), "precious").unwrap();
    let o = run(
        asor(&[
            "sim",
            "record",
            "--episodes",
            "1",
            "--out",
            dir.to_str().unwrap(),
        ]),
        T,
    );
    assert!(!o.status.success());
    assert!(stderr(&o).contains("not empty"), "{}", stderr(&o));
    assert_eq!(
        std::fs::read_to_string(dir.join("keep.txt")).unwrap(),
        "precious"
    );
}

#[test]
fn records_every_set_and_reads_them_back() {
    let dir = scratch("cli-sets");
    let demos = dir.join("od");
    let o = run(
        asor(&[
            "sim",
            "record",
            "--tasks",
            "push the blue box, pick up the black dumbbell",
            "--episodes",
            "1",
            "--clutter",
            "2-3",
            "--size",
            "64",
            "--out",
            demos.to_str().unwrap(),
        ]),
        T,
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let ds = asor_data::Dataset::open(&demos).unwrap();
    assert_eq!(ds.len(), 2);
    for ep in ds.episodes() {
        assert_eq!(ep.meta().success, Some(true));
        assert!((3..=4).contains(&ep.meta().objects.len()));
        assert!(ep.len() > 20);
        let f = ep.frame(ep.len() - 1).unwrap();
        assert_eq!(f.dimensions(), (64, 64));
        // The steps follow the authors' layout: 0.1 s stamps, pulses / 2000.
        let s = &ep.steps()[1];
        assert_eq!(s.timestamp, 1);
        assert!(s.joints.iter().take(5).all(|j| (0.3..=1.2).contains(j)));
        assert_eq!(s.joints[5], 0.0);
    }
    assert_eq!(ds.manifest().header.kind, asor_data::DatasetKind::Demos);

    let empty = dir.join("oe");
    let o = run(
        asor(&[
            "sim",
            "record",
            "--set",
            "empty",
            "--frames",
            "5",
            "--out",
            empty.to_str().unwrap(),
        ]),
        T,
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(asor_data::StillSet::open(&empty).unwrap().len(), 5);

    let orc = dir.join("orc");
    let o = run(
        asor(&[
            "sim",
            "record",
            "--set",
            "real-clutter",
            "--frames",
            "4",
            "--out",
            orc.to_str().unwrap(),
        ]),
        T,
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let set = asor_data::StillSet::open(&orc).unwrap();
    for l in set.labels() {
        let t = l.task.expect("O_RC frames name their target");
        assert!(
            l.objects
                .iter()
                .any(|o| o.shape == t.shape && o.colour == t.colour)
        );
        assert!(l.objects.len() >= 3);
    }

    let cut = dir.join("cutouts");
    let o = run(
        asor(&[
            "sim",
            "record",
            "--set",
            "cutouts",
            "--out",
            cut.to_str().unwrap(),
        ]),
        T,
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let lib = asor_data::CutoutLibrary::open(&cut).unwrap();
    assert_eq!(lib.cutouts().len(), 8 * 16);
    let c = lib
        .get(asor_proto::Shape::Bowl, asor_proto::Colour::Red, 6)
        .unwrap();
    // Hard alpha: only fully transparent or fully opaque pixels.
    assert!(c.rgba.pixels().all(|p| p[3] == 0 || p[3] == 255));
}

#[test]
fn export_lerobot_writes_the_recorded_episodes_and_refuses_bad_input() {
    let dir = scratch("cli-export");
    let demos = dir.join("od");
    let o = run(
        asor(&[
            "sim",
            "record",
            "--tasks",
            "pick up the red bowl",
            "--episodes",
            "1",
            "--size",
            "32",
            "--out",
            demos.to_str().unwrap(),
        ]),
        T,
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let frames = asor_data::Dataset::open(&demos).unwrap().total_steps();

    let out = dir.join("lerobot");
    let export = |data: &std::path::Path, format: &str| {
        run(
            asor(&[
                "sim",
                "export",
                "--format",
                format,
                data.to_str().unwrap(),
                out.to_str().unwrap(),
            ]),
            T,
        )
    };
    let o = export(&dir.join("missing"), "lerobot");
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("no such dataset directory"),
        "{}",
        stderr(&o)
    );
    let o = export(&demos, "rlds");
    assert!(!o.status.success());
    assert!(stderr(&o).contains("lerobot"), "{}", stderr(&o));
    assert!(!out.exists(), "a refused export must not create its output");

    let o = export(&demos, "lerobot");
    assert!(o.status.success(), "{}", stderr(&o));
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("meta/info.json")).unwrap())
            .unwrap();
    assert_eq!(info["codebase_version"], "v3.0");
    assert_eq!(info["total_episodes"], 1);
    assert_eq!(info["total_frames"], frames);
    assert_eq!(
        info["features"]["observation.images.camera"]["shape"],
        serde_json::json!([32, 32, 3])
    );
    assert!(out.join("data/chunk-000/file-000.parquet").is_file());

    let o = export(&demos, "lerobot");
    assert!(!o.status.success());
    assert!(stderr(&o).contains("not empty"), "{}", stderr(&o));
}
