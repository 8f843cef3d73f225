//! Importer for the authors' public dataset layout (`seed-code.md` §5):
//!
//! ```text
//! SRC/<task code>/<demo id>.txt                 2 header lines (date, task
//!                                               description), the steps CSV header, rows
//! SRC/<task code>/<demo id>/camera-1/<timestamp>.jpg
//!      (or SRC/<task code>/<demo id>/robot/camera-1/<timestamp>.jpg)
//! SRC/<task code>_task_annotation.csv           optional: sentence,dem_id,dem_id,...
//! ```
//!
//! Rows are joined to images by timestamp; images are resized to a square
//! and written as a normal dataset of kind `imported`. Bad demos are
//! skipped and listed in the [`ImportReport`]; the import fails only if
//! nothing can be imported.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use asor_proto::task::{Action, TaskSpec};
use image::imageops::FilterType;

use crate::csv::{self, Step};
use crate::episode::EpisodeMeta;
use crate::error::{DataError, Result};
use crate::fsio;
use crate::manifest::{DatasetKind, ManifestHeader};
use crate::writer::DatasetWriter;

/// Options of [`import_authors`].
#[derive(Debug, Clone)]
pub struct ImportOptions {
    /// Camera directory to read (`camera-1`, the top-down view).
    pub camera: String,
    /// Resize filter (`Triangle` = bilinear, or `Lanczos3`).
    pub filter: FilterType,
    /// Command line recorded in the manifest.
    pub command_line: String,
    /// Import at most this many demos per task code (after sorting by id).
    pub max_demos_per_task: Option<usize>,
}

impl Default for ImportOptions {
    fn default() -> ImportOptions {
        ImportOptions {
            camera: "camera-1".into(),
            filter: FilterType::Triangle,
            command_line: String::new(),
            max_demos_per_task: None,
        }
    }
}

/// A demo that was not imported.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SkippedDemo {
    /// Task folder name (`5001`).
    pub task_code: String,
    /// Demo id (file stem of the command file, or the folder name).
    pub demo: String,
    /// Why.
    pub reason: String,
}

impl std::fmt::Display for SkippedDemo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}: {}", self.task_code, self.demo, self.reason)
    }
}

/// What [`import_authors`] did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ImportReport {
    /// Episodes written.
    pub episodes: usize,
    /// Frames written.
    pub frames: usize,
    /// Episodes per task, in order of first appearance.
    pub per_task: Vec<(TaskSpec, usize)>,
    /// Demos whose task came from the annotation CSV rather than the
    /// description line.
    pub tasks_from_annotation: usize,
    /// Rows of imported demos with no image of that timestamp (dropped).
    pub rows_without_image: usize,
    /// Images of imported demos with no row of that timestamp (ignored).
    pub images_without_row: usize,
    /// Rows whose timestamp repeats or goes back (dropped: a frame is named
    /// by its timestamp).
    pub out_of_order_rows: usize,
    /// Demos not imported, with the reason.
    pub skipped: Vec<SkippedDemo>,
    /// Problems that did not stop a demo (e.g. an unreadable annotation file).
    pub warnings: Vec<String>,
}

/// A demo ready to be written.
struct Planned {
    code: u32,
    demo: String,
    command_file: PathBuf,
    task: TaskSpec,
    date: String,
    description: String,
    rows: Vec<(Step, PathBuf)>,
}

/// Imports the authors' dataset under `src_root` into a new dataset in
/// `dst_dir` (missing or empty) with square frames of `image_size`.
///
/// `dst_dir` is not created when no demo passes the checks on the command
/// files and image folders; if every demo then fails while its images are
/// decoded, `dst_dir` is left as an empty dataset and the call errors.
pub fn import_authors(
    src_root: impl AsRef<Path>,
    dst_dir: impl AsRef<Path>,
    image_size: u32,
    opts: &ImportOptions,
) -> Result<ImportReport> {
    let src = src_root.as_ref();
    if image_size == 0 {
        return Err(DataError::Argument(
            "import: image size must be positive".into(),
        ));
    }
    let mut report = ImportReport::default();
    let planned = plan(src, opts, &mut report)?;
    if planned.is_empty() {
        return Err(nothing(src, &report));
    }

    let mut header = ManifestHeader::new(DatasetKind::Imported, image_size, image_size);
    for p in &planned {
        if !header.tasks.contains(&p.task) {
            header.tasks.push(p.task);
        }
    }
    header.simulator = "none: the authors' recordings on a real AL5D".into();
    header.clutter = "as recorded by the authors (uncluttered demonstrations)".into();
    header.command_line = opts.command_line.clone();
    let mut writer = DatasetWriter::create(dst_dir, header)?;

    for p in planned {
        match write_demo(&mut writer, &p, image_size, opts.filter) {
            Ok(frames) => {
                report.episodes += 1;
                report.frames += frames;
                match report.per_task.iter_mut().find(|(t, _)| *t == p.task) {
                    Some((_, n)) => *n += 1,
                    None => report.per_task.push((p.task, 1)),
                }
            }
            Err(e) => report.skipped.push(SkippedDemo {
                task_code: p.code.to_string(),
                demo: p.demo.clone(),
                reason: e.to_string(),
            }),
        }
    }
    if report.episodes == 0 {
        return Err(nothing(src, &report));
    }
    Ok(report)
}

fn nothing(src: &Path, report: &ImportReport) -> DataError {
    DataError::NothingToImport {
        path: src.to_owned(),
        skipped: report.skipped.iter().map(ToString::to_string).collect(),
    }
}

fn write_demo(
    writer: &mut DatasetWriter,
    p: &Planned,
    size: u32,
    filter: FilterType,
) -> Result<usize> {
    let mut meta = EpisodeMeta::new(p.task, 0);
    meta.extra = serde_json::json!({
        "source": "authors",
        "task_code": p.code,
        "demo_id": p.demo,
        "date": p.date,
        "description": p.description,
        "command_file": p.command_file.display().to_string(),
    });
    let mut ep = writer.begin_episode(meta)?;
    for (step, path) in &p.rows {
        let img = fsio::read_rgb(path)?;
        let img = if img.dimensions() == (size, size) {
            img
        } else {
            image::imageops::resize(&img, size, size, filter)
        };
        ep.push(&img, *step)?;
    }
    ep.finish()?;
    Ok(p.rows.len())
}

/// Numeric names first, in numeric order, then the rest by name.
fn sort_ids(ids: &mut [String]) {
    ids.sort_by_key(|s| (s.parse::<u64>().unwrap_or(u64::MAX), s.clone()));
}

fn plan(src: &Path, opts: &ImportOptions, report: &mut ImportReport) -> Result<Vec<Planned>> {
    let mut codes: Vec<String> = fsio::list_names(src)?
        .into_iter()
        .filter(|n| n.parse::<u32>().is_ok() && src.join(n).is_dir())
        .collect();
    sort_ids(&mut codes);
    let mut planned = Vec::new();
    for code_name in codes {
        let code_dir = src.join(&code_name);
        let mut demos: Vec<String> = Vec::new();
        let mut with_txt = HashSet::new();
        for name in fsio::list_names(&code_dir)? {
            if let Some(stem) = name.strip_suffix(".txt") {
                with_txt.insert(stem.to_owned());
                demos.push(stem.to_owned());
            }
        }
        for name in fsio::list_names(&code_dir)? {
            if code_dir.join(&name).is_dir() && !with_txt.contains(&name) {
                demos.push(name);
            }
        }
        sort_ids(&mut demos);
        let skip = |report: &mut ImportReport, demo: &str, reason: String| {
            report.skipped.push(SkippedDemo {
                task_code: code_name.clone(),
                demo: demo.to_owned(),
                reason,
            });
        };
        let code: u32 = code_name.parse().unwrap_or(0);
        if Action::from_code(code).is_none() {
            for d in &demos {
                skip(report, d, format!("unknown task code {code_name}"));
            }
            continue;
        }
        let annotation = read_annotation(src, &code_name, report);
        let mut taken = 0;
        for demo in demos {
            if opts.max_demos_per_task.is_some_and(|m| taken >= m) {
                break;
            }
            if !with_txt.contains(&demo) {
                skip(report, &demo, format!("no command file {demo}.txt"));
                continue;
            }
            match plan_demo(&code_dir, code, &demo, &annotation, opts) {
                Ok((p, counts)) => {
                    report.rows_without_image += counts.rows_without_image;
                    report.images_without_row += counts.images_without_row;
                    report.out_of_order_rows += counts.out_of_order_rows;
                    report.tasks_from_annotation += usize::from(counts.from_annotation);
                    planned.push(p);
                    taken += 1;
                }
                Err(reason) => skip(report, &demo, reason),
            }
        }
    }
    Ok(planned)
}

/// `demo id -> sentence` from `SRC/<code>_task_annotation.csv`, if present.
fn read_annotation(src: &Path, code: &str, report: &mut ImportReport) -> HashMap<String, String> {
    let path = src.join(format!("{code}_task_annotation.csv"));
    let mut map = HashMap::new();
    if !path.exists() {
        return map;
    }
    let text = match fsio::read_string(&path) {
        Ok(t) => t,
        Err(e) => {
            report.warnings.push(format!("annotation ignored: {e}"));
            return map;
        }
    };
    for line in text.lines() {
        let mut fields = line.split(',').map(str::trim);
        let Some(sentence) = fields.next().filter(|s| !s.is_empty()) else {
            continue;
        };
        for id in fields.filter(|f| !f.is_empty()) {
            map.entry(id.to_owned())
                .or_insert_with(|| sentence.to_owned());
        }
    }
    map
}

#[derive(Default)]
struct DemoCounts {
    rows_without_image: usize,
    images_without_row: usize,
    out_of_order_rows: usize,
    from_annotation: bool,
}

fn plan_demo(
    code_dir: &Path,
    code: u32,
    demo: &str,
    annotation: &HashMap<String, String>,
    opts: &ImportOptions,
) -> Result<(Planned, DemoCounts), String> {
    let txt = code_dir.join(format!("{demo}.txt"));
    let text = fsio::read_string(&txt).map_err(|e| e.to_string())?;
    let text = text.strip_prefix('\u{feff}').unwrap_or(&text);
    let lines: Vec<&str> = text.lines().collect();
    if lines.len() < 3 {
        return Err(format!(
            "{}: expected a date line, a description line and the CSV header, found {} line(s)",
            txt.display(),
            lines.len()
        ));
    }
    let date = lines[0].trim().to_owned();
    let description = lines[1].trim().to_owned();
    let mut counts = DemoCounts::default();
    let task = match description.parse::<TaskSpec>() {
        Ok(t) => t,
        Err(parse_err) => match annotation.get(demo).map(|s| (s, s.parse::<TaskSpec>())) {
            Some((_, Ok(t))) => {
                counts.from_annotation = true;
                t
            }
            Some((s, Err(e))) => {
                return Err(format!("unknown task: {parse_err}; annotation {s:?}: {e}"));
            }
            None => {
                return Err(format!(
                    "unknown task: {parse_err}, and no annotation for this demo"
                ));
            }
        },
    };
    if task.action.code() != code {
        return Err(format!(
            "task {:?} is action {}, but the demo is under {code}",
            task.to_string(),
            task.action.code()
        ));
    }
    let rows =
        csv::parse_steps_at(lines[2..].iter().copied(), 3, &txt).map_err(|e| e.to_string())?;

    let demo_dir = code_dir.join(demo);
    let camera = [
        demo_dir.join(&opts.camera),
        demo_dir.join("robot").join(&opts.camera),
    ]
    .into_iter()
    .find(|p| p.is_dir())
    .ok_or_else(|| format!("no image folder {}", demo_dir.join(&opts.camera).display()))?;
    let mut images: HashMap<u64, PathBuf> = HashMap::new();
    for name in fsio::list_names(&camera).map_err(|e| e.to_string())? {
        let stem = ["jpg", "jpeg", "png"]
            .iter()
            .find_map(|ext| name.strip_suffix(&format!(".{ext}")));
        if let Some(ts) = stem.and_then(|s| s.parse::<u64>().ok()) {
            images.insert(ts, camera.join(&name));
        }
    }
    let mut kept: Vec<(Step, PathBuf)> = Vec::new();
    let mut used = HashSet::new();
    for row in rows {
        if kept
            .last()
            .is_some_and(|(s, _)| row.timestamp <= s.timestamp)
        {
            counts.out_of_order_rows += 1;
            continue;
        }
        match images.get(&row.timestamp) {
            Some(p) => {
                used.insert(row.timestamp);
                kept.push((row, p.clone()));
            }
            None => counts.rows_without_image += 1,
        }
    }
    counts.images_without_row = images.len() - used.len();
    if kept.is_empty() {
        return Err(format!("no row has an image in {}", camera.display()));
    }
    Ok((
        Planned {
            code,
            demo: demo.to_owned(),
            command_file: txt,
            task,
            date,
            description,
            rows: kept,
        },
        counts,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::csv::STEPS_HEADER;
    use crate::reader::Dataset;
    use crate::testutil::TempDir;
    use asor_proto::task::{Colour, Shape};
    use image::{Rgb, RgbImage};

    /// Colour of the source frame for `(demo, timestamp)`.
    fn colour(demo: u64, ts: u64) -> [u8; 3] {
        [(demo * 40 % 256) as u8, (ts * 30 % 256) as u8, 128]
    }

    fn row(ts: u64, code: u32, k: u64) -> String {
        format!(
            "{ts},{code},7,{},0.{k}5,0.8,0.625,0.75,0.675,0",
            if k.is_multiple_of(2) { "1" } else { "0" }
        )
    }

    /// Writes a demo: the command file and jpg frames for `frames`.
    fn demo(root: &Path, code: u32, id: u64, description: &str, rows: &[u64], frames: &[u64]) {
        let dir = root.join(code.to_string());
        let cam = dir.join(id.to_string()).join("camera-1");
        std::fs::create_dir_all(&cam).unwrap();
        let mut txt = format!("2018-07-23 15:02:11\n{description}\n{STEPS_HEADER}\n");
        for (k, &ts) in rows.iter().enumerate() {
            txt.push_str(&row(ts, code, k as u64));
            txt.push('\n');
        }
        std::fs::write(dir.join(format!("{id}.txt")), txt).unwrap();
        for &ts in frames {
            RgbImage::from_pixel(32, 24, Rgb(colour(id, ts)))
                .save(cam.join(format!("{ts}.jpg")))
                .unwrap();
        }
    }

    fn authors_tree(root: &Path) {
        // 5001/11: sentence parses; row 104 has no image.
        demo(
            root,
            5001,
            11,
            "pick up the red bowl",
            &[101, 102, 103, 104],
            &[101, 102, 103],
        );
        // 5001/22: description unusable, task from the annotation CSV; one
        // image without row.
        demo(
            root,
            5001,
            22,
            "demo two",
            &[201, 202, 203],
            &[200, 201, 202, 203],
        );
        std::fs::write(
            root.join("5001_task_annotation.csv"),
            "pick-up black dumble,22,23\npick up the white plate,99\n",
        )
        .unwrap();
        // 5002/33: a push, images under robot/camera-1.
        demo(
            root,
            5002,
            33,
            "Push the blue box from left to right",
            &[301, 302, 303],
            &[],
        );
        let robot = root.join("5002/33/robot/camera-1");
        std::fs::create_dir_all(&robot).unwrap();
        for ts in [301, 302, 303] {
            RgbImage::from_pixel(32, 24, Rgb(colour(33, ts)))
                .save(robot.join(format!("{ts}.jpg")))
                .unwrap();
        }
        std::fs::remove_dir_all(root.join("5002/33/camera-1")).unwrap();
        // Broken: a bad CSV row.
        demo(
            root,
            5001,
            44,
            "pick up the blue ring",
            &[401, 402],
            &[401, 402],
        );
        let p = root.join("5001/44.txt");
        let t = std::fs::read_to_string(&p)
            .unwrap()
            .replace("402,5001,7", "402,5001,x");
        std::fs::write(&p, t).unwrap();
        // Broken: unknown task words, not annotated.
        demo(root, 5001, 55, "pick up the green bowl", &[501], &[501]);
        // Unknown task code.
        demo(
            root,
            5003,
            66,
            "move closer to the red bowl",
            &[601],
            &[601],
        );
    }

    #[test]
    fn imports_the_authors_layout() {
        let t = TempDir::new("import");
        let src = t.path().join("src");
        authors_tree(&src);
        let dst = t.path().join("dst");
        let opts = ImportOptions {
            command_line: "asor import".into(),
            ..ImportOptions::default()
        };
        let r = import_authors(&src, &dst, 16, &opts).unwrap();
        assert_eq!(r.episodes, 3, "{r:#?}");
        assert_eq!(r.frames, 3 + 3 + 3);
        assert_eq!(r.rows_without_image, 1);
        assert_eq!(r.images_without_row, 1);
        assert_eq!(r.out_of_order_rows, 0);
        assert_eq!(r.tasks_from_annotation, 1);
        let skipped: Vec<String> = r.skipped.iter().map(ToString::to_string).collect();
        assert_eq!(skipped.len(), 3, "{skipped:#?}");
        assert!(
            skipped[0].starts_with("5001/44:") && skipped[0].contains("44.txt:5"),
            "{}",
            skipped[0]
        );
        assert!(skipped[0].contains("user"), "{}", skipped[0]);
        assert!(
            skipped[1].starts_with("5001/55:") && skipped[1].contains("green"),
            "{}",
            skipped[1]
        );
        assert!(skipped[2].starts_with("5003/66:") && skipped[2].contains("unknown task code"));

        let ds = Dataset::open(&dst).unwrap();
        assert_eq!(ds.manifest().header.kind, DatasetKind::Imported);
        assert_eq!(ds.manifest().image_size(), (16, 16));
        assert_eq!(ds.manifest().counts.frames, 9);
        assert_eq!(ds.manifest().header.command_line, "asor import");
        let tasks: Vec<TaskSpec> = ds.episodes().iter().map(|e| e.meta().task).collect();
        assert_eq!(
            tasks,
            vec![
                TaskSpec::new(Action::PickUp, Shape::Bowl, Colour::Red),
                TaskSpec::new(Action::PickUp, Shape::Dumbbell, Colour::Black),
                TaskSpec::new(Action::Push, Shape::Box, Colour::Blue),
            ]
        );
        assert_eq!(ds.manifest().header.tasks, tasks);
        let e0 = &ds.episodes()[0];
        assert_eq!(e0.meta().extra["demo_id"], "11");
        assert_eq!(e0.meta().extra["description"], "pick up the red bowl");
        let stamps: Vec<u64> = e0.steps().iter().map(|s| s.timestamp).collect();
        assert_eq!(stamps, vec![101, 102, 103]);
        assert_eq!(e0.steps()[1].joints, [0.15, 0.8, 0.625, 0.75, 0.675, 0.0]);
        assert_eq!(e0.steps()[1].gripper, 0.0);
        assert_eq!(e0.steps()[0].user, 7);
        assert_eq!(ds.episodes()[2].steps()[0].task, 5002);
        for (e, id) in [(0usize, 11u64), (1, 22), (2, 33)] {
            let ep = &ds.episodes()[e];
            for i in 0..ep.len() {
                let img = ep.frame(i).unwrap();
                assert_eq!(img.dimensions(), (16, 16));
                let want = colour(id, ep.steps()[i].timestamp);
                let got = img.get_pixel(8, 8).0;
                for k in 0..3 {
                    assert!(
                        got[k].abs_diff(want[k]) <= 6,
                        "demo {id} frame {i}: {got:?} vs {want:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn fails_only_when_nothing_is_importable() {
        let t = TempDir::new("import-none");
        let src = t.path().join("src");
        demo(&src, 5001, 1, "pick up the green bowl", &[1], &[1]);
        demo(&src, 5002, 2, "push the red bowl", &[5], &[6]);
        let dst = t.path().join("dst");
        let err = import_authors(&src, &dst, 16, &ImportOptions::default()).unwrap_err();
        let msg = err.to_string();
        assert!(
            matches!(err, DataError::NothingToImport { ref skipped, .. } if skipped.len() == 2),
            "{msg}"
        );
        assert!(msg.contains("green"), "{msg}");
        assert!(!dst.exists(), "nothing importable: no dataset created");
        // A mismatch between folder and sentence is a bad demo too.
        demo(&src, 5001, 3, "push the red bowl", &[1], &[1]);
        let err = import_authors(&src, &dst, 16, &ImportOptions::default()).unwrap_err();
        assert!(err.to_string().contains("3 demo(s) skipped"), "{err}");
        // Now add a good one.
        demo(
            &src,
            5002,
            4,
            "push the red bowl from left to right",
            &[1, 1, 2],
            &[1, 2],
        );
        let r = import_authors(&src, &dst, 16, &ImportOptions::default()).unwrap();
        assert_eq!((r.episodes, r.frames, r.out_of_order_rows), (1, 2, 1));
        assert!(
            import_authors(&src, &dst, 16, &ImportOptions::default()).is_err(),
            "dst not empty"
        );
    }
}
