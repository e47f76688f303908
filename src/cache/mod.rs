//! The feature cache: one Parquet dataset per cache key (data/README.md,
//! "Feature cache").
//!
//! A cache directory holds features of exactly one [`CacheKey`], described by
//! `_cache.json`, and one Parquet file per source episode at
//! `<task>/<split>/<seed>.parquet`. One file per episode makes every write
//! atomic (temp file + rename), re-runs incremental (each file records the
//! SHA-256 of the MCAP file it came from), sharding trivial and a killed run
//! harmless. pandas, polars, pyarrow and DuckDB read the directory as one
//! dataset (they skip names starting with `_` and `.`).

pub mod compare;
mod key;
mod lock;
pub mod store;
mod table;

use std::collections::HashMap;
use std::fs::File;
use std::ops::Range;
use std::path::{Path, PathBuf};

use arrow::array::{BooleanArray, StringArray, UInt32Array, UInt64Array};
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, Encoding, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use parquet::schema::types::ColumnPath;
use rayon::prelude::*;

pub use crate::digest::file_sha256;
pub use key::{store_dir, CacheKey, Rendering};
pub use lock::{is_lock_name, live_holder, remove_stale_under, WriterLock, LOCK_FILE};
pub use table::{schema, EpisodeRows, ACTION_DIM, PROPRIO_DIM};

use crate::atomic::write_atomically;
use crate::parquet_read;
use crate::{Error, Result};

/// The description of a cache directory.
pub const MANIFEST_FILE: &str = "_cache.json";

/// Where a report's numbers came from: every JSON report of a cache starts with it.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Provenance {
    pub cache: PathBuf,
    pub key_hash: String,
    /// The identity of the archive the features come from (absent for
    /// caches of archives without one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub archive_id: Option<String>,
    pub pvr: String,
    pub pvrkit_version: String,
}

impl Provenance {
    pub fn of(cache: &Cache) -> Self {
        Provenance {
            cache: cache.dir.clone(),
            key_hash: cache.manifest.key_hash.clone(),
            archive_id: cache.manifest.source_archive_id.clone(),
            pvr: cache.manifest.key.pvr.clone(),
            pvrkit_version: crate::VERSION.to_string(),
        }
    }
}

/// Parquet key-value metadata keys of every cache file.
pub mod meta_keys {
    pub const VERSION: &str = "pvrkit.version";
    pub const KEY_HASH: &str = "pvrkit.cache_key";
    pub const KEY: &str = "pvrkit.key";
    pub const SOURCE_EPISODE: &str = "pvrkit.source_episode";
    pub const SOURCE_SHA256: &str = "pvrkit.source_sha256";
    pub const SOURCE_TRUNCATED: &str = "pvrkit.source_truncated";
}

/// `_cache.json`.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Manifest {
    pub key: CacheKey,
    pub key_hash: String,
    pub feature_dim: usize,
    /// The archive: relative to the cache directory in the file
    /// (`stored_path`), resolved when read.
    pub source_archive: PathBuf,
    /// Where it was when the cache was made (a hint, `stored_path::resolve`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source_archive_hint: Option<PathBuf>,
    /// The source archive's identity (`archive::identity`); absent for
    /// caches of archives without one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source_archive_id: Option<String>,
    pub pvrkit_version: String,
}

/// Where a cache file's rows came from.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Source {
    pub sha256: String,
    pub truncated: bool,
}

/// A cache file found on disk, with what its footer says (data not read).
#[derive(Clone, Debug)]
pub struct StoredEpisode {
    pub task: String,
    pub split: String,
    pub seed: u64,
    pub path: PathBuf,
    pub source_sha256: Option<String>,
    pub rows: u64,
    pub bytes: u64,
}

/// Which rows to load.
#[derive(Clone, Debug, Default)]
pub struct Selection {
    /// `None`: every split.
    pub splits: Option<Vec<String>>,
    /// `None`: every task.
    pub tasks: Option<Vec<String>>,
}

impl Selection {
    pub fn split(split: &str) -> Self {
        Selection {
            splits: Some(vec![split.to_string()]),
            tasks: None,
        }
    }

    fn admits(&self, task: &str, split: &str) -> bool {
        let admits = |list: &Option<Vec<String>>, value: &str| {
            list.as_ref()
                .is_none_or(|list| list.iter().any(|item| item == value))
        };
        admits(&self.splits, split) && admits(&self.tasks, task)
    }
}

/// One episode's rows within [`Features`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct EpisodeSpan {
    pub id: String,
    pub task: String,
    pub split: String,
    pub seed: u64,
    pub rows: Range<usize>,
}

/// Loaded rows, ordered by task, split, seed and step whatever the order on disk.
#[derive(Clone, Debug, Default)]
pub struct Features {
    pub dim: usize,
    /// Row-major `rows × dim`.
    pub values: Vec<f32>,
    pub episodes: Vec<EpisodeSpan>,
    pub step: Vec<u32>,
    pub progress: Vec<f32>,
    pub proprio: Vec<[f32; PROPRIO_DIM]>,
    pub action: Vec<[f32; ACTION_DIM]>,
    pub success: Vec<bool>,
}

impl Features {
    pub fn rows(&self) -> usize {
        self.step.len()
    }

    /// The feature vector of row `row`.
    pub fn row(&self, row: usize) -> &[f32] {
        &self.values[row * self.dim..(row + 1) * self.dim]
    }

    /// The episodes whose expert succeeded at some step, and how many were
    /// left out (a failed demo's progress label reaches 1 without the task
    /// being done).
    pub fn successful_only(self) -> (Features, usize) {
        let mut kept = Features {
            dim: self.dim,
            ..Default::default()
        };
        let mut left_out = 0;
        for episode in &self.episodes {
            let rows = episode.rows.clone();
            if !self.success[rows.clone()].iter().any(|&s| s) {
                left_out += 1;
                continue;
            }
            let start = kept.rows();
            kept.values
                .extend_from_slice(&self.values[rows.start * self.dim..rows.end * self.dim]);
            kept.step.extend_from_slice(&self.step[rows.clone()]);
            kept.progress
                .extend_from_slice(&self.progress[rows.clone()]);
            kept.proprio.extend_from_slice(&self.proprio[rows.clone()]);
            kept.action.extend_from_slice(&self.action[rows.clone()]);
            kept.success.extend_from_slice(&self.success[rows]);
            kept.episodes.push(EpisodeSpan {
                rows: start..kept.rows(),
                ..episode.clone()
            });
        }
        (kept, left_out)
    }

    /// Distinct task names in order.
    pub fn tasks(&self) -> Vec<String> {
        let mut tasks: Vec<String> = self.episodes.iter().map(|e| e.task.clone()).collect();
        tasks.dedup();
        tasks
    }

    /// Bytes of feature values held.
    pub fn feature_bytes(&self) -> usize {
        self.values.len() * std::mem::size_of::<f32>()
    }
}

/// A cache directory of one key.
#[derive(Clone, Debug)]
pub struct Cache {
    pub dir: PathBuf,
    pub manifest: Manifest,
}

fn parquet_error(path: &Path) -> impl Fn(parquet::errors::ParquetError) -> Error + '_ {
    move |source| Error::Parquet {
        path: path.to_path_buf(),
        source,
    }
}

fn bad_cache(path: &Path, reason: impl Into<String>) -> Error {
    Error::BadCache {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

impl Cache {
    /// Opens an existing cache directory.
    pub fn open(dir: &Path) -> Result<Self> {
        let path = dir.join(MANIFEST_FILE);
        let text = std::fs::read_to_string(&path).map_err(|source| {
            if source.kind() == std::io::ErrorKind::NotFound {
                bad_cache(dir, format!("not a pvrkit feature cache (no {MANIFEST_FILE}); make one with `pvrkit encode`"))
            } else {
                Error::io(&path, source)
            }
        })?;
        let mut manifest: Manifest = serde_json::from_str(&text)
            .map_err(|error| bad_cache(&path, format!("does not parse: {error}")))?;
        manifest.source_archive = crate::stored_path::resolve(
            &manifest.source_archive,
            dir,
            manifest.source_archive_hint.as_deref(),
        );
        Ok(Cache {
            dir: dir.to_path_buf(),
            manifest,
        })
    }

    /// Opens the cache for `key`, creating the directory and its manifest if
    /// needed. A directory holding another key is refused.
    pub fn open_or_create(
        dir: &Path,
        key: &CacheKey,
        feature_dim: usize,
        source_archive: &Path,
        source_archive_id: Option<&str>,
    ) -> Result<Self> {
        crate::atomic::create_dir_all(dir)?;
        if dir.join(MANIFEST_FILE).exists() {
            let cache = Cache::open(dir)?;
            if cache.manifest.key != *key {
                return Err(Error::CacheKeyMismatch {
                    path: dir.to_path_buf(),
                    found: format!("{} {}", cache.manifest.key.pvr, cache.manifest.key_hash),
                    wanted: format!("{} {}", key.pvr, key.hash()),
                });
            }
            if let (Some(found), Some(wanted)) =
                (&cache.manifest.source_archive_id, source_archive_id)
            {
                if found != wanted {
                    return Err(bad_cache(
                        dir,
                        format!(
                            "holds features of archive {found} ({}), not of archive {wanted} \
                             ({}); use another --cache directory",
                            cache.manifest.source_archive.display(),
                            source_archive.display()
                        ),
                    ));
                }
            }
            return Ok(cache);
        }
        let manifest = Manifest {
            key: key.clone(),
            key_hash: key.hash(),
            feature_dim,
            source_archive: source_archive.to_path_buf(),
            source_archive_hint: None,
            source_archive_id: source_archive_id.map(str::to_string),
            pvrkit_version: crate::VERSION.to_string(),
        };
        // The archive as the file holds it: relative to the cache directory.
        let (stored, hint) = crate::stored_path::store(source_archive, dir);
        let on_disk = Manifest {
            source_archive: stored,
            source_archive_hint: Some(hint),
            ..manifest.clone()
        };
        let text = serde_json::to_string_pretty(&on_disk)
            .map_err(|error| bad_cache(dir, error.to_string()))?;
        write_atomically(&dir.join(MANIFEST_FILE), (text + "\n").as_bytes())?;
        Ok(Cache {
            dir: dir.to_path_buf(),
            manifest,
        })
    }

    pub fn episode_path(&self, task: &str, split: &str, seed: u64) -> PathBuf {
        self.dir
            .join(task)
            .join(split)
            .join(format!("{seed}.parquet"))
    }

    /// The episode files present, sorted by task, split, seed (footers only).
    pub fn stored(&self) -> Result<Vec<StoredEpisode>> {
        let mut found = Vec::new();
        for task_dir in sorted_dirs(&self.dir)? {
            for split_dir in sorted_dirs(&task_dir)? {
                let entries = std::fs::read_dir(&split_dir)
                    .map_err(|source| Error::io(&split_dir, source))?;
                for entry in entries {
                    let path = entry
                        .map_err(|source| Error::io(&split_dir, source))?
                        .path();
                    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
                    let Some(seed) = name
                        .strip_suffix(".parquet")
                        .and_then(|stem| stem.parse::<u64>().ok())
                    else {
                        continue;
                    };
                    found.push((file_name(&task_dir), file_name(&split_dir), seed, path));
                }
            }
        }
        found.sort();
        found
            .into_iter()
            .map(|(task, split, seed, path)| {
                let file = File::open(&path).map_err(|source| Error::io(&path, source))?;
                let bytes = file.metadata().map(|m| m.len()).unwrap_or(0);
                let builder = parquet_read::open(file).map_err(parquet_error(&path))?;
                let metadata = builder.metadata().file_metadata();
                let value = |key: &str| {
                    metadata.key_value_metadata().and_then(|pairs| {
                        pairs
                            .iter()
                            .find(|pair| pair.key == key)
                            .and_then(|pair| pair.value.clone())
                    })
                };
                Ok(StoredEpisode {
                    task,
                    split,
                    seed,
                    source_sha256: value(meta_keys::SOURCE_SHA256),
                    rows: metadata.num_rows() as u64,
                    bytes,
                    path,
                })
            })
            .collect()
    }

    /// Writes one episode's rows atomically (replacing an older version).
    /// Returns the bytes written.
    pub fn write_episode(&self, rows: &EpisodeRows, source: &Source) -> Result<u64> {
        let path = self.episode_path(&rows.task, &rows.split, rows.seed);
        if rows.dim != self.manifest.feature_dim {
            return Err(bad_cache(
                &path,
                format!(
                    "features are {}-d, the cache holds {}-d",
                    rows.dim, self.manifest.feature_dim
                ),
            ));
        }
        let dir = path.parent().unwrap_or(&self.dir);
        crate::atomic::create_dir_all(dir)?;
        let batch = rows.to_record_batch().map_err(|source| Error::Arrow {
            path: path.clone(),
            source,
        })?;
        let key_json = serde_json::to_string(&self.manifest.key).unwrap_or_default();
        let metadata = vec![
            KeyValue::new(meta_keys::VERSION.into(), crate::VERSION.to_string()),
            KeyValue::new(meta_keys::KEY_HASH.into(), self.manifest.key_hash.clone()),
            KeyValue::new(meta_keys::KEY.into(), key_json),
            KeyValue::new(meta_keys::SOURCE_EPISODE.into(), rows.episode_id.clone()),
            KeyValue::new(meta_keys::SOURCE_SHA256.into(), source.sha256.clone()),
            KeyValue::new(
                meta_keys::SOURCE_TRUNCATED.into(),
                source.truncated.to_string(),
            ),
        ];
        let feature_values = ColumnPath::new(vec!["feature".into(), "list".into(), "item".into()]);
        let properties = WriterProperties::builder()
            .set_compression(Compression::ZSTD(
                ZstdLevel::try_new(3).map_err(parquet_error(&path))?,
            ))
            // Float features compress far better split by byte than dictionary-encoded.
            .set_column_dictionary_enabled(feature_values.clone(), false)
            .set_column_encoding(feature_values, Encoding::BYTE_STREAM_SPLIT)
            .set_key_value_metadata(Some(metadata))
            .build();
        let mut buffer = Vec::new();
        let mut writer = ArrowWriter::try_new(&mut buffer, batch.schema(), Some(properties))
            .map_err(parquet_error(&path))?;
        writer.write(&batch).map_err(parquet_error(&path))?;
        writer.close().map_err(parquet_error(&path))?;
        write_atomically(&path, &buffer)?;
        Ok(buffer.len() as u64)
    }

    /// Loads the selected rows (files read in parallel).
    pub fn load(&self, selection: &Selection) -> Result<Features> {
        let stored: Vec<StoredEpisode> = self
            .stored()?
            .into_iter()
            .filter(|episode| selection.admits(&episode.task, &episode.split))
            .collect();
        let episodes: Vec<EpisodeRows> = stored
            .par_iter()
            .map(|episode| read_episode_file(&episode.path))
            .collect::<Result<_>>()?;
        let mut features = Features {
            dim: self.manifest.feature_dim,
            ..Default::default()
        };
        let total_rows: usize = episodes.iter().map(EpisodeRows::len).sum();
        features.values.reserve_exact(total_rows * features.dim);
        for (rows, file) in episodes.into_iter().zip(&stored) {
            if rows.dim != features.dim {
                return Err(bad_cache(
                    &file.path,
                    format!("{}-d features in a {}-d cache", rows.dim, features.dim),
                ));
            }
            let start = features.rows();
            for n in 0..rows.len() {
                features.step.push(n as u32);
                features.progress.push(rows.progress(n));
            }
            features.values.extend_from_slice(&rows.features);
            features.proprio.extend_from_slice(&rows.proprio);
            features.action.extend_from_slice(&rows.action);
            features.success.extend_from_slice(&rows.success);
            features.episodes.push(EpisodeSpan {
                id: rows.episode_id,
                task: rows.task,
                split: rows.split,
                seed: rows.seed,
                rows: start..features.rows(),
            });
        }
        Ok(features)
    }
}

fn file_name(path: &Path) -> String {
    path.file_name()
        .and_then(|name| name.to_str())
        .unwrap_or("")
        .to_string()
}

fn sorted_dirs(dir: &Path) -> Result<Vec<PathBuf>> {
    let entries = std::fs::read_dir(dir).map_err(|source| Error::io(dir, source))?;
    let mut dirs = Vec::new();
    for entry in entries {
        let path = entry.map_err(|source| Error::io(dir, source))?.path();
        let hidden = file_name(&path).starts_with(['.', '_']);
        if path.is_dir() && !hidden {
            dirs.push(path);
        }
    }
    dirs.sort();
    Ok(dirs)
}

/// Reads one cache file back into [`EpisodeRows`], rows sorted by step, with
/// every invariant checked (consecutive steps, one episode, finite features).
pub fn read_episode_file(path: &Path) -> Result<EpisodeRows> {
    let file = File::open(path).map_err(|source| Error::io(path, source))?;
    let builder = parquet_read::open(file).map_err(parquet_error(path))?;
    // Collected up to the first error: after one, the reader may yield errors forever.
    let batches = parquet_read::guarded(|| {
        builder
            .build()
            .map(|reader| reader.collect::<std::result::Result<Vec<_>, _>>())
    })
    .and_then(|built| built)
    .map_err(parquet_error(path))?
    .map_err(|source| Error::Arrow {
        path: path.to_path_buf(),
        source,
    })?;
    let bad = |reason: String| bad_cache(path, reason);
    let mut rows: Vec<(
        u32,
        [f32; PROPRIO_DIM],
        [f32; ACTION_DIM],
        bool,
        Range<usize>,
    )> = Vec::new();
    let mut values = Vec::new();
    let mut identity: Option<(String, String, String, u64, u32)> = None;
    let mut dim = 0;
    for batch in batches {
        let text =
            |name: &str| -> Result<&StringArray> { table::column(&batch, name).map_err(&bad) };
        let (ids, tasks, splits) = (text("episode_id")?, text("task")?, text("split")?);
        let seeds: &UInt64Array = table::column(&batch, "seed").map_err(&bad)?;
        let steps: &UInt32Array = table::column(&batch, "step").map_err(&bad)?;
        let lengths: &UInt32Array = table::column(&batch, "episode_length").map_err(&bad)?;
        let success: &BooleanArray = table::column(&batch, "success").map_err(&bad)?;
        let (proprio, proprio_width) = table::float_list_column(&batch, "proprio").map_err(&bad)?;
        let (action, action_width) = table::float_list_column(&batch, "action").map_err(&bad)?;
        let (feature, width) = table::float_list_column(&batch, "feature").map_err(&bad)?;
        if proprio_width != PROPRIO_DIM || action_width != ACTION_DIM {
            return Err(bad(format!(
                "proprio/action are {proprio_width}/{action_width} wide, expected {PROPRIO_DIM}/{ACTION_DIM}"
            )));
        }
        dim = width;
        for row in 0..batch.num_rows() {
            let this = (
                ids.value(row).to_string(),
                tasks.value(row).to_string(),
                splits.value(row).to_string(),
                seeds.value(row),
                lengths.value(row),
            );
            match &identity {
                None => identity = Some(this),
                Some(first) if *first != this => {
                    return Err(bad(format!(
                        "rows of two episodes in one file ({} and {})",
                        first.0, this.0
                    )))
                }
                Some(_) => {}
            }
            let start = values.len() + row * width;
            let mut p = [0.0; PROPRIO_DIM];
            p.copy_from_slice(&proprio[row * PROPRIO_DIM..(row + 1) * PROPRIO_DIM]);
            let mut a = [0.0; ACTION_DIM];
            a.copy_from_slice(&action[row * ACTION_DIM..(row + 1) * ACTION_DIM]);
            rows.push((
                steps.value(row),
                p,
                a,
                success.value(row),
                start..start + width,
            ));
        }
        values.extend_from_slice(&feature[..batch.num_rows() * width]);
    }
    let Some((episode_id, task, split, seed, length)) = identity else {
        return Err(bad("holds no rows".into()));
    };
    let in_order = rows.iter().enumerate().all(|(n, row)| row.0 as usize == n);
    if !in_order {
        rows.sort_by_key(|row| row.0);
    }
    if rows.len() != length as usize || rows.iter().enumerate().any(|(n, row)| row.0 as usize != n)
    {
        return Err(bad(format!(
            "episode {episode_id}: steps are not 0..{length} without gaps ({} rows)",
            rows.len()
        )));
    }
    let features = if in_order {
        values
    } else {
        rows.iter()
            .flat_map(|row| values[row.4.clone()].iter().copied())
            .collect()
    };
    if let Some(position) = features.iter().position(|value| !value.is_finite()) {
        return Err(Error::NonFiniteFeature {
            episode: format!("{episode_id} ({})", path.display()),
            step: position / dim.max(1),
            index: position % dim.max(1),
        });
    }
    let episode = EpisodeRows {
        episode_id,
        task,
        split,
        seed,
        proprio: rows.iter().map(|row| row.1).collect(),
        action: rows.iter().map(|row| row.2).collect(),
        success: rows.iter().map(|row| row.3).collect(),
        features,
        dim,
    };
    Ok(episode)
}

/// Groups stored episodes by id, for incremental encoding.
pub fn stored_by_id(stored: &[StoredEpisode]) -> HashMap<String, &StoredEpisode> {
    stored
        .iter()
        .map(|episode| {
            (
                format!("{}/{}/{}", episode.task, episode.split, episode.seed),
                episode,
            )
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn rows(
        task: &str,
        split: &str,
        seed: u64,
        length: usize,
        dim: usize,
    ) -> EpisodeRows {
        EpisodeRows {
            episode_id: format!("{task}/{split}/{seed}"),
            task: task.into(),
            split: split.into(),
            seed,
            proprio: (0..length).map(|n| [n as f32, 1.0, 2.0, 3.0]).collect(),
            action: (0..length)
                .map(|n| [0.1, -0.1, n as f32 / 100.0, 0.0])
                .collect(),
            success: (0..length).map(|n| n + 1 == length).collect(),
            features: (0..length * dim).map(|i| (i as f32 * 0.37).sin()).collect(),
            dim,
        }
    }

    fn key() -> CacheKey {
        CacheKey {
            pvr: "pixels".into(),
            weights_sha256: None,
            preprocessing: serde_json::json!({}),
            camera: "corner".into(),
            image_size: (64, 64),
            render_quality: "default".into(),
        }
    }

    fn source() -> Source {
        Source {
            sha256: "00".into(),
            truncated: false,
        }
    }

    #[test]
    fn episodes_round_trip_and_load_in_order() {
        let dir = tempfile::tempdir().unwrap();
        let cache =
            Cache::open_or_create(dir.path(), &key(), 5, Path::new("archive"), None).unwrap();
        let written = [
            rows("b", "train", 2, 7, 5),
            rows("a", "test", 9, 3, 5),
            rows("a", "train", 1, 4, 5),
        ];
        for episode in &written {
            cache.write_episode(episode, &source()).unwrap();
        }
        let back = read_episode_file(&cache.episode_path("b", "train", 2)).unwrap();
        assert_eq!(back, written[0]);

        let features = Cache::open(dir.path())
            .unwrap()
            .load(&Selection::split("train"))
            .unwrap();
        let ids: Vec<_> = features.episodes.iter().map(|e| e.id.as_str()).collect();
        assert_eq!(ids, ["a/train/1", "b/train/2"]);
        assert_eq!(features.rows(), 11);
        assert_eq!(features.row(4), &written[0].features[..5]);
        assert_eq!(features.progress[4..11].first(), Some(&0.0));
        assert_eq!(features.progress[10], 1.0);
    }

    #[test]
    fn rows_stored_out_of_order_load_in_step_order() {
        let dir = tempfile::tempdir().unwrap();
        let cache = Cache::open_or_create(dir.path(), &key(), 4, Path::new("a"), None).unwrap();
        let episode = rows("t", "train", 3, 6, 4);
        cache.write_episode(&episode, &source()).unwrap();
        // Rewrite the file with its rows reversed, as another tool might.
        let path = cache.episode_path("t", "train", 3);
        let batch = episode.to_record_batch().unwrap();
        let reversed = arrow::array::UInt32Array::from_iter_values((0..6).rev());
        let columns = batch
            .columns()
            .iter()
            .map(|c| arrow::compute::take(c, &reversed, None).unwrap())
            .collect();
        let shuffled = arrow::array::RecordBatch::try_new(batch.schema(), columns).unwrap();
        let file = File::create(&path).unwrap();
        let mut writer = ArrowWriter::try_new(file, shuffled.schema(), None).unwrap();
        writer.write(&shuffled).unwrap();
        writer.close().unwrap();
        assert_eq!(read_episode_file(&path).unwrap(), episode);
    }

    #[test]
    fn a_cache_of_another_key_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        Cache::open_or_create(dir.path(), &key(), 5, Path::new("a"), None).unwrap();
        let mut other = key();
        other.pvr = "random-resnet18".into();
        let error =
            Cache::open_or_create(dir.path(), &other, 512, Path::new("a"), None).unwrap_err();
        assert!(matches!(error, Error::CacheKeyMismatch { .. }), "{error}");
    }

    #[test]
    fn only_episodes_whose_expert_succeeded_are_kept() {
        let mut features = Features {
            dim: 2,
            ..Default::default()
        };
        for (index, success) in [
            [false, false, false],
            [false, true, true],
            [false, false, false],
        ]
        .iter()
        .enumerate()
        {
            let start = features.rows();
            for (n, &s) in success.iter().enumerate() {
                features.values.extend([index as f32, n as f32]);
                features.step.push(n as u32);
                features.progress.push(n as f32 / 2.0);
                features.proprio.push([0.0; PROPRIO_DIM]);
                features.action.push([0.0; ACTION_DIM]);
                features.success.push(s);
            }
            features.episodes.push(EpisodeSpan {
                id: format!("t/test/{index}"),
                task: "t".into(),
                split: "test".into(),
                seed: index as u64,
                rows: start..features.rows(),
            });
        }
        let (kept, left_out) = features.successful_only();
        assert_eq!(left_out, 2);
        assert_eq!(kept.episodes.len(), 1);
        assert_eq!(kept.episodes[0].id, "t/test/1");
        assert_eq!(kept.episodes[0].rows, 0..3);
        assert_eq!(kept.values, [1.0, 0.0, 1.0, 1.0, 1.0, 2.0]);
        assert_eq!(kept.success, [false, true, true]);
    }

    #[test]
    fn a_cache_of_another_archive_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let archive = |id| Some(id);
        Cache::open_or_create(
            dir.path(),
            &key(),
            5,
            Path::new("a"),
            archive("0123456789abcdef"),
        )
        .unwrap();
        let again = Cache::open_or_create(
            dir.path(),
            &key(),
            5,
            Path::new("b"),
            archive("0123456789abcdef"),
        );
        assert!(again.is_ok(), "the same archive, moved");
        let error = Cache::open_or_create(
            dir.path(),
            &key(),
            5,
            Path::new("c"),
            archive("fedcba9876543210"),
        )
        .unwrap_err()
        .to_string();
        assert!(error.contains("not of archive fedcba9876543210"), "{error}");
    }

    #[test]
    fn non_finite_features_are_an_error_naming_episode_and_step() {
        let dir = tempfile::tempdir().unwrap();
        let cache = Cache::open_or_create(dir.path(), &key(), 3, Path::new("a"), None).unwrap();
        let mut episode = rows("t", "train", 0, 4, 3);
        episode.features[2 * 3 + 1] = f32::NAN;
        cache.write_episode(&episode, &source()).unwrap();
        let error = cache.load(&Selection::default()).unwrap_err().to_string();
        assert!(
            error.contains("t/train/0") && error.contains("step 2"),
            "{error}"
        );
    }
}
