//! Where a study's outputs lie under its output directory. Every stage of a
//! study, `study status` and `pvrkit report` read the layout from here.
//!
//! ```text
//! OUT/archive/ (or [archive] path)              pvrkit record
//! OUT/cache/<pvr>-<id>/ (or [cache] root)       pvrkit encode
//! OUT/metrics/<pvr>.json, OUT/probe/<pvr>.json  pvrkit metrics, pvrkit probe
//! OUT/timing/encode/<pvr>.json                  the encode run's inference time
//! OUT/timing/items/<item id>.json               each work item's wall and CPU time
//! OUT/runs/<pvr>/<task>/<augmentation>/seed<k>/ pvrkit train (the MLP)
//! OUT/runs/<pvr>/<t1+t2…>/ct-<augmentation>/seed<k>/  pvrkit train --policy ct ([ct])
//! OUT/eval/                                     pvrkit evaluate
//! OUT/report/, OUT/inspect/                     pvrkit report, pvrkit inspect
//! OUT/study.json, OUT/.study.lock, OUT/.study-stage   the run itself
//! ```

use std::path::{Path, PathBuf};

pub const ARCHIVE_DIR: &str = "archive";
pub const CACHE_DIR: &str = "cache";
pub const METRICS_DIR: &str = "metrics";
pub const PROBE_DIR: &str = "probe";
/// Where a study keeps its encode runs' inference times.
pub const ENCODE_TIMING_DIR: &str = "timing/encode";
/// Where `study run` records what each piece of work cost (`study::timing`).
pub const ITEM_TIMING_DIR: &str = "timing/items";
pub const RUNS_DIR: &str = "runs";
pub const EVAL_DIR: &str = "eval";
/// The evaluation's episodes (`evaluate::episodes::EPISODES_FILE` in [`EVAL_DIR`]).
pub const EVAL_FILE: &str = "eval/episodes.parquet";
pub const REPORT_DIR: &str = "report";
pub const INSPECT_DIR: &str = "inspect";
/// The study as `study run` last ran it, with where its archive and caches are.
pub const STUDY_FILE: &str = "study.json";
/// The lock a running `pvrkit study run` holds in the output directory, and
/// the file naming the stage it is at.
pub const LOCK_FILE: &str = ".study.lock";
pub const STAGE_FILE: &str = ".study-stage";

/// The paths of a study's output directory.
#[derive(Clone, Copy, Debug)]
pub struct Layout<'a> {
    pub out: &'a Path,
}

impl<'a> Layout<'a> {
    pub fn new(out: &'a Path) -> Self {
        Layout { out }
    }

    pub fn archive_dir(&self) -> PathBuf {
        self.out.join(ARCHIVE_DIR)
    }

    pub fn cache_dir(&self) -> PathBuf {
        self.out.join(CACHE_DIR)
    }

    pub fn metrics_dir(&self) -> PathBuf {
        self.out.join(METRICS_DIR)
    }

    /// `OUT/metrics/<name>.json` (`study::metrics_name` names a file).
    pub fn metrics_file(&self, name: &str) -> PathBuf {
        self.metrics_dir().join(format!("{name}.json"))
    }

    pub fn probe_dir(&self) -> PathBuf {
        self.out.join(PROBE_DIR)
    }

    pub fn probe_file(&self, pvr: &str) -> PathBuf {
        self.probe_dir().join(format!("{pvr}.json"))
    }

    pub fn encode_timing_dir(&self) -> PathBuf {
        self.out.join(ENCODE_TIMING_DIR)
    }

    /// The cost record of a call that ran the item `id` (first of those it ran).
    pub fn item_timing_file(&self, id: &str) -> PathBuf {
        self.out.join(ITEM_TIMING_DIR).join(format!("{id}.json"))
    }

    /// The inference time of shard `k` of `n` of `pvr`'s encode (`<pvr>.json`
    /// when there is one shard, else `<pvr>.shard-<k>-of-<n>.json`).
    pub fn encode_timing_file(&self, pvr: &str, (k, n): (u64, u64)) -> PathBuf {
        let name = match n {
            1 => format!("{pvr}.json"),
            _ => format!("{pvr}.shard-{k}-of-{n}.json"),
        };
        self.encode_timing_dir().join(name)
    }

    pub fn runs_dir(&self) -> PathBuf {
        self.out.join(RUNS_DIR)
    }

    pub fn eval_dir(&self) -> PathBuf {
        self.out.join(EVAL_DIR)
    }

    pub fn eval_file(&self) -> PathBuf {
        self.out.join(EVAL_FILE)
    }

    pub fn report_dir(&self) -> PathBuf {
        self.out.join(REPORT_DIR)
    }

    pub fn inspect_dir(&self) -> PathBuf {
        self.out.join(INSPECT_DIR)
    }

    pub fn study_file(&self) -> PathBuf {
        self.out.join(STUDY_FILE)
    }

    pub fn lock_file(&self) -> PathBuf {
        self.out.join(LOCK_FILE)
    }

    pub fn stage_file(&self) -> PathBuf {
        self.out.join(STAGE_FILE)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_evaluation_file_is_the_evaluate_stages() {
        assert_eq!(
            Path::new(EVAL_FILE),
            Path::new(EVAL_DIR).join(crate::evaluate::episodes::EPISODES_FILE)
        );
    }
}
