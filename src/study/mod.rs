//! A study: the grid of the paper's experiment as a TOML file — the archive
//! to record, the PVRs, the augmentations, seeds and training steps, the
//! evaluation — and where each stage's outputs live under the study's
//! output directory. `pvrkit study run` executes it, `pvrkit study status`
//! reads back what is done, and `pvrkit report` reads the same layout.
//!
//! ```text
//! OUT/archive/                                  pvrkit record
//! OUT/cache/<pvr>/                              pvrkit encode
//! OUT/metrics/<pvr>.json, OUT/probe/<pvr>.json  pvrkit metrics, pvrkit probe
//! OUT/runs/<pvr>/<task>/<augmentation>/seed<k>/ pvrkit train
//! OUT/eval/                                     pvrkit evaluate
//! OUT/report/, OUT/inspect/                     pvrkit report, pvrkit inspect
//! ```

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

mod work;

pub use work::{DiskState, Progress, Stage, StageStatus, Work, WorkItem};

use crate::augment::Augmentation;
use crate::defaults;
use crate::{Error, Result};

/// A parsed study file; relative paths in it are resolved against the
/// file's directory.
#[derive(Clone, Debug, Serialize)]
pub struct Study {
    pub file: PathBuf,
    pub name: String,
    /// The output directory (`[study] out`, default `out/<name>` beside the file).
    pub out: PathBuf,
    pub workers: Option<u32>,
    pub archive: ArchiveSettings,
    pub pvrs: Vec<PvrSettings>,
    pub train: TrainSettings,
    pub probe: ProbeSettings,
    pub evaluate: EvaluateSettings,
    pub inspect: InspectSettings,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ArchiveSettings {
    pub tasks: Vec<String>,
    #[serde(default = "default_train_episodes")]
    pub train_episodes: u32,
    #[serde(default = "default_test_episodes")]
    pub test_episodes: u32,
    #[serde(default = "default_camera")]
    pub camera: String,
    #[serde(default = "default_image_size")]
    pub image_size: u32,
    #[serde(default = "default_max_steps")]
    pub max_steps: u32,
    /// `default` (MetaWorld's own rendering) or `fast`.
    #[serde(default = "default_render")]
    pub render: String,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct PvrSettings {
    pub id: String,
    /// The checkpoint, for PVRs that have one (relative to the study file).
    pub weights: Option<PathBuf>,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct TrainSettings {
    #[serde(default = "default_augmentations")]
    pub augmentations: Vec<Augmentation>,
    /// Seeds 0..seeds.
    #[serde(default = "default_seeds")]
    pub seeds: u64,
    #[serde(default = "default_steps")]
    pub steps: usize,
    #[serde(default = "default_batch")]
    pub batch: usize,
    #[serde(default = "default_lr")]
    pub lr: f32,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ProbeSettings {
    #[serde(default = "default_probe_seeds")]
    pub seeds: u64,
    #[serde(default = "default_probe_steps")]
    pub steps: usize,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct EvaluateSettings {
    /// Closed-loop episodes per run, on the test seeds.
    #[serde(default = "default_eval_episodes")]
    pub episodes: u32,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct InspectSettings {
    /// Episodes written to OUT/inspect/ as rerun recordings (ids
    /// `<task>/<split>/<seed>`); default: the first test episode of the first task.
    pub episodes: Option<Vec<String>>,
}

// The study file's defaults are the subcommands' (crate::defaults).
fn default_train_episodes() -> u32 {
    defaults::TRAIN_EPISODES
}
fn default_test_episodes() -> u32 {
    defaults::TEST_EPISODES
}
fn default_camera() -> String {
    defaults::CAMERA.into()
}
fn default_image_size() -> u32 {
    defaults::IMAGE_SIZE
}
fn default_max_steps() -> u32 {
    defaults::MAX_STEPS
}
fn default_render() -> String {
    defaults::RENDER.into()
}
fn default_augmentations() -> Vec<Augmentation> {
    vec![Augmentation::None, Augmentation::Flare, Augmentation::Te]
}
fn default_seeds() -> u64 {
    defaults::TRAIN_SEEDS
}
fn default_steps() -> usize {
    defaults::TRAIN_STEPS
}
fn default_batch() -> usize {
    defaults::TRAIN_BATCH
}
fn default_lr() -> f32 {
    defaults::TRAIN_LR
}
fn default_probe_seeds() -> u64 {
    defaults::PROBE_SEEDS
}
fn default_probe_steps() -> usize {
    defaults::PROBE_STEPS
}
fn default_eval_episodes() -> u32 {
    defaults::EVAL_EPISODES
}

/// The file as written; `Study` is this with paths resolved.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct StudyFile {
    study: Header,
    archive: ArchiveSettings,
    pvr: Vec<PvrSettings>,
    train: Option<TrainSettings>,
    probe: Option<ProbeSettings>,
    evaluate: Option<EvaluateSettings>,
    inspect: Option<InspectSettings>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Header {
    name: String,
    out: Option<PathBuf>,
    workers: Option<u32>,
}

impl Study {
    pub fn load(file: &Path) -> Result<Study> {
        let text = std::fs::read_to_string(file).map_err(|e| Error::io(file, e))?;
        Study::parse(&text, file)
    }

    /// Parses `text` as the study file `file` (used to resolve relative paths).
    pub fn parse(text: &str, file: &Path) -> Result<Study> {
        let bad = |reason: String| Error::BadStudy {
            path: file.to_path_buf(),
            reason,
        };
        let parsed: StudyFile = toml::from_str(text).map_err(|e| bad(e.to_string()))?;
        let base = file.parent().unwrap_or(Path::new("."));
        let resolve = |path: &Path| {
            if path.is_absolute() {
                path.to_path_buf()
            } else {
                normalize(&base.join(path))
            }
        };
        let name = parsed.study.name;
        if name.is_empty() || name.contains(['/', '\\']) {
            return Err(bad(format!(
                "[study] name {name:?} must be a non-empty name without slashes"
            )));
        }
        let out = match &parsed.study.out {
            Some(out) => resolve(out),
            None => normalize(&base.join("out").join(&name)),
        };
        let archive = parsed.archive;
        if archive.tasks.is_empty() {
            return Err(bad("[archive] tasks is empty".into()));
        }
        if !["default", "fast"].contains(&archive.render.as_str()) {
            return Err(bad(format!(
                "[archive] render {:?}: expected \"default\" or \"fast\"",
                archive.render
            )));
        }
        if archive.test_episodes == 0 || archive.train_episodes == 0 {
            return Err(bad(
                "[archive] train_episodes and test_episodes must be at least 1 (training \
                 needs train episodes, the probe and evaluation test seeds)"
                    .into(),
            ));
        }
        let mut pvrs = parsed.pvr;
        if pvrs.is_empty() {
            return Err(bad("no [[pvr]] entries".into()));
        }
        let mut seen = std::collections::HashSet::new();
        for pvr in pvrs.iter_mut() {
            if !seen.insert(pvr.id.clone()) {
                return Err(bad(format!("PVR {:?} is listed twice", pvr.id)));
            }
            pvr.weights = pvr.weights.as_deref().map(resolve);
        }
        let train = parsed
            .train
            .unwrap_or_else(|| toml::from_str("").expect("every [train] field has a default"));
        if train.seeds == 0 || train.augmentations.is_empty() {
            return Err(bad(
                "[train] needs at least one seed and one augmentation".into()
            ));
        }
        Ok(Study {
            file: file.to_path_buf(),
            name,
            out,
            workers: parsed.study.workers,
            archive,
            pvrs,
            train,
            probe: parsed
                .probe
                .unwrap_or_else(|| toml::from_str("").expect("defaults")),
            evaluate: parsed
                .evaluate
                .unwrap_or_else(|| toml::from_str("").expect("defaults")),
            inspect: parsed.inspect.unwrap_or(InspectSettings { episodes: None }),
        })
    }

    pub fn archive_dir(&self) -> PathBuf {
        self.out.join("archive")
    }

    pub fn cache_dir(&self, pvr: &str) -> PathBuf {
        self.out.join("cache").join(pvr)
    }

    pub fn metrics_file(&self, pvr: &str) -> PathBuf {
        self.out.join("metrics").join(format!("{pvr}.json"))
    }

    pub fn probe_file(&self, pvr: &str) -> PathBuf {
        self.out.join("probe").join(format!("{pvr}.json"))
    }

    pub fn runs_dir(&self) -> PathBuf {
        self.out.join("runs")
    }

    pub fn eval_dir(&self) -> PathBuf {
        self.out.join("eval")
    }

    pub fn report_dir(&self) -> PathBuf {
        self.out.join("report")
    }

    pub fn inspect_dir(&self) -> PathBuf {
        self.out.join("inspect")
    }

    /// Every training cell: (PVR, task, augmentation, seed).
    pub fn train_cells(&self) -> Vec<TrainCell> {
        let mut cells = Vec::new();
        for pvr in &self.pvrs {
            for task in &self.archive.tasks {
                for &augmentation in &self.train.augmentations {
                    for seed in 0..self.train.seeds {
                        cells.push(TrainCell {
                            pvr: pvr.id.clone(),
                            task: task.clone(),
                            augmentation,
                            seed,
                        });
                    }
                }
            }
        }
        cells
    }

    pub fn run_dir(&self, cell: &TrainCell) -> PathBuf {
        crate::policy::train::run_dir(
            &self.runs_dir(),
            &cell.pvr,
            &cell.task,
            cell.augmentation,
            cell.seed,
        )
    }
}

/// `a/b/../c` as `a/c`, without touching the file system (the paths a study
/// prints stay readable; symbolic links are not a concern for its layout).
fn normalize(path: &Path) -> PathBuf {
    use std::path::Component;
    let mut out = PathBuf::new();
    for component in path.components() {
        match component {
            Component::CurDir => {}
            Component::ParentDir
                if matches!(out.components().next_back(), Some(Component::Normal(_))) =>
            {
                out.pop();
            }
            other => out.push(other),
        }
    }
    if out.as_os_str().is_empty() {
        out.push(".");
    }
    out
}

/// The lock a running `pvrkit study run` holds in the output directory, and
/// the file naming the stage it is at.
pub const LOCK_FILE: &str = ".study.lock";
pub const STAGE_FILE: &str = ".study-stage";

/// The newest modification time of the files under `dir` (None: no files).
pub fn newest_file(dir: &Path) -> Option<std::time::SystemTime> {
    let mut newest = None;
    let mut pending = vec![dir.to_path_buf()];
    while let Some(dir) = pending.pop() {
        for entry in std::fs::read_dir(&dir).ok()?.flatten() {
            let path = entry.path();
            if path.is_dir() {
                pending.push(path);
            } else if let Ok(modified) = entry.metadata().and_then(|m| m.modified()) {
                newest = newest.max(Some(modified));
            }
        }
    }
    newest
}

/// Whether `output` exists and is newer than every input (files or directories).
pub fn up_to_date(output: &Path, inputs: &[PathBuf]) -> bool {
    let Ok(written) = std::fs::metadata(output).and_then(|m| m.modified()) else {
        return false;
    };
    inputs.iter().all(|input| {
        let newest = if input.is_dir() {
            newest_file(input)
        } else {
            std::fs::metadata(input).and_then(|m| m.modified()).ok()
        };
        newest.is_some_and(|newest| newest <= written)
    })
}

impl Study {
    /// The episodes to inspect and their `.rrd` files.
    pub fn inspect_files(&self) -> Vec<(String, PathBuf)> {
        let episodes = self.inspect.episodes.clone().unwrap_or_else(|| {
            vec![format!(
                "{}/test/{}",
                self.archive.tasks[0],
                crate::archive::TEST_SEED_START
            )]
        });
        episodes
            .into_iter()
            .map(|id| {
                let file = self
                    .inspect_dir()
                    .join(format!("{}.rrd", id.replace('/', "-")));
                (id, file)
            })
            .collect()
    }
}

#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct TrainCell {
    pub pvr: String,
    pub task: String,
    pub augmentation: Augmentation,
    pub seed: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(super) const SMALL: &str = r#"
        [study]
        name = "small"
        [archive]
        tasks = ["drawer-open", "button-press-wall"]
        train_episodes = 2
        test_episodes = 1
        [[pvr]]
        id = "pixels"
        [[pvr]]
        id = "r3m"
        weights = "weights/r3m.pt"
        [train]
        augmentations = ["none", "te"]
        seeds = 2
        steps = 100
    "#;

    #[test]
    fn parses_with_defaults_and_resolves_paths() {
        let study = Study::parse(SMALL, Path::new("studies/small.toml")).unwrap();
        assert_eq!(study.out, Path::new("studies/out/small"));
        let elsewhere = SMALL.replace(
            "name = \"small\"",
            "name = \"small\"\nout = \"../../results/./s\"",
        );
        let study_elsewhere = Study::parse(&elsewhere, Path::new("a/studies/small.toml")).unwrap();
        assert_eq!(study_elsewhere.out, Path::new("results/s"));
        assert_eq!(study.archive.image_size, 224);
        assert_eq!(study.archive.camera, "corner");
        assert_eq!(
            study.pvrs[1].weights.as_deref(),
            Some(Path::new("studies/weights/r3m.pt"))
        );
        assert_eq!(study.train.batch, 128);
        assert_eq!(study.evaluate.episodes, 50);
        let cells = study.train_cells();
        assert_eq!(cells.len(), 2 * 2 * 2 * 2);
        assert_eq!(
            study.run_dir(&cells[1]),
            Path::new("studies/out/small/runs/pixels/drawer-open/none/seed1")
        );
    }

    #[test]
    fn refuses_mistakes_with_the_file_named() {
        let typo = SMALL.replace("train_episodes", "train_epsiodes");
        let error = Study::parse(&typo, Path::new("s.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            error.starts_with("s.toml: ") && error.contains("train_epsiodes"),
            "{error}"
        );
        let twice = SMALL.replace("\"r3m\"", "\"pixels\"");
        let error = Study::parse(&twice, Path::new("s.toml"))
            .unwrap_err()
            .to_string();
        assert!(error.contains("listed twice"), "{error}");
        let render = SMALL.replace(
            "test_episodes = 1",
            "test_episodes = 1\nrender = \"pretty\"",
        );
        assert!(Study::parse(&render, Path::new("s.toml")).is_err());
        let augmentation = SMALL.replace("\"te\"]", "\"tee\"]");
        assert!(Study::parse(&augmentation, Path::new("s.toml")).is_err());
    }
}
