//! Export of an episodic dataset in the LeRobot dataset format, codebase
//! version [`CODEBASE_VERSION`] (`lerobot` 0.4), so that LeRobot's
//! `LeRobotDataset(repo_id, root=OUT)` loads it offline.
//!
//! ```text
//! OUT/data/chunk-000/file-000.parquet            frames: image, state, action, indices
//! OUT/meta/info.json                             format, fps, features, totals (written last)
//! OUT/meta/stats.json                            per-feature statistics over all frames
//! OUT/meta/tasks.parquet                         task sentence -> task_index (pandas index)
//! OUT/meta/episodes/chunk-000/file-000.parquet   per-episode lengths, file indices, statistics
//! ```
//!
//! One row per step. The frame is stored as a Hugging Face `datasets` image
//! (`struct<bytes: binary, path: string>`, the PNG bytes embedded, `path`
//! null) in the feature [`IMAGE_KEY`], so no video encoder is needed. A data
//! file holds whole episodes, one row group each; a new file is started when
//! the next episode would take it past [`LeRobotOptions::data_file_bytes`]
//! (LeRobot's `data_files_size_in_mb`, 100 MB by default).
//!
//! What the columns hold:
//!
//! * `action`: the step's command row, [`Step::targets`] (`gripper,
//!   joint1..joint6`, pulse widths in µs / 2000 and the gripper's open flag).
//! * `observation.state`: the recordings have no proprioception besides the
//!   commands (the servos report nothing back), so the state at frame `i` is
//!   the command sent at frame `i - 1`, the last target the arm was given
//!   when the frame was taken; frame 0 has no earlier command and repeats
//!   its own.
//! * `timestamp`: seconds since the episode's first row (the rows'
//!   timestamps are in units of 0.1 s), so gaps in an imported episode stay
//!   gaps; for recorded data it is `frame_index / fps`.
//! * `task_index`: the episode's task sentence (`EpisodeMeta::sentence`,
//!   e.g. "pick up the red bowl") in order of first appearance.
//!
//! Statistics (`min`, `max`, `mean`, `std`, `count`, quantiles `q01`, `q10`,
//! `q50`, `q90`, `q99`) are exact, computed over every frame (LeRobot
//! samples frames and approximates quantiles with histograms); image
//! statistics are per channel on pixel values scaled to `[0, 1]`.
//!
//! `meta/info.json` is written last: an export cut short leaves no
//! `info.json`, which LeRobot refuses to load.

use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{
    ArrayRef, BinaryArray, FixedSizeListArray, Float32Array, Float64Builder, Int64Array,
    Int64Builder, ListBuilder, RecordBatch, StringArray, StringBuilder, StructArray,
};
use arrow::datatypes::{DataType, Field, Fields, Schema, SchemaRef};
use image::codecs::png::PngEncoder;
use image::{ColorType, ExtendedColorType, ImageEncoder, ImageFormat};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::metadata::KeyValue;
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::schema::types::ColumnPath;
use serde::Serialize;
use serde::ser::SerializeMap;
use serde_json::{Value, json};

use crate::csv::Step;
use crate::error::{DataError, Result};
use crate::fsio;
use crate::reader::{Dataset, Episode};

/// The LeRobot dataset format version written.
pub const CODEBASE_VERSION: &str = "v3.0";
/// The default `robot_type`: the Lynxmotion AL5D arm.
pub const ROBOT_TYPE: &str = "al5d";
/// The camera frame's feature.
pub const IMAGE_KEY: &str = "observation.images.camera";
/// The state feature (the previous command, see the module docs).
pub const STATE_KEY: &str = "observation.state";
/// The action feature (the step's command).
pub const ACTION_KEY: &str = "action";
/// Names of the 7 values of `observation.state` and `action`.
pub const MOTOR_NAMES: [&str; 7] = [
    "gripper", "joint1", "joint2", "joint3", "joint4", "joint5", "joint6",
];
/// Files per chunk directory (LeRobot's `chunks_size`).
pub const CHUNKS_SIZE: u64 = 1000;
/// Default size limit of one data file in MB (LeRobot's default).
pub const DATA_FILE_MB: u64 = 100;
/// LeRobot's default size limit of a video file in MB (recorded in
/// `info.json`; no videos are written).
pub const VIDEO_FILE_MB: u64 = 200;
/// The quantiles LeRobot keeps, with their stat names.
pub const QUANTILES: [(f64, &str); 5] = [
    (0.01, "q01"),
    (0.10, "q10"),
    (0.50, "q50"),
    (0.90, "q90"),
    (0.99, "q99"),
];

/// Units of [`Step::timestamp`] in seconds.
const TIMESTAMP_UNIT_S: f64 = 0.1;
/// Relative mismatch allowed between an episode's step period and `1 / fps`.
const FPS_TOLERANCE: f64 = 1e-3;

/// Path of a data file relative to the export root.
fn data_path(chunk: u64, file: u64) -> String {
    format!("data/chunk-{chunk:03}/file-{file:03}.parquet")
}

/// Relative path of the (single) episodes metadata file.
const EPISODES_PATH: &str = "meta/episodes/chunk-000/file-000.parquet";
/// Relative path of the tasks table.
const TASKS_PATH: &str = "meta/tasks.parquet";
/// Relative path of the statistics.
const STATS_PATH: &str = "meta/stats.json";
/// Relative path of the dataset info, written last.
const INFO_PATH: &str = "meta/info.json";

/// How to export.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LeRobotOptions {
    /// `robot_type` in `info.json`.
    pub robot_type: String,
    /// Export only the first this many episodes (in id order).
    pub max_episodes: Option<usize>,
    /// Start a new data file when the next episode would take the current
    /// one past this many bytes (a file holds at least one episode).
    pub data_file_bytes: u64,
}

impl Default for LeRobotOptions {
    fn default() -> LeRobotOptions {
        LeRobotOptions {
            robot_type: ROBOT_TYPE.to_owned(),
            max_episodes: None,
            data_file_bytes: DATA_FILE_MB * 1024 * 1024,
        }
    }
}

/// What [`export_lerobot`] wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LeRobotReport {
    /// Episodes written.
    pub episodes: usize,
    /// Frames (rows) written.
    pub frames: usize,
    /// Task sentences, by `task_index`.
    pub tasks: Vec<String>,
    /// Frames per second.
    pub fps: u32,
    /// Data files written (`data/chunk-*/file-*.parquet`).
    pub data_files: usize,
}

/// Exports the episodic dataset in `src` to a new LeRobot dataset in `out`
/// (missing or empty). The source is validated as [`Dataset::open`] does,
/// and every frame is decoded and checked against the declared size.
pub fn export_lerobot(src: &Path, out: &Path, opts: &LeRobotOptions) -> Result<LeRobotReport> {
    if !src.is_dir() {
        return Err(DataError::invalid(src, "no such dataset directory"));
    }
    if opts.max_episodes == Some(0) {
        return Err(DataError::Argument(
            "export at least one episode (the episode limit is 0)".into(),
        ));
    }
    let ds = Dataset::open(src)?;
    let n = opts.max_episodes.map_or(ds.len(), |m| m.min(ds.len()));
    let episodes = &ds.episodes()[..n];
    if episodes.is_empty() {
        return Err(DataError::invalid(
            src,
            "the dataset has no episodes: nothing to export",
        ));
    }
    let fps = common_fps(episodes)?;
    let (width, height) = ds.manifest().image_size();

    let mut tasks: Vec<String> = Vec::new();
    let mut task_of: HashMap<String, i64> = HashMap::new();
    for ep in episodes {
        let s = &ep.meta().sentence;
        if !task_of.contains_key(s) {
            task_of.insert(s.clone(), tasks.len() as i64);
            tasks.push(s.clone());
        }
    }

    fsio::create_empty_dir(out)?;
    let mut data = DataFiles::new(out, opts.data_file_bytes);
    let mut global = Accumulators::default();
    let mut rows: Vec<EpisodeRow> = Vec::with_capacity(episodes.len());
    let mut index = 0i64;
    for (e, ep) in episodes.iter().enumerate() {
        let task_index = task_of[&ep.meta().sentence];
        let frames = EpisodeFrames::read(ep, (width, height), e as i64, index, task_index)?;
        let (chunk, file) = data.write(&frames)?;
        let stats = frames.accumulators();
        global.extend(&stats);
        rows.push(EpisodeRow {
            episode_index: e as i64,
            task: ep.meta().sentence.clone(),
            length: frames.len() as i64,
            chunk,
            file,
            from: index,
            to: index + frames.len() as i64,
            stats: stats.finish(),
        });
        index += frames.len() as i64;
    }
    let data_files = data.close()?;

    write_episodes(&out.join(EPISODES_PATH), &rows)?;
    write_tasks(&out.join(TASKS_PATH), &tasks)?;
    write_json(&out.join(STATS_PATH), &stats_json(&global.finish()))?;
    let info = Info {
        codebase_version: CODEBASE_VERSION,
        robot_type: &opts.robot_type,
        total_episodes: rows.len(),
        total_frames: index as usize,
        total_tasks: tasks.len(),
        chunks_size: CHUNKS_SIZE,
        data_files_size_in_mb: opts.data_file_bytes.div_ceil(1024 * 1024),
        video_files_size_in_mb: VIDEO_FILE_MB,
        fps,
        splits: Ordered(vec![("train", format!("0:{}", rows.len()))]),
        data_path: "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        video_path: None,
        features: Ordered(features(width, height)),
    };
    write_json(&out.join(INFO_PATH), &info)?;
    Ok(LeRobotReport {
        episodes: rows.len(),
        frames: index as usize,
        tasks,
        fps,
        data_files,
    })
}

/// The frame rate shared by all episodes, from their step periods.
fn common_fps(episodes: &[Episode]) -> Result<u32> {
    let mut fps = None;
    for ep in episodes {
        let period = ep.meta().step_period_s;
        let rate = 1.0 / period;
        let rounded = rate.round();
        if !period.is_finite()
            || period <= 0.0
            || rounded < 1.0
            || (rate - rounded).abs() > FPS_TOLERANCE * rate
        {
            return Err(DataError::invalid(
                ep.dir(),
                format!(
                    "step period {period} s is not a whole number of frames per second \
                     (LeRobot needs an integer fps)"
                ),
            ));
        }
        let rounded = rounded as u32;
        match fps {
            None => fps = Some(rounded),
            Some(f) if f != rounded => {
                return Err(DataError::invalid(
                    ep.dir(),
                    format!("{rounded} frames per second, earlier episodes have {f}"),
                ));
            }
            Some(_) => {}
        }
    }
    fps.ok_or_else(|| DataError::Argument("no episodes to take the frame rate from".into()))
}

/// One feature of `info.json`.
#[derive(Debug, Serialize)]
struct Feature {
    dtype: &'static str,
    shape: Vec<u32>,
    names: Option<Vec<&'static str>>,
}

/// The features in column order.
fn features(width: u32, height: u32) -> Vec<(&'static str, Feature)> {
    let scalar = |dtype| Feature {
        dtype,
        shape: vec![1],
        names: None,
    };
    let motors = || Feature {
        dtype: "float32",
        shape: vec![7],
        names: Some(MOTOR_NAMES.to_vec()),
    };
    vec![
        (
            IMAGE_KEY,
            Feature {
                dtype: "image",
                shape: vec![height, width, 3],
                names: Some(vec!["height", "width", "channels"]),
            },
        ),
        (STATE_KEY, motors()),
        (ACTION_KEY, motors()),
        ("timestamp", scalar("float32")),
        ("frame_index", scalar("int64")),
        ("episode_index", scalar("int64")),
        ("index", scalar("int64")),
        ("task_index", scalar("int64")),
    ]
}

/// `meta/info.json`.
#[derive(Debug, Serialize)]
struct Info<'a> {
    codebase_version: &'static str,
    robot_type: &'a str,
    total_episodes: usize,
    total_frames: usize,
    total_tasks: usize,
    chunks_size: u64,
    data_files_size_in_mb: u64,
    video_files_size_in_mb: u64,
    fps: u32,
    splits: Ordered<String>,
    data_path: &'static str,
    video_path: Option<&'static str>,
    features: Ordered<Feature>,
}

/// A JSON object that keeps its keys in this order.
#[derive(Debug)]
struct Ordered<V>(Vec<(&'static str, V)>);

impl<V: Serialize> Serialize for Ordered<V> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        let mut map = s.serialize_map(Some(self.0.len()))?;
        for (k, v) in &self.0 {
            map.serialize_entry(k, v)?;
        }
        map.end()
    }
}

/// Writes `value` as JSON (indented by 4, as LeRobot writes it).
fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let mut bytes = Vec::new();
    let fmt = serde_json::ser::PrettyFormatter::with_indent(b"    ");
    let mut ser = serde_json::Serializer::with_formatter(&mut bytes, fmt);
    value.serialize(&mut ser).map_err(|error| DataError::Json {
        path: path.to_owned(),
        error,
    })?;
    bytes.push(b'\n');
    create_parent(path)?;
    fsio::write_synced(path, &bytes)
}

fn create_parent(path: &Path) -> Result<()> {
    match path.parent() {
        Some(p) => fsio::create_dir_all(p),
        None => Ok(()),
    }
}

fn parquet_error(path: &Path, error: impl Into<parquet::errors::ParquetError>) -> DataError {
    DataError::Parquet {
        path: path.to_owned(),
        error: error.into(),
    }
}

/// The rows of one episode, ready to write.
struct EpisodeFrames {
    /// PNG bytes of each frame (RGB, 8 bits per channel).
    png: Vec<Vec<u8>>,
    /// Per-channel pixel histograms over the episode.
    histogram: [[u64; 256]; 3],
    state: Vec<[f32; 7]>,
    action: Vec<[f32; 7]>,
    timestamp: Vec<f32>,
    episode_index: i64,
    first_index: i64,
    task_index: i64,
}

impl EpisodeFrames {
    fn read(
        ep: &Episode,
        size: (u32, u32),
        episode_index: i64,
        first_index: i64,
        task_index: i64,
    ) -> Result<EpisodeFrames> {
        let steps = ep.steps();
        let mut png = Vec::with_capacity(steps.len());
        let mut histogram = [[0u64; 256]; 3];
        for i in 0..steps.len() {
            let path = ep
                .frame_path(i)
                .ok_or_else(|| DataError::Argument(format!("frame {i} out of range")))?;
            let (bytes, rgb) = read_png_rgb(&path, size).map_err(|e| e.in_episode(ep.dir()))?;
            for px in rgb.pixels() {
                for (h, &v) in histogram.iter_mut().zip(&px.0) {
                    h[usize::from(v)] += 1;
                }
            }
            png.push(bytes);
        }
        let action: Vec<[f32; 7]> = steps.iter().map(Step::targets).collect();
        let state = (0..action.len())
            .map(|i| action[i.saturating_sub(1)])
            .collect();
        let t0 = steps.first().map_or(0, |s| s.timestamp);
        let timestamp = steps
            .iter()
            .map(|s| ((s.timestamp - t0) as f64 * TIMESTAMP_UNIT_S) as f32)
            .collect();
        Ok(EpisodeFrames {
            png,
            histogram,
            state,
            action,
            timestamp,
            episode_index,
            first_index,
            task_index,
        })
    }

    fn len(&self) -> usize {
        self.action.len()
    }

    /// Bytes this episode is expected to add to a data file.
    fn estimated_bytes(&self) -> u64 {
        // Images dominate; the rest is about 80 bytes a row before compression.
        self.png.iter().map(|p| p.len() as u64 + 80).sum()
    }

    fn record_batch(&self) -> Result<RecordBatch, arrow::error::ArrowError> {
        let n = self.len();
        let image = StructArray::try_new(
            image_fields(),
            vec![
                Arc::new(BinaryArray::from_iter_values(self.png.iter())) as ArrayRef,
                Arc::new(StringArray::new_null(n)),
            ],
            None,
        )?;
        let motors = |rows: &[[f32; 7]]| -> Result<ArrayRef, arrow::error::ArrowError> {
            let values = Float32Array::from_iter_values(rows.iter().flatten().copied());
            Ok(Arc::new(FixedSizeListArray::try_new(
                motor_item(),
                7,
                Arc::new(values),
                None,
            )?))
        };
        let ints = |f: &dyn Fn(i64) -> i64| -> ArrayRef {
            Arc::new(Int64Array::from_iter_values((0..n as i64).map(f)))
        };
        RecordBatch::try_new(
            data_schema(),
            vec![
                Arc::new(image),
                motors(&self.state)?,
                motors(&self.action)?,
                Arc::new(Float32Array::from(self.timestamp.clone())),
                ints(&|i| i),
                ints(&|_| self.episode_index),
                ints(&|i| self.first_index + i),
                ints(&|_| self.task_index),
            ],
        )
    }

    /// The values each feature's statistics are computed from.
    fn accumulators(&self) -> Accumulators {
        let n = self.len() as i64;
        let motors = |rows: &[[f32; 7]]| -> Vec<Vec<f64>> {
            (0..7)
                .map(|k| rows.iter().map(|r| f64::from(r[k])).collect())
                .collect()
        };
        let ints = |f: &dyn Fn(i64) -> i64| vec![(0..n).map(|i| f(i) as f64).collect()];
        Accumulators {
            frames: self.len() as u64,
            histogram: self.histogram,
            vectors: vec![
                motors(&self.state),
                motors(&self.action),
                vec![self.timestamp.iter().map(|&t| f64::from(t)).collect()],
                ints(&|i| i),
                ints(&|_| self.episode_index),
                ints(&|i| self.first_index + i),
                ints(&|_| self.task_index),
            ],
        }
    }
}

/// Reads a frame's PNG, checks its size, and returns PNG bytes of it in
/// RGB8 (the file's own bytes when it already is) with the decoded image.
fn read_png_rgb(path: &Path, size: (u32, u32)) -> Result<(Vec<u8>, image::RgbImage)> {
    let bytes = std::fs::read(path).map_err(|e| DataError::io("read", path, e))?;
    let img = image::load_from_memory_with_format(&bytes, ImageFormat::Png).map_err(|error| {
        DataError::Image {
            path: path.to_owned(),
            error,
        }
    })?;
    fsio::check_size(path, size, (img.width(), img.height()))?;
    if img.color() == ColorType::Rgb8 {
        let rgb = img.into_rgb8();
        return Ok((bytes, rgb));
    }
    let rgb = img.to_rgb8();
    let mut out = Vec::new();
    PngEncoder::new(&mut out)
        .write_image(
            rgb.as_raw(),
            rgb.width(),
            rgb.height(),
            ExtendedColorType::Rgb8,
        )
        .map_err(|error| DataError::Image {
            path: path.to_owned(),
            error,
        })?;
    Ok((out, rgb))
}

fn image_fields() -> Fields {
    Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ])
}

fn motor_item() -> Arc<Field> {
    Arc::new(Field::new("item", DataType::Float32, true))
}

/// Arrow schema of the data files, in the order of [`features`].
fn data_schema() -> SchemaRef {
    let motors = DataType::FixedSizeList(motor_item(), 7);
    Arc::new(Schema::new(vec![
        Field::new(IMAGE_KEY, DataType::Struct(image_fields()), true),
        Field::new(STATE_KEY, motors.clone(), true),
        Field::new(ACTION_KEY, motors, true),
        Field::new("timestamp", DataType::Float32, true),
        Field::new("frame_index", DataType::Int64, true),
        Field::new("episode_index", DataType::Int64, true),
        Field::new("index", DataType::Int64, true),
        Field::new("task_index", DataType::Int64, true),
    ]))
}

/// The `huggingface` schema metadata of the data files: the `datasets`
/// feature types, so that a plain `datasets.load_dataset("parquet", ...)`
/// also decodes the images.
fn hf_features_json() -> String {
    let value = |dtype: &str| json!({ "dtype": dtype, "_type": "Value" });
    let motors = json!({ "feature": value("float32"), "length": 7, "_type": "List" });
    let features = Ordered(vec![
        (IMAGE_KEY, json!({ "_type": "Image" })),
        (STATE_KEY, motors.clone()),
        (ACTION_KEY, motors),
        ("timestamp", value("float32")),
        ("frame_index", value("int64")),
        ("episode_index", value("int64")),
        ("index", value("int64")),
        ("task_index", value("int64")),
    ]);
    let info = Ordered(vec![("info", Ordered(vec![("features", features)]))]);
    // Serialising an in-memory JSON tree cannot fail.
    serde_json::to_string(&info).unwrap_or_default()
}

fn writer_properties(metadata: Vec<KeyValue>) -> WriterProperties {
    let bytes = ColumnPath::from(vec![IMAGE_KEY.to_owned(), "bytes".to_owned()]);
    WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .set_created_by(format!("asor-data {}", env!("CARGO_PKG_VERSION")))
        .set_key_value_metadata((!metadata.is_empty()).then_some(metadata))
        // Dictionaries and min/max statistics of PNG bytes are dead weight.
        .set_column_dictionary_enabled(bytes.clone(), false)
        .set_column_statistics_enabled(bytes, EnabledStatistics::None)
        .build()
}

/// The data files being written: whole episodes, one row group each.
struct DataFiles {
    root: PathBuf,
    /// The data schema with its `huggingface` metadata.
    schema: SchemaRef,
    metadata: Vec<KeyValue>,
    limit: u64,
    current: Option<(ArrowWriter<File>, PathBuf)>,
    chunk: u64,
    file: u64,
    written: usize,
}

impl DataFiles {
    fn new(root: &Path, limit: u64) -> DataFiles {
        let metadata = vec![KeyValue::new("huggingface".to_owned(), hf_features_json())];
        DataFiles {
            root: root.to_owned(),
            schema: with_metadata(&data_schema(), &metadata),
            metadata,
            limit,
            current: None,
            chunk: 0,
            file: 0,
            written: 0,
        }
    }

    /// Appends an episode; returns the `(chunk, file)` it went to.
    fn write(&mut self, frames: &EpisodeFrames) -> Result<(u64, u64)> {
        let full = self
            .current
            .as_ref()
            .is_some_and(|(w, _)| w.bytes_written() as u64 + frames.estimated_bytes() > self.limit);
        if full {
            self.finish_current()?;
            if self.file + 1 == CHUNKS_SIZE {
                self.chunk += 1;
                self.file = 0;
            } else {
                self.file += 1;
            }
        }
        if self.current.is_none() {
            let path = self.root.join(data_path(self.chunk, self.file));
            create_parent(&path)?;
            let f = File::create(&path).map_err(|e| DataError::io("create", &path, e))?;
            let props = writer_properties(self.metadata.clone());
            let w = ArrowWriter::try_new(f, self.schema.clone(), Some(props))
                .map_err(|e| parquet_error(&path, e))?;
            self.current = Some((w, path));
        }
        if let Some((w, path)) = &mut self.current {
            let batch = frames
                .record_batch()
                .and_then(|b| b.with_schema(self.schema.clone()))
                .map_err(|e| parquet_error(path, e))?;
            w.write(&batch).map_err(|e| parquet_error(path, e))?;
            w.flush().map_err(|e| parquet_error(path, e))?;
        }
        Ok((self.chunk, self.file))
    }

    fn finish_current(&mut self) -> Result<()> {
        if let Some((w, path)) = self.current.take() {
            let f = w.into_inner().map_err(|e| parquet_error(&path, e))?;
            f.sync_all().map_err(|e| DataError::io("fsync", &path, e))?;
            self.written += 1;
        }
        Ok(())
    }

    /// Closes the last file; returns how many files were written.
    fn close(mut self) -> Result<usize> {
        self.finish_current()?;
        Ok(self.written)
    }
}

/// Values of every feature over some frames, in the order of [`features`]:
/// pixel histograms for the image, columns of values for the others.
#[derive(Debug, Clone)]
struct Accumulators {
    frames: u64,
    histogram: [[u64; 256]; 3],
    /// Per non-image feature, per dimension, the values.
    vectors: Vec<Vec<Vec<f64>>>,
}

impl Default for Accumulators {
    fn default() -> Accumulators {
        Accumulators {
            frames: 0,
            histogram: [[0; 256]; 3],
            vectors: Vec::new(),
        }
    }
}

impl Accumulators {
    fn extend(&mut self, other: &Accumulators) {
        self.frames += other.frames;
        for (mine, theirs) in self.histogram.iter_mut().zip(&other.histogram) {
            for (a, b) in mine.iter_mut().zip(theirs) {
                *a += b;
            }
        }
        if self.vectors.is_empty() {
            self.vectors = other.vectors.clone();
        } else {
            for (mine, theirs) in self.vectors.iter_mut().zip(&other.vectors) {
                for (a, b) in mine.iter_mut().zip(theirs) {
                    a.extend_from_slice(b);
                }
            }
        }
    }

    /// Statistics of every feature, in the order of [`features`].
    fn finish(&self) -> Vec<Stats> {
        let mut out = vec![Stats::of_histograms(&self.histogram, self.frames)];
        out.extend(
            self.vectors
                .iter()
                .map(|dims| Stats::of_values(dims, self.frames)),
        );
        out
    }
}

/// One feature's statistics; each vector has one value per dimension
/// (per channel for the image).
#[derive(Debug, Clone, PartialEq)]
struct Stats {
    image: bool,
    min: Vec<f64>,
    max: Vec<f64>,
    mean: Vec<f64>,
    std: Vec<f64>,
    count: u64,
    /// In the order of [`QUANTILES`].
    quantiles: Vec<Vec<f64>>,
}

impl Stats {
    fn of_values(dims: &[Vec<f64>], count: u64) -> Stats {
        let mut s = Stats {
            image: false,
            min: Vec::new(),
            max: Vec::new(),
            mean: Vec::new(),
            std: Vec::new(),
            count,
            quantiles: vec![Vec::new(); QUANTILES.len()],
        };
        for values in dims {
            let mut sorted = values.clone();
            sorted.sort_by(f64::total_cmp);
            let n = sorted.len().max(1) as f64;
            let mean = sorted.iter().sum::<f64>() / n;
            let var = sorted.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
            s.min.push(sorted.first().copied().unwrap_or(0.0));
            s.max.push(sorted.last().copied().unwrap_or(0.0));
            s.mean.push(mean);
            s.std.push(var.sqrt());
            for (k, (q, _)) in QUANTILES.iter().enumerate() {
                s.quantiles[k].push(quantile(sorted.len(), *q, |i| sorted[i]));
            }
        }
        s
    }

    fn of_histograms(hist: &[[u64; 256]; 3], frames: u64) -> Stats {
        let mut s = Stats {
            image: true,
            min: Vec::new(),
            max: Vec::new(),
            mean: Vec::new(),
            std: Vec::new(),
            count: frames,
            quantiles: vec![Vec::new(); QUANTILES.len()],
        };
        for h in hist {
            let n: u64 = h.iter().sum();
            let nf = n.max(1) as f64;
            let scaled = |v: usize| v as f64 / 255.0;
            let mean = h
                .iter()
                .enumerate()
                .map(|(v, &c)| c as f64 * scaled(v))
                .sum::<f64>()
                / nf;
            let var = h
                .iter()
                .enumerate()
                .map(|(v, &c)| c as f64 * (scaled(v) - mean).powi(2))
                .sum::<f64>()
                / nf;
            let lo = h.iter().position(|&c| c > 0).unwrap_or(0);
            let hi = h.iter().rposition(|&c| c > 0).unwrap_or(0);
            s.min.push(scaled(lo));
            s.max.push(scaled(hi));
            s.mean.push(mean);
            s.std.push(var.sqrt());
            // Cumulative counts: the value of rank `r` is the first bin
            // whose cumulative count exceeds `r`.
            let mut cum = [0u64; 256];
            let mut total = 0;
            for (v, &c) in h.iter().enumerate() {
                total += c;
                cum[v] = total;
            }
            let at = |r: usize| scaled(cum.partition_point(|&c| c <= r as u64));
            for (k, (q, _)) in QUANTILES.iter().enumerate() {
                s.quantiles[k].push(quantile(n as usize, *q, at));
            }
        }
        s
    }

    /// `(name, value)` pairs in LeRobot's order; image values have shape
    /// `(3, 1, 1)`, the others `(dims,)`, `count` is `(1,)`.
    fn named(&self) -> Vec<(&'static str, StatValue)> {
        let v = |x: &Vec<f64>| StatValue::Floats(x.clone(), self.image);
        let mut out = vec![
            ("min", v(&self.min)),
            ("max", v(&self.max)),
            ("mean", v(&self.mean)),
            ("std", v(&self.std)),
            ("count", StatValue::Count(self.count)),
        ];
        for (k, (_, name)) in QUANTILES.iter().enumerate() {
            out.push((name, v(&self.quantiles[k])));
        }
        out
    }
}

/// NumPy's default (linear) quantile of `n` sorted values given by `at`.
fn quantile(n: usize, q: f64, at: impl Fn(usize) -> f64) -> f64 {
    if n == 0 {
        return 0.0;
    }
    let pos = q * (n - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(n - 1);
    let (a, b) = (at(lo), at(hi));
    a + (b - a) * (pos - lo as f64)
}

/// A statistic's value.
#[derive(Debug, Clone, PartialEq)]
enum StatValue {
    /// One value per dimension; `true`: an image's, of shape `(3, 1, 1)`.
    Floats(Vec<f64>, bool),
    /// The number of frames.
    Count(u64),
}

impl StatValue {
    fn to_json(&self) -> Value {
        match self {
            StatValue::Floats(v, true) => v.iter().map(|x| json!([[x]])).collect(),
            StatValue::Floats(v, false) => json!(v),
            StatValue::Count(n) => json!([n]),
        }
    }
}

fn stats_json(stats: &[Stats]) -> Ordered<Ordered<Value>> {
    Ordered(
        features(1, 1)
            .iter()
            .zip(stats)
            .map(|((key, _), s)| {
                let named = s.named().into_iter().map(|(k, v)| (k, v.to_json()));
                (*key, Ordered(named.collect()))
            })
            .collect(),
    )
}

/// One row of `meta/episodes`.
struct EpisodeRow {
    episode_index: i64,
    task: String,
    length: i64,
    chunk: u64,
    file: u64,
    from: i64,
    to: i64,
    stats: Vec<Stats>,
}

/// Writes `meta/episodes/chunk-000/file-000.parquet`: the columns LeRobot
/// writes, in its order.
fn write_episodes(path: &Path, rows: &[EpisodeRow]) -> Result<()> {
    let int = |f: &dyn Fn(&EpisodeRow) -> i64| -> ArrayRef {
        Arc::new(Int64Array::from_iter_values(rows.iter().map(f)))
    };
    let mut tasks = ListBuilder::new(StringBuilder::new());
    for r in rows {
        tasks.values().append_value(&r.task);
        tasks.append(true);
    }
    let mut columns: Vec<(String, ArrayRef)> = vec![
        ("episode_index".into(), int(&|r| r.episode_index)),
        ("tasks".into(), Arc::new(tasks.finish())),
        ("length".into(), int(&|r| r.length)),
        ("data/chunk_index".into(), int(&|r| r.chunk as i64)),
        ("data/file_index".into(), int(&|r| r.file as i64)),
        ("dataset_from_index".into(), int(&|r| r.from)),
        ("dataset_to_index".into(), int(&|r| r.to)),
    ];
    // Per row, per feature, the named statistics.
    let named: Vec<Vec<Vec<(&str, StatValue)>>> = rows
        .iter()
        .map(|r| r.stats.iter().map(Stats::named).collect())
        .collect();
    for (f, (key, _)) in features(1, 1).iter().enumerate() {
        for (k, (name, _)) in named[0][f].iter().enumerate() {
            let values: Vec<StatValue> = named.iter().map(|r| r[f][k].1.clone()).collect();
            columns.push((format!("stats/{key}/{name}"), stat_column(&values)));
        }
    }
    columns.push(("meta/episodes/chunk_index".into(), int(&|_| 0)));
    columns.push(("meta/episodes/file_index".into(), int(&|_| 0)));
    let batch = RecordBatch::try_from_iter(columns).map_err(|e| parquet_error(path, e))?;
    write_table(path, &batch, Vec::new())
}

/// One stats column: `list<int64>` for counts, `list<double>` for vectors,
/// `list<list<list<double>>>` for images.
fn stat_column(values: &[StatValue]) -> ArrayRef {
    match values.first() {
        Some(StatValue::Count(_)) => {
            let mut b = ListBuilder::new(Int64Builder::new());
            for v in values {
                if let StatValue::Count(n) = v {
                    b.values().append_value(*n as i64);
                }
                b.append(true);
            }
            Arc::new(b.finish())
        }
        Some(StatValue::Floats(_, true)) => {
            let mut b = ListBuilder::new(ListBuilder::new(ListBuilder::new(Float64Builder::new())));
            for v in values {
                if let StatValue::Floats(xs, _) = v {
                    for &x in xs {
                        let inner = b.values();
                        inner.values().values().append_value(x);
                        inner.values().append(true);
                        inner.append(true);
                    }
                }
                b.append(true);
            }
            Arc::new(b.finish())
        }
        _ => {
            let mut b = ListBuilder::new(Float64Builder::new());
            for v in values {
                if let StatValue::Floats(xs, _) = v {
                    b.values().append_slice(xs);
                }
                b.append(true);
            }
            Arc::new(b.finish())
        }
    }
}

/// Writes `meta/tasks.parquet` as pandas writes a DataFrame with a
/// `task_index` column indexed by the task sentences, so that
/// `pandas.read_parquet` restores that index (LeRobot looks tasks up by it).
fn write_tasks(path: &Path, tasks: &[String]) -> Result<()> {
    let index = "__index_level_0__";
    let batch = RecordBatch::try_from_iter(vec![
        (
            "task_index",
            Arc::new(Int64Array::from_iter_values(0..tasks.len() as i64)) as ArrayRef,
        ),
        (index, Arc::new(StringArray::from_iter_values(tasks))),
    ])
    .map_err(|e| parquet_error(path, e))?;
    let pandas = json!({
        "index_columns": [index],
        "column_indexes": [{
            "name": null, "field_name": null, "pandas_type": "unicode",
            "numpy_type": "object", "metadata": { "encoding": "UTF-8" }
        }],
        "columns": [
            { "name": "task_index", "field_name": "task_index", "pandas_type": "int64",
              "numpy_type": "int64", "metadata": null },
            { "name": null, "field_name": index, "pandas_type": "unicode",
              "numpy_type": "object", "metadata": null }
        ],
        "creator": { "library": "asor-data", "version": env!("CARGO_PKG_VERSION") },
        "pandas_version": "2.2.0"
    });
    write_table(
        path,
        &batch,
        vec![KeyValue::new("pandas".to_owned(), pandas.to_string())],
    )
}

/// `schema` carrying `metadata`. Writers put it both in the file's
/// key-value metadata and in the Arrow schema embedded there
/// (`ARROW:schema`), which is where pyarrow reads schema metadata from.
fn with_metadata(schema: &Schema, metadata: &[KeyValue]) -> SchemaRef {
    let map = metadata
        .iter()
        .map(|kv| (kv.key.clone(), kv.value.clone().unwrap_or_default()))
        .collect();
    Arc::new(schema.clone().with_metadata(map))
}

/// Writes one record batch as a whole Parquet file.
fn write_table(path: &Path, batch: &RecordBatch, metadata: Vec<KeyValue>) -> Result<()> {
    create_parent(path)?;
    let schema = with_metadata(batch.schema_ref(), &metadata);
    let batch = batch
        .clone()
        .with_schema(schema.clone())
        .map_err(|e| parquet_error(path, e))?;
    let f = File::create(path).map_err(|e| DataError::io("create", path, e))?;
    let mut w = ArrowWriter::try_new(f, schema, Some(writer_properties(metadata)))
        .map_err(|e| parquet_error(path, e))?;
    w.write(&batch).map_err(|e| parquet_error(path, e))?;
    let f = w.into_inner().map_err(|e| parquet_error(path, e))?;
    f.sync_all().map_err(|e| DataError::io("fsync", path, e))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{TempDir, frame, header, meta, step};
    use crate::writer::DatasetWriter;
    use arrow::array::{Array, AsArray};
    use arrow::datatypes::{Float32Type, Int64Type};
    use asor_proto::task::TaskSpec;
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

    const W: u32 = 10;
    const H: u32 = 7;
    /// (task, steps) of the two episodes.
    fn plan() -> [(TaskSpec, usize); 2] {
        [(TaskSpec::PAPER[0], 6), (TaskSpec::PAPER[7], 11)]
    }

    fn two_episodes(t: &TempDir) -> PathBuf {
        let dir = t.path().join("ds");
        let mut w = DatasetWriter::create(&dir, header(W, H)).unwrap();
        for (e, (task, n)) in plan().into_iter().enumerate() {
            let mut ep = w.begin_episode(meta(task)).unwrap();
            for i in 0..n {
                ep.push(
                    &frame(W, H, (e * 50 + i) as u8),
                    step(100 + i as u64, task, i),
                )
                .unwrap();
            }
            ep.finish().unwrap();
        }
        dir
    }

    fn read_all(path: &Path) -> (RecordBatch, HashMap<String, String>) {
        let f = File::open(path).unwrap();
        let b = ParquetRecordBatchReaderBuilder::try_new(f).unwrap();
        let kv: HashMap<String, String> = b
            .metadata()
            .file_metadata()
            .key_value_metadata()
            .into_iter()
            .flatten()
            .map(|kv| (kv.key.clone(), kv.value.clone().unwrap_or_default()))
            .collect();
        let schema = b.schema().clone();
        let batches: Vec<RecordBatch> = b.build().unwrap().map(|r| r.unwrap()).collect();
        (
            arrow::compute::concat_batches(&schema, &batches).unwrap(),
            kv,
        )
    }

    fn ints(batch: &RecordBatch, name: &str) -> Vec<i64> {
        batch
            .column_by_name(name)
            .unwrap_or_else(|| panic!("no column {name}"))
            .as_primitive::<Int64Type>()
            .values()
            .to_vec()
    }

    fn motors(batch: &RecordBatch, name: &str) -> Vec<[f32; 7]> {
        let list = batch.column_by_name(name).unwrap().as_fixed_size_list();
        assert_eq!(list.value_length(), 7);
        let v = list.values().as_primitive::<Float32Type>().values();
        v.chunks(7).map(|c| c.try_into().unwrap()).collect()
    }

    fn read_json(path: &Path) -> Value {
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
    }

    #[test]
    fn export_writes_frames_tasks_episodes_and_info() {
        let t = TempDir::new("lerobot");
        let src = two_episodes(&t);
        let out = t.path().join("out");
        let r = export_lerobot(&src, &out, &LeRobotOptions::default()).unwrap();
        let sentences: Vec<String> = plan().iter().map(|(t, _)| t.to_string()).collect();
        assert_eq!(
            r,
            LeRobotReport {
                episodes: 2,
                frames: 17,
                tasks: sentences.clone(),
                fps: 10,
                data_files: 1,
            }
        );

        let (data, kv) = read_all(&out.join("data/chunk-000/file-000.parquet"));
        assert_eq!(data.num_rows(), 17);
        let names: Vec<&str> = data
            .schema_ref()
            .fields()
            .iter()
            .map(|f| f.name().as_str())
            .collect();
        let want: Vec<&str> = features(W, H).iter().map(|(k, _)| *k).collect();
        assert_eq!(names, want);
        assert!(kv["huggingface"].contains("\"Image\""), "{kv:?}");
        let mut episode = Vec::new();
        let mut frame_index = Vec::new();
        let mut task = Vec::new();
        let mut actions = Vec::new();
        let mut states = Vec::new();
        let mut pngs = Vec::new();
        let ds = Dataset::open(&src).unwrap();
        for (e, (_, n)) in plan().into_iter().enumerate() {
            let ep = &ds.episodes()[e];
            episode.extend(std::iter::repeat_n(e as i64, n));
            frame_index.extend(0..n as i64);
            task.extend(std::iter::repeat_n(e as i64, n));
            for i in 0..n {
                actions.push(ep.steps()[i].targets());
                states.push(ep.steps()[i.saturating_sub(1)].targets());
                pngs.push(frame(W, H, (e * 50 + i) as u8));
            }
        }
        assert_eq!(ints(&data, "episode_index"), episode);
        assert_eq!(ints(&data, "frame_index"), frame_index);
        assert_eq!(ints(&data, "index"), (0..17).collect::<Vec<i64>>());
        assert_eq!(ints(&data, "task_index"), task);
        assert_eq!(motors(&data, ACTION_KEY), actions);
        assert_eq!(motors(&data, STATE_KEY), states);
        let ts = data.column_by_name("timestamp").unwrap();
        let ts = ts.as_primitive::<Float32Type>().values();
        assert_eq!(ts[0], 0.0);
        assert!((ts[5] - 0.5).abs() < 1e-6 && ts[6] == 0.0, "{ts:?}");
        let img = data.column_by_name(IMAGE_KEY).unwrap().as_struct();
        assert_eq!(img.column_names(), vec!["bytes", "path"]);
        assert_eq!(img.column(1).null_count(), 17);
        let bytes = img.column(0).as_binary::<i32>();
        for (i, want) in pngs.iter().enumerate() {
            let got = image::load_from_memory(bytes.value(i)).unwrap().into_rgb8();
            assert_eq!(&got, want, "frame {i}");
        }

        let (tasks, kv) = read_all(&out.join("meta/tasks.parquet"));
        assert_eq!(ints(&tasks, "task_index"), vec![0, 1]);
        let idx = tasks.column_by_name("__index_level_0__").unwrap();
        let idx: Vec<&str> = idx.as_string::<i32>().iter().flatten().collect();
        assert_eq!(idx, sentences);
        assert!(kv["pandas"].contains("__index_level_0__"));
        // pyarrow (and so pandas) reads the copy in the embedded Arrow schema.
        assert_eq!(tasks.schema().metadata()["pandas"], kv["pandas"]);

        let (eps, _) = read_all(&out.join("meta/episodes/chunk-000/file-000.parquet"));
        assert_eq!(eps.num_rows(), 2);
        assert_eq!(ints(&eps, "episode_index"), vec![0, 1]);
        assert_eq!(ints(&eps, "length"), vec![6, 11]);
        assert_eq!(ints(&eps, "dataset_from_index"), vec![0, 6]);
        assert_eq!(ints(&eps, "dataset_to_index"), vec![6, 17]);
        assert_eq!(ints(&eps, "data/file_index"), vec![0, 0]);
        let ep_tasks = eps.column_by_name("tasks").unwrap().as_list::<i32>();
        assert_eq!(ep_tasks.value(1).as_string::<i32>().value(0), sentences[1]);
        let counts = eps
            .column_by_name("stats/action/count")
            .unwrap()
            .as_list::<i32>();
        assert_eq!(counts.value(1).as_primitive::<Int64Type>().values(), &[11]);
        assert!(
            eps.column_by_name("stats/observation.images.camera/q50")
                .is_some()
        );

        let info = read_json(&out.join("meta/info.json"));
        assert_eq!(info["codebase_version"], "v3.0");
        assert_eq!(info["robot_type"], "al5d");
        assert_eq!(info["fps"], 10);
        assert_eq!(info["total_episodes"], 2);
        assert_eq!(info["total_frames"], 17);
        assert_eq!(info["total_tasks"], 2);
        assert_eq!(info["splits"]["train"], "0:2");
        assert_eq!(info["video_path"], Value::Null);
        let f = &info["features"];
        assert_eq!(f[IMAGE_KEY]["dtype"], "image");
        assert_eq!(f[IMAGE_KEY]["shape"], json!([H, W, 3]));
        assert_eq!(f[ACTION_KEY]["names"], json!(MOTOR_NAMES));
        assert_eq!(f["index"]["shape"], json!([1]));

        let stats = read_json(&out.join("meta/stats.json"));
        assert_eq!(stats[ACTION_KEY]["count"], json!([17]));
        let a = &stats[ACTION_KEY];
        for k in 0..7 {
            let col: Vec<f64> = actions.iter().map(|r| f64::from(r[k])).collect();
            let min = col.iter().copied().fold(f64::INFINITY, f64::min);
            let max = col.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let mean = col.iter().sum::<f64>() / 17.0;
            assert_eq!(a["min"][k].as_f64().unwrap(), min);
            assert_eq!(a["max"][k].as_f64().unwrap(), max);
            assert!((a["mean"][k].as_f64().unwrap() - mean).abs() < 1e-12);
        }
        assert_eq!(stats["index"]["max"], json!([16.0]));
        assert_eq!(stats["index"]["q50"], json!([8.0]));
        let img = &stats[IMAGE_KEY];
        assert_eq!(img["count"], json!([17]));
        assert_eq!(img["mean"].as_array().unwrap().len(), 3);
        let mean_r = img["mean"][0][0][0].as_f64().unwrap();
        let px: Vec<f64> = pngs
            .iter()
            .flat_map(|p| p.pixels().map(|q| f64::from(q.0[0]) / 255.0))
            .collect();
        let want = px.iter().sum::<f64>() / px.len() as f64;
        assert!((mean_r - want).abs() < 1e-12, "{mean_r} vs {want}");
    }

    #[test]
    fn export_starts_a_new_file_past_the_size_limit_and_stops_at_the_episode_limit() {
        let t = TempDir::new("lerobot-files");
        let src = two_episodes(&t);
        let out = t.path().join("out");
        let opts = LeRobotOptions {
            data_file_bytes: 1,
            ..LeRobotOptions::default()
        };
        let r = export_lerobot(&src, &out, &opts).unwrap();
        assert_eq!(r.data_files, 2);
        let (a, _) = read_all(&out.join("data/chunk-000/file-000.parquet"));
        let (b, _) = read_all(&out.join("data/chunk-000/file-001.parquet"));
        assert_eq!(ints(&a, "episode_index"), vec![0; 6]);
        assert_eq!(ints(&b, "index"), (6..17).collect::<Vec<i64>>());
        let (eps, _) = read_all(&out.join("meta/episodes/chunk-000/file-000.parquet"));
        assert_eq!(ints(&eps, "data/file_index"), vec![0, 1]);

        // The episode limit.
        let out = t.path().join("one");
        let opts = LeRobotOptions {
            max_episodes: Some(1),
            ..LeRobotOptions::default()
        };
        let r = export_lerobot(&src, &out, &opts).unwrap();
        assert_eq!((r.episodes, r.frames, r.tasks.len()), (1, 6, 1));
        assert_eq!(read_json(&out.join("meta/info.json"))["total_frames"], 6);
    }

    #[test]
    fn export_refuses_bad_input() {
        let t = TempDir::new("lerobot-bad");
        let opts = LeRobotOptions::default();
        let out = t.path().join("out");
        let missing = t.path().join("missing");
        let msg = export_lerobot(&missing, &out, &opts)
            .unwrap_err()
            .to_string();
        assert!(msg.contains("no such dataset directory"), "{msg}");
        assert!(!out.exists());

        let msg = export_lerobot(t.path(), &out, &opts)
            .unwrap_err()
            .to_string();
        assert!(msg.contains("not a dataset"), "{msg}");

        let empty = t.path().join("empty");
        DatasetWriter::create(&empty, header(W, H)).unwrap();
        let msg = export_lerobot(&empty, &out, &opts).unwrap_err().to_string();
        assert!(msg.contains("no episodes"), "{msg}");
        assert!(!out.exists());

        let src = two_episodes(&t);
        let zero = LeRobotOptions {
            max_episodes: Some(0),
            ..LeRobotOptions::default()
        };
        assert!(export_lerobot(&src, &out, &zero).is_err());

        std::fs::create_dir_all(&out).unwrap();
        std::fs::write(out.join("x"), "x").unwrap();
        let err = export_lerobot(&src, &out, &opts).unwrap_err();
        assert!(matches!(err, DataError::NotEmpty { .. }), "{err}");

        // A frame that does not decode is named.
        let out = t.path().join("out2");
        std::fs::write(src.join("episodes/000001/camera-1/103.png"), "not a png").unwrap();
        let msg = export_lerobot(&src, &out, &opts).unwrap_err().to_string();
        assert!(msg.contains("000001") && msg.contains("103.png"), "{msg}");
        assert!(!out.join("meta/info.json").exists());
    }

    #[test]
    fn export_statistics_use_numpy_linear_quantiles() {
        let v = [1.0, 2.0, 3.0, 4.0];
        let at = |i: usize| v[i];
        assert_eq!(quantile(4, 0.5, at), 2.5);
        assert_eq!(quantile(4, 0.0, at), 1.0);
        assert_eq!(quantile(4, 1.0, at), 4.0);
        assert!((quantile(4, 0.1, at) - 1.3).abs() < 1e-12);
        assert_eq!(quantile(1, 0.99, |_| 7.0), 7.0);
        // A histogram of 0, 0, 255, 255 (scaled) has median 0.5.
        let mut h = [[0u64; 256]; 3];
        for c in &mut h {
            c[0] = 2;
            c[255] = 2;
        }
        let s = Stats::of_histograms(&h, 1);
        assert_eq!(s.quantiles[2], vec![0.5; 3]);
        assert_eq!(
            (s.min[0], s.max[0], s.mean[0], s.std[0]),
            (0.0, 1.0, 0.5, 0.5)
        );
    }
}
