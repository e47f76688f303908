//! Reading a study's results directory (the layout in `report`'s module
//! docs). What is missing becomes a note, not an error: a report of a study
//! half done is still a report. Files that are present but unreadable are
//! errors, naming the file.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use crate::augment::Augmentation;
use crate::cache::Cache;
use crate::evaluate::episodes::EpisodeRow;
use crate::policy::train::{RunInfo, RUN_FILE};
use crate::study::layout::{
    Layout, ARCHIVE_DIR, CACHE_DIR, ENCODE_TIMING_DIR, EVAL_DIR, METRICS_DIR, PROBE_DIR, RUNS_DIR,
};
use crate::{Error, Result};

/// The evaluation episodes file, relative to the results directory.
pub use crate::study::layout::EVAL_FILE;

/// The parts of `pvrkit metrics --json` the report uses.
#[derive(Clone, Debug, serde::Deserialize)]
pub struct MetricsFile {
    pub cache: PathBuf,
    pub key_hash: String,
    pub pvr: String,
    pub pvrkit_version: String,
    pub split: String,
    pub augment: Augmentation,
    pub only_augmentation: bool,
    pub short_range: f64,
    pub long_range: f64,
    pub episodes: usize,
}

/// The parts of `pvrkit probe --json` the report uses.
#[derive(Clone, Debug, serde::Deserialize)]
pub struct ProbeFile {
    pub cache: PathBuf,
    pub key_hash: String,
    pub pvr: String,
    pub pvrkit_version: String,
    pub test_split: String,
    /// Test MSE averaged over tasks, mean over seeds.
    pub mean: f64,
    pub std: f64,
    pub constant: f64,
}

/// A finished training run (a seed directory with its run.json).
#[derive(Clone, Debug)]
pub struct Run {
    pub dir: PathBuf,
    pub info: RunInfo,
}

/// Everything found in a results directory.
pub struct Results {
    pub dir: PathBuf,
    /// The study's archive (`study.json`'s, else `archive/`), if present.
    pub archive: Option<PathBuf>,
    /// Its identity (`_archive.json`), if it has one.
    pub archive_id: Option<String>,
    /// The simulator suite of its episodes (MetaWorld where there is no archive to say).
    pub suite: crate::suite::Suite,
    /// `eval/episodes.parquet`, if present.
    pub eval: Option<Vec<EpisodeRow>>,
    /// By PVR id: the metrics of its own features.
    pub metrics: BTreeMap<String, (PathBuf, MetricsFile)>,
    /// The metrics with an augmentation appended, or of an augmentation
    /// alone (`<pvr>+<augmentation>.json`, `<augmentation>-alone.json`).
    pub augmented_metrics: Vec<(PathBuf, MetricsFile)>,
    pub probe: BTreeMap<String, (PathBuf, ProbeFile)>,
    pub caches: BTreeMap<String, Cache>,
    pub runs: Vec<Run>,
    /// `timing/encode/<pvr>.json`: the inference time of the run that encoded each cache.
    pub encode_timing: BTreeMap<String, (PathBuf, crate::encode::EncodeTiming)>,
    /// What was missing or skipped.
    pub notes: Vec<String>,
}

impl Results {
    /// Every PVR any part of the results mentions, sorted.
    pub fn pvrs(&self) -> Vec<String> {
        let mut all: BTreeSet<String> = BTreeSet::new();
        all.extend(self.metrics.keys().cloned());
        all.extend(self.probe.keys().cloned());
        all.extend(self.caches.keys().cloned());
        all.extend(self.runs.iter().map(|run| run.info.pvr.clone()));
        if let Some(eval) = &self.eval {
            all.extend(eval.iter().map(|e| e.pvr.clone()));
        }
        all.into_iter().collect()
    }

    /// `path` relative to the results directory where it lies inside it.
    pub fn show(&self, path: &Path) -> String {
        let absolute_dir = std::path::absolute(&self.dir).unwrap_or_default();
        path.strip_prefix(&self.dir)
            .or_else(|_| path.strip_prefix(&absolute_dir))
            .unwrap_or(path)
            .display()
            .to_string()
    }
}

/// The suite the first episode of `archive` names (MetaWorld if none can be read).
fn archive_suite(archive: &Path) -> crate::suite::Suite {
    crate::archive::Archive::open(archive)
        .ok()
        .and_then(|archive| {
            let first = archive.episodes.first()?;
            let meta = crate::archive::EpisodeSummary::read(&first.path).ok()?.meta;
            crate::suite::Suite::of_metadata(&meta)
        })
        .unwrap_or_default()
}

/// Reads the results directory `dir`.
pub fn load(dir: &Path) -> Result<Results> {
    if !dir.is_dir() {
        return Err(Error::InvalidArgument(format!(
            "{}: no such results directory",
            dir.display()
        )));
    }
    let parts = [
        ARCHIVE_DIR,
        CACHE_DIR,
        METRICS_DIR,
        PROBE_DIR,
        RUNS_DIR,
        EVAL_DIR,
    ];
    if !parts.iter().any(|part| dir.join(part).exists()) {
        return Err(Error::InvalidArgument(format!(
            "{}: not a study's results directory (it has none of {})",
            dir.display(),
            parts.map(|p| format!("{p}/")).join(", ")
        )));
    }
    let mut results = Results {
        dir: dir.to_path_buf(),
        archive: None,
        archive_id: None,
        suite: crate::suite::Suite::default(),
        eval: None,
        metrics: BTreeMap::new(),
        augmented_metrics: Vec::new(),
        probe: BTreeMap::new(),
        caches: BTreeMap::new(),
        runs: Vec::new(),
        encode_timing: BTreeMap::new(),
        notes: Vec::new(),
    };
    // A study's archive may lie outside its directory (a shared one).
    let layout = Layout::new(dir);
    let inside = layout.archive_dir();
    let absolute = |path: &Path| {
        std::path::absolute(path)
            .ok()
            .map(|p| crate::stored_path::normalize(&p))
    };
    let archive = match crate::study::StudyRecord::read(dir)? {
        Some(record) if absolute(&inside) != absolute(&record.archive) => record.archive,
        _ => inside,
    };
    results.archive = Some(archive).filter(|a| a.is_dir());
    if let Some(archive) = &results.archive {
        results.archive_id = crate::archive::identity::read(archive)?.map(|i| i.id);
        results.suite = archive_suite(archive);
    }
    let eval = layout.eval_file();
    if eval.is_file() {
        results.eval = Some(crate::evaluate::episodes::read_episodes(&eval)?);
    } else {
        results.notes.push(format!(
            "no {EVAL_FILE} (run `pvrkit evaluate`): success, gains, tests and correlations are left out"
        ));
    }
    let (plain, augmented): (Vec<_>, Vec<_>) =
        read_json_dir::<MetricsFile>(&layout.metrics_dir(), METRICS_DIR, &mut results.notes)?
            .into_iter()
            .partition(|(_, m)| m.augment == Augmentation::None && !m.only_augmentation);
    results.metrics = by_pvr(plain, METRICS_DIR, &mut results.notes);
    results.augmented_metrics = augmented;
    let probe = read_json_dir(&layout.probe_dir(), PROBE_DIR, &mut results.notes)?;
    results.probe = by_pvr(probe, PROBE_DIR, &mut results.notes);
    read_caches(&mut results)?;
    read_runs(&mut results)?;
    let timing = layout.encode_timing_dir();
    if timing.is_dir() {
        let files: Vec<(PathBuf, crate::encode::EncodeTiming)> =
            read_json_dir(&timing, "encode", &mut results.notes)?;
        // A sharded encode leaves a file per shard (`<pvr>.shard-K-of-N.json`):
        // one T_p over all of them, filed under the first.
        let mut joined: Vec<(PathBuf, crate::encode::EncodeTiming)> = Vec::new();
        for (path, timing) in files {
            let shard_of_pvr = path
                .file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|name| name.starts_with(&format!("{}.shard-", timing.pvr)));
            match joined.iter_mut().find(|(_, t)| t.pvr == timing.pvr) {
                Some((_, seen)) if shard_of_pvr => seen.add_shard(&timing),
                _ if shard_of_pvr => {
                    let whole = path.with_file_name(format!("{}.json", timing.pvr));
                    joined.push((whole, timing));
                }
                _ => joined.push((path, timing)),
            }
        }
        results.encode_timing = by_pvr(joined, ENCODE_TIMING_DIR, &mut results.notes);
    }
    Ok(results)
}

/// `<dir>/*.json` files of one kind, in name order.
fn read_json_dir<T: serde::de::DeserializeOwned>(
    dir: &Path,
    what: &str,
    notes: &mut Vec<String>,
) -> Result<Vec<(PathBuf, T)>> {
    let mut found = Vec::new();
    if !dir.is_dir() {
        notes.push(format!(
            "no {what}/ directory (run `pvrkit {what} --json {what}/<pvr>.json`)"
        ));
        return Ok(found);
    }
    for path in sorted_entries(dir)? {
        if path.extension().and_then(|e| e.to_str()) != Some("json") {
            continue;
        }
        let text = std::fs::read_to_string(&path).map_err(|source| Error::io(&path, source))?;
        let value: T = serde_json::from_str(&text).map_err(|error| Error::BadTable {
            path: path.clone(),
            reason: format!("not a `pvrkit {what} --json` report: {error}"),
        })?;
        found.push((path, value));
    }
    Ok(found)
}

/// `<pvr>.json` files by the PVR they name (a file named otherwise is noted).
fn by_pvr<T: HasPvr>(
    files: Vec<(PathBuf, T)>,
    what: &str,
    notes: &mut Vec<String>,
) -> BTreeMap<String, (PathBuf, T)> {
    let mut found = BTreeMap::new();
    for (path, value) in files {
        let pvr = value.pvr().to_string();
        let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("");
        if stem != pvr {
            notes.push(format!(
                "{what}/{stem}.json holds the numbers of PVR {pvr}; filed under {pvr}"
            ));
        }
        found.insert(pvr, (path, value));
    }
    found
}

trait HasPvr {
    fn pvr(&self) -> &str;
}
impl HasPvr for MetricsFile {
    fn pvr(&self) -> &str {
        &self.pvr
    }
}
impl HasPvr for crate::encode::EncodeTiming {
    fn pvr(&self) -> &str {
        &self.pvr
    }
}
impl HasPvr for ProbeFile {
    fn pvr(&self) -> &str {
        &self.pvr
    }
}

fn sorted_entries(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut entries = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|source| Error::io(dir, source))? {
        let path = entry.map_err(|source| Error::io(dir, source))?.path();
        let hidden = path
            .file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| n.starts_with(['.', '_']));
        if !hidden {
            entries.push(path);
        }
    }
    entries.sort();
    Ok(entries)
}

fn read_caches(results: &mut Results) -> Result<()> {
    // A study names its caches (they may lie in a store it shares).
    if let Some(record) = crate::study::StudyRecord::read(&results.dir)? {
        for (pvr, dir) in &record.caches {
            match Cache::open(dir) {
                Ok(cache) => {
                    results.caches.insert(cache.manifest.key.pvr.clone(), cache);
                }
                Err(error) => results.notes.push(format!("{pvr}: skipped {error}")),
            }
        }
        return Ok(());
    }
    let dir = Layout::new(&results.dir).cache_dir();
    if !dir.is_dir() {
        results.notes.push(
            "no cache/ directory: the PCA figure and the caches' keys are left out".to_string(),
        );
        return Ok(());
    }
    for path in sorted_entries(&dir)? {
        if !path.is_dir() {
            continue;
        }
        match Cache::open(&path) {
            Ok(cache) => {
                results.caches.insert(cache.manifest.key.pvr.clone(), cache);
            }
            // A stray directory should not stop the report; say why it was skipped.
            Err(error) => results.notes.push(format!("skipped {error}")),
        }
    }
    Ok(())
}

/// `runs/<pvr>/<task>/<augmentation>/seed<k>/run.json`.
fn read_runs(results: &mut Results) -> Result<()> {
    let dir = Layout::new(&results.dir).runs_dir();
    if !dir.is_dir() {
        results
            .notes
            .push("no runs/ directory: the training runs are not listed".to_string());
        return Ok(());
    }
    let mut unfinished = 0;
    for pvr in sorted_entries(&dir)? {
        for task in sorted_dirs(&pvr)? {
            for augmentation in sorted_dirs(&task)? {
                for seed in sorted_dirs(&augmentation)? {
                    let path = seed.join(RUN_FILE);
                    if !path.is_file() {
                        unfinished += 1;
                        continue;
                    }
                    let text = std::fs::read_to_string(&path)
                        .map_err(|source| Error::io(&path, source))?;
                    let info: RunInfo =
                        serde_json::from_str(&text).map_err(|error| Error::BadRun {
                            path: path.clone(),
                            reason: format!("does not parse as a run.json: {error}"),
                        })?;
                    results.runs.push(Run { dir: seed, info });
                }
            }
        }
    }
    if unfinished > 0 {
        results.notes.push(format!(
            "{unfinished} run director{} under runs/ without {RUN_FILE} (unfinished) skipped",
            if unfinished == 1 { "y" } else { "ies" }
        ));
    }
    Ok(())
}

fn sorted_dirs(dir: &Path) -> Result<Vec<PathBuf>> {
    if !dir.is_dir() {
        return Ok(Vec::new());
    }
    Ok(sorted_entries(dir)?
        .into_iter()
        .filter(|p| p.is_dir())
        .collect())
}
