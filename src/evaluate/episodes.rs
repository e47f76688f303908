//! The evaluate stage's runs and episodes: which runs to roll out, in which
//! rendering, and what their episodes came to (the log, `episodes.parquet`,
//! the summary).
//!
//! The rollouts themselves run in Python (`pvrkit_collect.evaluate`: MetaWorld
//! steps, the Rust policy through pyo3). This side prepares each run — its
//! cache, the archive the cache was encoded from and the rendering that
//! archive used, which the policy must see again — and turns the episode log
//! the rollouts append to into `episodes.parquet` and the per-condition
//! summary (IQM over seeds, as the paper reports).

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use std::fs::File;

use arrow::array::{Array, ArrayRef, AsArray, BooleanArray, StringArray, UInt32Array, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema, UInt32Type, UInt64Type};
use arrow::record_batch::RecordBatch;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::properties::WriterProperties;
use serde::{Deserialize, Serialize};

use crate::archive::{Archive, EpisodeSummary};
use crate::atomic::write_atomically;
use crate::augment::Augmentation;
use crate::cache::Cache;
use crate::policy::train::{read_run, RunInfo, RUN_FILE};
use crate::policy::{ChunkExecution, PolicyKind};
use crate::{Error, Result};

/// The episode log the rollouts append to, one JSON row per line.
pub const LOG_FILE: &str = "episodes.jsonl";
/// Where a study's evaluations keep one log per run instead (`logs/<run
/// under runs/>.jsonl`), so that runs evaluated at once, on any host, never
/// append to the same file.
pub const LOGS_DIR: &str = "logs";
pub const EPISODES_FILE: &str = "episodes.parquet";
pub const SUMMARY_FILE: &str = "summary.json";
pub const SUMMARY_MARKDOWN_FILE: &str = "summary.md";

/// A run ready to roll out: what the Python side needs to know about it.
#[derive(Clone, Debug, Serialize)]
pub struct RunSpec {
    /// The run directory, as this process reaches it (the workers load it).
    pub run: String,
    /// The run as the evaluation's rows name it ([`run_id`]): relative to the
    /// evaluation directory, so logs still match their runs once moved.
    pub run_id: String,
    /// SHA-256 of the policy weights: a retrained run is evaluated afresh.
    pub policy_sha256: String,
    /// The PVR's weights file (None: the PVR has none, or as `encode` finds it).
    pub weights: Option<String>,
    pub pvr: String,
    /// The task rolled out (one of the run's tasks).
    pub task: String,
    /// The run's task, or its task set's name (where its rollouts are recorded).
    pub task_set: String,
    pub augmentation: String,
    pub seed: u64,
    /// The policy type (`mlp`, `ct`).
    pub policy: String,
    /// How a transformer executes its chunks (`None`: the MLP has none).
    pub chunk_execution: Option<String>,
    pub cache_key_hash: String,
    pub camera: String,
    pub image_size: u32,
    pub render: String,
    pub max_steps: u32,
    /// The log its rows are appended to, relative to the evaluation directory.
    pub log: String,
    /// The simulator suite the task is rolled out in.
    pub suite: String,
}

/// The per-run log of `run` (a directory under `runs_root`), relative to the
/// evaluation directory: `logs/<pvr>/<task>/<augmentation>/seed<k>.jsonl`.
pub fn run_log(runs_root: &Path, run: &Path) -> Result<String> {
    let relative = run
        .strip_prefix(runs_root)
        .map_err(|_| Error::BadEvaluation {
            path: run.to_path_buf(),
            reason: format!("not a run under {}", runs_root.display()),
        })?;
    let mut log = PathBuf::from(LOGS_DIR).join(relative);
    log.set_extension("jsonl");
    Ok(log.to_string_lossy().into_owned())
}

/// The log a request of episodes from the `first` on (a study's episode-range
/// item) appends `run_log`'s rows to: the run's log itself for the first
/// episodes, else `<run log>.from-<first>.jsonl` beside it, so that items of
/// one run's ranges write side by side, each to a log of its own.
pub fn part_log(run_log: &str, first: u32) -> String {
    match first {
        0 => run_log.to_string(),
        _ => format!(
            "{}.from-{first}.jsonl",
            run_log.strip_suffix(".jsonl").unwrap_or(run_log)
        ),
    }
}

/// The logs of `out` that may hold rows of the run whose log (or one of whose
/// range's logs, [`part_log`]) is `log`: the shared `episodes.jsonl`, the
/// run's own and every range's, those that exist, relative to `out`.
pub fn logs_of_run(out: &Path, log: &str) -> Vec<String> {
    let stem = log.strip_suffix(".jsonl").unwrap_or(log);
    let stem = match stem.rsplit_once(".from-") {
        Some((run, first)) if first.bytes().all(|b| b.is_ascii_digit()) => run,
        _ => stem,
    };
    let mut logs = vec![LOG_FILE.to_string(), format!("{stem}.jsonl")];
    let own = Path::new(stem);
    let prefix = format!(
        "{}.from-",
        own.file_name()
            .map(|n| n.to_string_lossy())
            .unwrap_or_default()
    );
    let dir = own.parent().unwrap_or(Path::new(""));
    for entry in std::fs::read_dir(out.join(dir))
        .into_iter()
        .flatten()
        .flatten()
    {
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with(&prefix) && name.ends_with(".jsonl") {
            logs.push(dir.join(name).to_string_lossy().into_owned());
        }
    }
    logs.sort();
    logs.dedup();
    logs.retain(|log| out.join(log).is_file());
    logs
}

/// How the rows of the evaluation directory `out` name the run `run`: its
/// path relative to `out` (`stored_path`), e.g. `../runs/pixels/drawer-open/none/seed0`.
pub fn run_id(run: &Path, out: &Path) -> String {
    crate::stored_path::store(run, out)
        .0
        .to_string_lossy()
        .into_owned()
}

/// The rows of the log `path` of the evaluation directory `out`, each naming
/// its run by [`run_id`] (logs written before name runs by absolute paths).
pub fn read_log_of(path: &Path, out: &Path) -> Result<Vec<EpisodeRow>> {
    let mut rows = read_log(path)?;
    for row in &mut rows {
        if Path::new(&row.run).is_absolute() {
            row.run = run_id(Path::new(&row.run), out);
        }
    }
    Ok(rows)
}

/// Every log of the evaluation directory `out`: `episodes.jsonl` and the
/// per-run logs, sorted.
pub fn log_files(out: &Path) -> Vec<PathBuf> {
    fn walk(dir: &Path, found: &mut Vec<PathBuf>) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for entry in entries.flatten() {
            let path = entry.path();
            if path.is_dir() {
                walk(&path, found);
            } else if path.extension().is_some_and(|e| e == "jsonl") {
                found.push(path);
            }
        }
    }
    let mut found: Vec<PathBuf> = Some(out.join(LOG_FILE))
        .filter(|p| p.is_file())
        .into_iter()
        .collect();
    walk(&out.join(LOGS_DIR), &mut found);
    found.sort();
    found
}

/// The rows of every log of `out` ([`log_files`]).
pub fn read_logs(out: &Path) -> Result<Vec<EpisodeRow>> {
    let mut rows = Vec::new();
    for log in log_files(out) {
        rows.extend(read_log_of(&log, out)?);
    }
    Ok(rows)
}

/// The run directories under `paths`: each path is a run (it holds
/// `run.json`) or a directory searched for runs. Sorted, without repeats.
pub fn find_runs(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    fn walk(dir: &Path, found: &mut Vec<PathBuf>) -> Result<()> {
        if dir.join(RUN_FILE).is_file() {
            found.push(dir.to_path_buf());
            return Ok(());
        }
        let entries = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
        let mut children: Vec<PathBuf> = entries
            .filter_map(|entry| entry.ok().map(|e| e.path()))
            .filter(|path| path.is_dir())
            .collect();
        children.sort();
        for child in children {
            walk(&child, found)?;
        }
        Ok(())
    }
    let mut found = Vec::new();
    for path in paths {
        if !path.is_dir() {
            return Err(Error::BadEvaluation {
                path: path.clone(),
                reason: "not a directory (give run directories, or directories holding them)"
                    .into(),
            });
        }
        let before = found.len();
        walk(path, &mut found)?;
        if found.len() == before {
            return Err(Error::BadEvaluation {
                path: path.clone(),
                reason: format!(
                    "no finished run under it (no {RUN_FILE}); train first with pvrkit train"
                ),
            });
        }
    }
    found.sort();
    found.dedup();
    Ok(found)
}

/// The rendering a run's policy must see, shared by the runs of one cache
/// and task: that of the archive the cache was encoded from.
#[derive(Clone, Debug)]
struct Rendering {
    key_hash: String,
    camera: String,
    image_size: u32,
    render: String,
    max_steps: u32,
    /// The simulator suite of the archive (`metaworld`, `fetch`).
    suite: String,
}

/// Prepares runs for rollouts. The rendering is read from the archive's
/// episode metadata once per (cache, task), however many runs share it.
#[derive(Default)]
pub struct RunPreparer {
    renderings: HashMap<(PathBuf, String), Rendering>,
    places: KnownPlaces,
}

/// Where a study keeps its runs' caches (by PVR) and their archive: looked
/// in before what `run.json` and the caches' manifests say, so a study whose
/// `[cache] root` mounts its caches elsewhere evaluates from there.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct KnownPlaces {
    pub caches: BTreeMap<String, PathBuf>,
    pub archive: Option<PathBuf>,
}

impl RunPreparer {
    pub fn new(places: KnownPlaces) -> Self {
        RunPreparer {
            renderings: HashMap::new(),
            places,
        }
    }

    /// `weights` maps PVR ids to their weights files, for PVRs that have one;
    /// a transformer executes its chunks as `chunk_execution` says. One spec
    /// per task of the run (a multi-task policy is rolled out on each).
    pub fn prepare(
        &mut self,
        run_dir: &Path,
        out: &Path,
        weights: &BTreeMap<String, PathBuf>,
        chunk_execution: ChunkExecution,
    ) -> Result<(RunInfo, Vec<RunSpec>)> {
        let mut info = read_run(run_dir)?;
        if let Some(dir) = self.places.caches.get(&info.pvr) {
            info.cache.dir.clone_from(dir);
        }
        let policy_sha256 = crate::digest::file_sha256(&run_dir.join(&info.weights))?;
        let mut specs = Vec::new();
        for task in info.task_list() {
            let rendering = self.rendering(run_dir, &info, &task)?;
            specs.push(RunSpec {
                run: run_dir.display().to_string(),
                run_id: run_id(run_dir, out),
                policy_sha256: policy_sha256.clone(),
                weights: weights.get(&info.pvr).map(|w| w.display().to_string()),
                pvr: info.pvr.clone(),
                task,
                task_set: info.task.clone(),
                augmentation: info.augmentation.to_string(),
                seed: info.seed,
                policy: info.policy.to_string(),
                chunk_execution: info
                    .policy
                    .acts_in_chunks()
                    .then(|| chunk_execution.to_string()),
                cache_key_hash: info.cache.key_hash.clone(),
                camera: rendering.camera,
                image_size: rendering.image_size,
                render: rendering.render,
                max_steps: rendering.max_steps,
                log: LOG_FILE.into(),
                suite: rendering.suite,
            });
        }
        Ok((info, specs))
    }

    /// The rendering of `task`'s episodes in the archive of the run's cache.
    fn rendering(&mut self, run_dir: &Path, info: &RunInfo, task: &str) -> Result<Rendering> {
        let slot = (info.cache.dir.clone(), task.to_string());
        let rendering = match self.renderings.get(&slot) {
            Some(rendering) => rendering.clone(),
            None => {
                let rendering = rendering_of(run_dir, info, task, self.places.archive.as_deref())?;
                self.renderings.insert(slot, rendering.clone());
                rendering
            }
        };
        if rendering.key_hash != info.cache.key_hash {
            return Err(Error::BadEvaluation {
                path: run_dir.to_path_buf(),
                reason: format!(
                    "trained on cache key {}, but {} now holds key {}",
                    info.cache.key_hash,
                    info.cache.dir.display(),
                    rendering.key_hash
                ),
            });
        }
        Ok(rendering)
    }
}

/// The camera, frame size, render quality and step budget of the archive the
/// run's cache was encoded from, read from the archive's episode metadata.
/// The cache key records camera, size and render quality too; any
/// disagreement between the two is refused (the archive was re-recorded
/// under the cache's feet).
fn rendering_of(
    run_dir: &Path,
    info: &RunInfo,
    task: &str,
    known_archive: Option<&Path>,
) -> Result<Rendering> {
    let bad = |reason: String| Error::BadEvaluation {
        path: run_dir.to_path_buf(),
        reason,
    };
    let cache = Cache::open(&info.cache.dir).map_err(|error| {
        bad(format!(
            "its cache {} cannot be opened: {error}",
            info.cache.dir.display()
        ))
    })?;
    let archive_dir = known_archive.unwrap_or(&cache.manifest.source_archive);
    let archive = Archive::open(archive_dir).map_err(|error| {
        bad(format!(
            "the archive its cache was encoded from cannot be opened (needed for the camera, \
             image size, render quality and step budget): {error}"
        ))
    })?;
    let first = archive
        .episodes
        .iter()
        .find(|episode| episode.task == task)
        .ok_or_else(|| {
            bad(format!(
                "the archive {} has no episode of task {task}",
                archive_dir.display(),
            ))
        })?;
    let meta = EpisodeSummary::read(&first.path)?.meta;
    let key = &cache.manifest.key;
    let size = (meta.image_width, meta.image_height);
    if let Some(mismatch) = crate::cache::Rendering::of_key(key).mismatch(&meta) {
        return Err(bad(format!(
            "its cache was encoded from camera '{}' at {}×{} '{}', but {}: {mismatch}; re-encode \
             the cache from this archive, or evaluate against the original archive",
            key.camera,
            key.image_size.0,
            key.image_size.1,
            key.render_quality,
            first.path.display(),
        )));
    }
    if size.0 != size.1 {
        return Err(bad(format!(
            "frames are {}x{}; the simulator renders square frames only",
            size.0, size.1
        )));
    }
    let suite = crate::suite::Suite::of_metadata(&meta).ok_or_else(|| {
        bad(format!(
            "{} names the suite {:?}, which this pvrkit does not know",
            first.path.display(),
            crate::suite::Suite::name_in(&meta)
        ))
    })?;
    Ok(Rendering {
        key_hash: cache.manifest.key_hash.clone(),
        camera: key.camera.clone(),
        image_size: size.0,
        render: meta.render_quality,
        max_steps: meta.max_steps,
        suite: suite.to_string(),
    })
}

/// One evaluation episode: a line of the log, a row of `episodes.parquet`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRow {
    pub run: String,
    pub policy_sha256: String,
    pub pvr: String,
    pub task: String,
    pub augmentation: String,
    pub seed: u64,
    /// The policy type (`mlp` in logs and tables older than the column).
    #[serde(default = "mlp")]
    pub policy: String,
    /// How a transformer executed its chunks (empty for the MLP).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub chunk_execution: Option<String>,
    pub episode_seed: u64,
    pub success: bool,
    pub steps: u32,
    pub first_success_step: Option<u32>,
    pub cache_key_hash: String,
    /// Wall time per concern (setup, render, act, physics), for benchmarks.
    #[serde(default)]
    pub seconds: BTreeMap<String, f64>,
}

fn mlp() -> String {
    PolicyKind::default().to_string()
}

/// The rows of the log (a cut-off last line is ignored: it is rewritten by
/// the next run).
pub fn read_log(path: &Path) -> Result<Vec<EpisodeRow>> {
    let Some(text) = crate::atomic::read_if_exists(path)? else {
        return Ok(Vec::new());
    };
    let complete = &text[..text.rfind('\n').map_or(0, |end| end + 1)];
    complete
        .lines()
        .enumerate()
        .map(|(index, line)| {
            serde_json::from_str(line).map_err(|error| Error::BadEvaluation {
                path: path.to_path_buf(),
                reason: format!("line {} is not an evaluation row: {error}", index + 1),
            })
        })
        .collect()
}

/// Writes the rows as Parquet (the columns of data/README.md), atomically.
pub fn write_episodes(rows: &[EpisodeRow], path: &Path) -> Result<()> {
    let text = |f: fn(&EpisodeRow) -> &str| -> ArrayRef {
        Arc::new(StringArray::from_iter_values(rows.iter().map(f)))
    };
    let columns: Vec<(&str, DataType, bool, ArrayRef)> = vec![
        ("run", DataType::Utf8, false, text(|r| &r.run)),
        ("pvr", DataType::Utf8, false, text(|r| &r.pvr)),
        ("task", DataType::Utf8, false, text(|r| &r.task)),
        (
            "augmentation",
            DataType::Utf8,
            false,
            text(|r| &r.augmentation),
        ),
        (
            "seed",
            DataType::UInt64,
            false,
            Arc::new(UInt64Array::from_iter_values(rows.iter().map(|r| r.seed))),
        ),
        ("policy", DataType::Utf8, false, text(|r| &r.policy)),
        (
            "chunk_execution",
            DataType::Utf8,
            true,
            Arc::new(StringArray::from_iter(
                rows.iter().map(|r| r.chunk_execution.as_deref()),
            )),
        ),
        (
            "episode_seed",
            DataType::UInt64,
            false,
            Arc::new(UInt64Array::from_iter_values(
                rows.iter().map(|r| r.episode_seed),
            )),
        ),
        (
            "success",
            DataType::Boolean,
            false,
            Arc::new(BooleanArray::from_iter(
                rows.iter().map(|r| Some(r.success)),
            )),
        ),
        (
            "steps",
            DataType::UInt32,
            false,
            Arc::new(UInt32Array::from_iter_values(rows.iter().map(|r| r.steps))),
        ),
        (
            "first_success_step",
            DataType::UInt32,
            true,
            Arc::new(UInt32Array::from_iter(
                rows.iter().map(|r| r.first_success_step),
            )),
        ),
        (
            "cache_key_hash",
            DataType::Utf8,
            false,
            text(|r| &r.cache_key_hash),
        ),
        (
            "policy_sha256",
            DataType::Utf8,
            false,
            text(|r| &r.policy_sha256),
        ),
    ];
    let schema = Schema::new(
        columns
            .iter()
            .map(|(name, data_type, nullable, _)| Field::new(*name, data_type.clone(), *nullable))
            .collect::<Vec<_>>(),
    );
    let arrays = columns.into_iter().map(|(_, _, _, array)| array).collect();
    let parquet_error = |error: parquet::errors::ParquetError| Error::BadEvaluation {
        path: path.to_path_buf(),
        reason: format!("writing Parquet: {error}"),
    };
    let batch = RecordBatch::try_new(Arc::new(schema), arrays).map_err(|source| Error::Arrow {
        path: path.to_path_buf(),
        source,
    })?;
    let properties = WriterProperties::builder()
        .set_compression(Compression::ZSTD(
            ZstdLevel::try_new(3).map_err(parquet_error)?,
        ))
        .build();
    let mut buffer = Vec::new();
    let mut writer = ArrowWriter::try_new(&mut buffer, batch.schema(), Some(properties))
        .map_err(parquet_error)?;
    writer.write(&batch).map_err(parquet_error)?;
    writer.close().map_err(parquet_error)?;
    write_atomically(path, &buffer)
}

/// Reads an `episodes.parquet` (columns by name, any string or integer
/// width that casts losslessly to the documented type).
pub fn read_episodes(path: &Path) -> Result<Vec<EpisodeRow>> {
    let file = File::open(path).map_err(|source| Error::io(path, source))?;
    let parquet = |source| Error::Parquet {
        path: path.to_path_buf(),
        source,
    };
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(parquet)?
        .build()
        .map_err(parquet)?;
    let mut episodes = Vec::new();
    for batch in reader {
        let batch = batch.map_err(|source| Error::Arrow {
            path: path.to_path_buf(),
            source,
        })?;
        let columns = EvalColumns::of(path, &batch)?;
        for row in 0..batch.num_rows() {
            episodes.push(columns.row(path, episodes.len() + 1, row)?);
        }
    }
    Ok(episodes)
}

struct EvalColumns {
    run: ArrayRef,
    pvr: ArrayRef,
    task: ArrayRef,
    augmentation: ArrayRef,
    seed: ArrayRef,
    episode_seed: ArrayRef,
    success: ArrayRef,
    steps: ArrayRef,
    first_success_step: ArrayRef,
    cache_key_hash: ArrayRef,
    policy_sha256: ArrayRef,
    /// Absent from tables older than the columns (MLP rows).
    policy: Option<ArrayRef>,
    chunk_execution: Option<ArrayRef>,
}

impl EvalColumns {
    fn of(path: &Path, batch: &RecordBatch) -> Result<Self> {
        let get = |name: &str, to: DataType| -> Result<ArrayRef> {
            let column = batch.column_by_name(name).ok_or_else(|| Error::BadColumn {
                path: path.to_path_buf(),
                column: name.to_string(),
                reason: "missing".into(),
            })?;
            arrow::compute::cast(column, &to).map_err(|error| Error::BadColumn {
                path: path.to_path_buf(),
                column: name.to_string(),
                reason: format!("{} does not read as {to}: {error}", column.data_type()),
            })
        };
        Ok(EvalColumns {
            run: get("run", DataType::Utf8)?,
            pvr: get("pvr", DataType::Utf8)?,
            task: get("task", DataType::Utf8)?,
            augmentation: get("augmentation", DataType::Utf8)?,
            seed: get("seed", DataType::UInt64)?,
            episode_seed: get("episode_seed", DataType::UInt64)?,
            success: get("success", DataType::Boolean)?,
            steps: get("steps", DataType::UInt32)?,
            first_success_step: get("first_success_step", DataType::UInt32)?,
            cache_key_hash: get("cache_key_hash", DataType::Utf8)?,
            policy_sha256: get("policy_sha256", DataType::Utf8)?,
            policy: batch
                .column_by_name("policy")
                .map(|_| get("policy", DataType::Utf8))
                .transpose()?,
            chunk_execution: batch
                .column_by_name("chunk_execution")
                .map(|_| get("chunk_execution", DataType::Utf8))
                .transpose()?,
        })
    }

    /// Row `row` of this batch, `number` counted from 1 over the file.
    fn row(&self, path: &Path, number: usize, row: usize) -> Result<EpisodeRow> {
        let bad = |column: &str, reason: String| Error::BadCell {
            path: path.to_path_buf(),
            row: number,
            column: column.to_string(),
            reason,
        };
        let present = |column: &str, array: &ArrayRef| {
            if array.is_null(row) {
                Err(bad(column, "is empty".into()))
            } else {
                Ok(())
            }
        };
        let text = |column: &str, array: &ArrayRef| -> Result<String> {
            present(column, array)?;
            Ok(array.as_string::<i32>().value(row).to_string())
        };
        let u64_at = |column: &str, array: &ArrayRef| -> Result<u64> {
            present(column, array)?;
            Ok(array.as_primitive::<UInt64Type>().value(row))
        };
        let augmentation = text("augmentation", &self.augmentation)?;
        if <Augmentation as clap::ValueEnum>::from_str(&augmentation, false).is_err() {
            return Err(bad(
                "augmentation",
                format!("{augmentation:?} is not one of none, flare, te, te-paper-eq"),
            ));
        }
        present("success", &self.success)?;
        present("steps", &self.steps)?;
        let first = self.first_success_step.as_primitive::<UInt32Type>();
        Ok(EpisodeRow {
            run: text("run", &self.run)?,
            pvr: text("pvr", &self.pvr)?,
            task: text("task", &self.task)?,
            augmentation,
            seed: u64_at("seed", &self.seed)?,
            episode_seed: u64_at("episode_seed", &self.episode_seed)?,
            success: self.success.as_boolean().value(row),
            steps: self.steps.as_primitive::<UInt32Type>().value(row),
            first_success_step: (!first.is_null(row)).then(|| first.value(row)),
            cache_key_hash: text("cache_key_hash", &self.cache_key_hash)?,
            policy_sha256: text("policy_sha256", &self.policy_sha256)?,
            policy: match &self.policy {
                Some(policy) => text("policy", policy)?,
                None => mlp(),
            },
            chunk_execution: self
                .chunk_execution
                .as_ref()
                .filter(|array| !array.is_null(row))
                .map(|array| array.as_string::<i32>().value(row).to_string()),
            seconds: BTreeMap::new(),
        })
    }
}

/// Success of one run over its episodes.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RunSuccess {
    pub run: String,
    pub pvr: String,
    pub task: String,
    pub augmentation: String,
    pub policy: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub chunk_execution: Option<String>,
    pub seed: u64,
    pub episodes: usize,
    pub successes: usize,
    pub success_rate: f64,
}

/// A condition (PVR, task, policy, augmentation, chunk execution) over its seeds.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ConditionSuccess {
    pub pvr: String,
    pub task: String,
    pub augmentation: String,
    pub policy: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub chunk_execution: Option<String>,
    pub seeds: usize,
    /// Interquartile mean of the seeds' success rates (the paper's figure).
    pub iqm_success: f64,
    pub mean_success: f64,
    pub min_success: f64,
    pub max_success: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Summary {
    pub runs: Vec<RunSuccess>,
    pub conditions: Vec<ConditionSuccess>,
}

pub fn summarize(rows: &[EpisodeRow]) -> Result<Summary> {
    // A multi-task run is rolled out on each of its tasks, a transformer
    // perhaps with several chunk executions: each is a run's result of its own.
    let mut by_run: BTreeMap<(&str, &str, Option<&str>), Vec<&EpisodeRow>> = BTreeMap::new();
    for row in rows {
        by_run
            .entry((&row.run, &row.task, row.chunk_execution.as_deref()))
            .or_default()
            .push(row);
    }
    let runs: Vec<RunSuccess> = by_run
        .values()
        .map(|episodes| {
            let first = episodes[0];
            let successes = episodes.iter().filter(|r| r.success).count();
            RunSuccess {
                run: first.run.clone(),
                pvr: first.pvr.clone(),
                task: first.task.clone(),
                augmentation: first.augmentation.clone(),
                policy: first.policy.clone(),
                chunk_execution: first.chunk_execution.clone(),
                seed: first.seed,
                episodes: episodes.len(),
                successes,
                success_rate: successes as f64 / episodes.len() as f64,
            }
        })
        .collect();
    type Condition<'a> = (&'a str, &'a str, &'a str, &'a str, Option<&'a str>);
    let mut by_condition: BTreeMap<Condition, Vec<f64>> = BTreeMap::new();
    for run in &runs {
        let condition = (
            run.pvr.as_str(),
            run.task.as_str(),
            run.policy.as_str(),
            run.augmentation.as_str(),
            run.chunk_execution.as_deref(),
        );
        by_condition
            .entry(condition)
            .or_default()
            .push(run.success_rate);
    }
    let conditions = by_condition
        .into_iter()
        .map(
            |((pvr, task, policy, augmentation, chunk_execution), rates)| {
                Ok(ConditionSuccess {
                    pvr: pvr.into(),
                    task: task.into(),
                    augmentation: augmentation.into(),
                    policy: policy.into(),
                    chunk_execution: chunk_execution.map(str::to_string),
                    seeds: rates.len(),
                    iqm_success: crate::stats::iqm(&rates)?,
                    mean_success: rates.iter().sum::<f64>() / rates.len() as f64,
                    min_success: rates.iter().copied().fold(f64::INFINITY, f64::min),
                    max_success: rates.iter().copied().fold(f64::NEG_INFINITY, f64::max),
                })
            },
        )
        .collect::<Result<_>>()?;
    Ok(Summary { runs, conditions })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(run: &str, seed: u64, episode_seed: u64, success: bool) -> EpisodeRow {
        EpisodeRow {
            run: run.into(),
            policy_sha256: "ab".into(),
            pvr: "pixels".into(),
            task: "drawer-open".into(),
            augmentation: "te".into(),
            seed,
            episode_seed,
            success,
            steps: if success { 40 } else { 175 },
            first_success_step: success.then_some(39),
            cache_key_hash: "k".into(),
            policy: mlp(),
            chunk_execution: None,
            seconds: BTreeMap::new(),
        }
    }

    #[test]
    fn summary_is_success_per_run_and_iqm_over_seeds() {
        // Four seeds with success 0, 1/2, 1/2, 1: IQM = mean of the middle two = 0.5.
        let mut rows = Vec::new();
        for (seed, successes) in [
            (0, [false, false]),
            (1, [true, false]),
            (2, [false, true]),
            (3, [true, true]),
        ] {
            for (episode, success) in successes.into_iter().enumerate() {
                rows.push(row(
                    &format!("runs/seed{seed}"),
                    seed,
                    1_000_000 + episode as u64,
                    success,
                ));
            }
        }
        let summary = summarize(&rows).unwrap();
        let rates: Vec<f64> = summary.runs.iter().map(|r| r.success_rate).collect();
        assert_eq!(rates, [0.0, 0.5, 0.5, 1.0]);
        assert_eq!(summary.conditions.len(), 1);
        let condition = &summary.conditions[0];
        assert_eq!(
            (
                condition.seeds,
                condition.iqm_success,
                condition.mean_success
            ),
            (4, 0.5, 0.5)
        );
        assert_eq!((condition.min_success, condition.max_success), (0.0, 1.0));
    }

    #[test]
    fn a_runs_ranges_write_logs_beside_its_own_and_all_are_read() {
        let run_log = "logs/pixels/drawer-open/none/seed0.jsonl";
        assert_eq!(part_log(run_log, 0), run_log);
        assert_eq!(
            part_log(run_log, 25),
            "logs/pixels/drawer-open/none/seed0.from-25.jsonl"
        );
        let out = tempfile::tempdir().unwrap();
        let dir = out.path().join("logs/pixels/drawer-open/none");
        std::fs::create_dir_all(&dir).unwrap();
        for name in [
            "seed0.from-25.jsonl",
            "seed0.from-10.jsonl",
            "seed01.jsonl",
            "seed1.jsonl",
        ] {
            std::fs::write(dir.join(name), "").unwrap();
        }
        // From any of the run's logs: its ranges', not another seed's (seed01, seed1).
        let expected = [
            "logs/pixels/drawer-open/none/seed0.from-10.jsonl",
            "logs/pixels/drawer-open/none/seed0.from-25.jsonl",
        ];
        assert_eq!(logs_of_run(out.path(), run_log), expected);
        assert_eq!(logs_of_run(out.path(), &part_log(run_log, 25)), expected);
        std::fs::write(dir.join("seed0.jsonl"), "").unwrap();
        std::fs::write(out.path().join(LOG_FILE), "").unwrap();
        assert_eq!(
            logs_of_run(out.path(), run_log).len(),
            4,
            "and the run's own and the shared one"
        );
    }

    #[test]
    fn the_log_ignores_a_cut_off_last_line_and_names_a_bad_one() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(LOG_FILE);
        let good = serde_json::to_string(&row("r", 0, 1, true)).unwrap();
        std::fs::write(&path, format!("{good}\n{{\"run\": \"r\", \"pol")).unwrap();
        assert_eq!(read_log(&path).unwrap(), vec![row("r", 0, 1, true)]);
        std::fs::write(&path, format!("{good}\nnot json\n")).unwrap();
        let error = read_log(&path).unwrap_err().to_string();
        assert!(
            error.contains("line 2") && error.contains(LOG_FILE),
            "{error}"
        );
    }
}
