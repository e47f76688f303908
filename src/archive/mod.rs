//! The demo archive: expert episodes as MCAP files, one per episode, laid out
//! as `<archive>/<task>/<split>/<seed>.mcap` (data/README.md, "Archive").
//!
//! [`Archive::open`] lists the episodes from the directory tree alone;
//! [`EpisodeSummary::read`] reads one file's metadata cheaply and
//! [`Episode::read`] every step with its frames.

mod episode;
pub mod identity;
mod meta;
pub mod provenance;
mod scan;
pub mod validate;

use std::path::{Path, PathBuf};

pub use episode::{Episode, EpisodeSummary, StepRecord, Truncation, STEP_TOPIC};
pub use meta::{EpisodeMeta, Outcome, EPISODE_RECORD, OUTCOME_RECORD, REQUIRED_EPISODE_KEYS};

use crate::{Error, Result};

/// File extension of a complete episode.
pub const EPISODE_EXTENSION: &str = "mcap";
/// Suffix of an episode still being written.
pub const PARTIAL_SUFFIX: &str = ".mcap.partial";

/// The recorder's seed ranges (python/collect/pvrkit_collect/archive.py):
/// train seeds count up from 0, test seeds from 1 000 000, so the two never meet.
pub const TRAIN_SEED_START: u64 = 0;
pub const TEST_SEED_START: u64 = 1_000_000;

/// The first `count` seeds of a split's range (`train` or `test`).
pub fn split_seeds(split: &str, count: u32) -> Option<Vec<u64>> {
    let start = match split {
        "train" => TRAIN_SEED_START,
        "test" => TEST_SEED_START,
        _ => return None,
    };
    Some((start..start + count as u64).collect())
}

/// One episode file, identified by where it lies in the archive.
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub struct EpisodeFile {
    pub task: String,
    pub split: String,
    pub seed: u64,
    pub path: PathBuf,
}

impl EpisodeFile {
    /// A stable identifier, unique within an archive: `task/split/seed`.
    pub fn id(&self) -> String {
        format!("{}/{}/{}", self.task, self.split, self.seed)
    }
}

/// An archive directory and the episode files found in it.
#[derive(Clone, Debug)]
pub struct Archive {
    pub root: PathBuf,
    /// Sorted by task, split, seed.
    pub episodes: Vec<EpisodeFile>,
    /// Files in episode folders that are not episodes (`.partial` and others).
    pub ignored: Vec<PathBuf>,
}

fn read_dir(path: &Path) -> Result<Vec<PathBuf>> {
    let entries = std::fs::read_dir(path).map_err(|source| Error::io(path, source))?;
    let mut paths = Vec::new();
    for entry in entries {
        paths.push(entry.map_err(|source| Error::io(path, source))?.path());
    }
    paths.sort();
    Ok(paths)
}

fn file_name(path: &Path) -> &str {
    path.file_name()
        .and_then(|name| name.to_str())
        .unwrap_or("")
}

impl Archive {
    /// Lists the episodes under `root`. Fails if `root` is missing or holds
    /// no episode at all.
    pub fn open(root: &Path) -> Result<Self> {
        if !root.is_dir() {
            return Err(Error::NotAnArchive {
                path: root.to_path_buf(),
                reason: "no such directory".into(),
            });
        }
        let mut episodes = Vec::new();
        let mut ignored = Vec::new();
        for task_dir in read_dir(root)?.into_iter().filter(|path| path.is_dir()) {
            for split_dir in read_dir(&task_dir)?.into_iter().filter(|p| p.is_dir()) {
                for path in read_dir(&split_dir)? {
                    let name = file_name(&path);
                    let seed = name
                        .strip_suffix(&format!(".{EPISODE_EXTENSION}"))
                        .and_then(|stem| stem.parse::<u64>().ok());
                    match seed {
                        Some(seed) if path.is_file() => episodes.push(EpisodeFile {
                            task: file_name(&task_dir).to_string(),
                            split: file_name(&split_dir).to_string(),
                            seed,
                            path,
                        }),
                        _ => ignored.push(path),
                    }
                }
            }
        }
        if episodes.is_empty() {
            return Err(Error::NotAnArchive {
                path: root.to_path_buf(),
                reason: "no <task>/<split>/<seed>.mcap episode files in it".into(),
            });
        }
        episodes.sort();
        Ok(Archive {
            root: root.to_path_buf(),
            episodes,
            ignored,
        })
    }

    /// The episodes of one task and split, in seed order.
    pub fn select<'a>(
        &'a self,
        task: &'a str,
        split: &'a str,
    ) -> impl Iterator<Item = &'a EpisodeFile> + 'a {
        self.episodes
            .iter()
            .filter(move |episode| episode.task == task && episode.split == split)
    }

    /// Task names, sorted.
    pub fn tasks(&self) -> Vec<String> {
        let mut tasks: Vec<String> = self.episodes.iter().map(|e| e.task.clone()).collect();
        tasks.dedup();
        tasks
    }
}
