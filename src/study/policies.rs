//! The policies a study trains: its `[[policy]]` entries, and the older
//! sections read as such entries (`[train]`: the paper's MLP, one per task;
//! `[ct]`: one causal transformer over the task set). The study knows a
//! policy type only through `PolicyKind`; each entry's keys that are not the
//! study's (below) are the type's own settings, which its file parses.

use serde::{Deserialize, Serialize};

use super::{ArchiveSettings, TrainSettings, TransformerSettings};
use crate::augment::Augmentation;
use crate::policy::train::{BcRequest, Hyperparameters, TaskConditioning};
use crate::policy::{ChunkExecution, PolicyKind};

/// One kind of policy, trained per (PVR, task — or the task set —, augmentation, seed).
#[derive(Clone, Debug, Serialize)]
pub struct PolicyEntry {
    pub kind: PolicyKind,
    /// Where the study file says it, for messages: `[[policy]] 2 (ct)`, `[train]`, `[ct]`.
    #[serde(skip)]
    pub source: String,
    /// The PVRs (ids of `[[pvr]]` entries) [default: all of them].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pvrs: Option<Vec<String>>,
    /// The tasks [default: the archive's]; a multi-task entry's sorted.
    pub tasks: Vec<String>,
    /// One policy over the union of the tasks' demos (evaluated on each),
    /// instead of one per task.
    pub multi_task: bool,
    pub augmentations: Vec<Augmentation>,
    /// Whether `[[pvr]] augmentations` replaces `augmentations` for that PVR
    /// (single-task policies: the paper's grid; see `Study::augmentations_of`).
    #[serde(skip)]
    pub pvr_augmentations: bool,
    /// Seeds 0..seeds.
    pub seeds: u64,
    pub task_conditioning: TaskConditioning,
    /// How a policy that acts in chunks executes them when evaluated.
    pub chunk_execution: ChunkExecution,
    /// The recipe: steps, batch, lr and the type's own settings.
    #[serde(flatten)]
    pub hyperparameters: Hyperparameters,
}

/// A `[[policy]]` entry as written: the study's keys; the rest are the type's.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Written {
    kind: PolicyKind,
    pvrs: Option<Vec<String>>,
    tasks: Option<Vec<String>>,
    #[serde(default)]
    multi_task: bool,
    augmentations: Option<Vec<Augmentation>>,
    seeds: Option<u64>,
    steps: Option<usize>,
    batch: Option<usize>,
    lr: Option<f32>,
    #[serde(default)]
    task_conditioning: TaskConditioning,
    #[serde(default)]
    chunk_execution: ChunkExecution,
}

const STUDY_KEYS: [&str; 11] = [
    "kind",
    "pvrs",
    "tasks",
    "multi_task",
    "augmentations",
    "seeds",
    "steps",
    "batch",
    "lr",
    "task_conditioning",
    "chunk_execution",
];

impl PolicyEntry {
    /// The `index`-th (from 1) `[[policy]]` entry of a study over `archive`.
    pub fn parse(
        mut table: toml::Table,
        index: usize,
        archive: &ArchiveSettings,
    ) -> Result<PolicyEntry, String> {
        let is_study_key = |key: &str| STUDY_KEYS.contains(&key);
        let own: toml::Table = table
            .iter()
            .filter(|(key, _)| !is_study_key(key))
            .map(|(key, value)| (key.clone(), value.clone()))
            .collect();
        table.retain(|key, _| is_study_key(key));
        let written: Written = table
            .try_into()
            .map_err(|e: toml::de::Error| format!("[[policy]] {index}: {}", e.message()))?;
        let kind = written.kind;
        let source = format!("[[policy]] {index} ({kind})");
        let settings = kind
            .settings_from_table(own)
            .map_err(|e| format!("{source}: {e}"))?;
        let defaults = kind.defaults();
        let tasks = written.tasks.unwrap_or_else(|| archive.tasks.clone());
        Ok(PolicyEntry {
            kind,
            pvrs: written.pvrs,
            // A task set in its canonical order; single tasks in the file's.
            tasks: if written.multi_task {
                sorted(tasks)
            } else {
                tasks
            },
            multi_task: written.multi_task,
            augmentations: written
                .augmentations
                .unwrap_or_else(super::default_augmentations),
            pvr_augmentations: !written.multi_task,
            seeds: written.seeds.unwrap_or(crate::defaults::TRAIN_SEEDS),
            task_conditioning: written.task_conditioning,
            chunk_execution: written.chunk_execution,
            hyperparameters: Hyperparameters {
                steps: written.steps.unwrap_or(defaults.steps),
                batch: written.batch.unwrap_or(defaults.batch),
                lr: written.lr.unwrap_or(defaults.lr),
                settings,
                ..defaults
            },
            source,
        })
    }

    /// `[train]`: the paper's MLP, one per task.
    pub fn of_train(train: &TrainSettings, archive: &ArchiveSettings) -> PolicyEntry {
        let mlp = PolicyKind::default();
        PolicyEntry {
            kind: mlp,
            source: "[train]".into(),
            pvrs: None,
            tasks: archive.tasks.clone(),
            multi_task: false,
            augmentations: train.augmentations.clone(),
            pvr_augmentations: true,
            seeds: train.seeds,
            task_conditioning: TaskConditioning::None,
            chunk_execution: ChunkExecution::default(),
            hyperparameters: Hyperparameters {
                steps: train.steps,
                batch: train.batch,
                lr: train.lr,
                ..mlp.defaults()
            },
        }
    }

    /// `[ct]`: one causal transformer per (PVR, augmentation, seed) over the task set.
    pub fn of_ct(
        ct: &TransformerSettings,
        archive: &ArchiveSettings,
    ) -> Result<PolicyEntry, String> {
        let kind = PolicyKind::named("ct").map_err(|e| e.to_string())?;
        let sizes = [
            ("context", ct.context.map(integer)),
            ("chunk", ct.chunk.map(integer)),
            ("width", ct.width.map(integer)),
            ("heads", ct.heads.map(integer)),
            ("mlp_ratio", ct.mlp_ratio.map(integer)),
            (
                "dropout",
                ct.dropout.map(|d| toml::Value::from(f64::from(d))),
            ),
        ];
        let own: toml::Table = sizes
            .into_iter()
            .filter_map(|(key, value)| Some((key.to_string(), value?)))
            .collect();
        let settings = kind
            .settings_from_table(own)
            .map_err(|e| format!("[ct] {e}"))?;
        Ok(PolicyEntry {
            kind,
            source: "[ct]".into(),
            pvrs: ct.pvrs.clone(),
            tasks: sorted(ct.tasks.clone().unwrap_or_else(|| archive.tasks.clone())),
            multi_task: true,
            augmentations: ct.augmentations.clone(),
            pvr_augmentations: false,
            seeds: ct.seeds,
            task_conditioning: ct.task_conditioning,
            chunk_execution: ct.chunk_execution,
            hyperparameters: Hyperparameters {
                steps: ct.steps,
                batch: ct.batch,
                lr: ct.lr,
                settings,
                ..kind.defaults()
            },
        })
    }

    /// Whether it trains policies on the PVR `id`.
    pub fn covers(&self, id: &str) -> bool {
        self.pvrs
            .as_ref()
            .is_none_or(|ids| ids.iter().any(|p| p == id))
    }

    /// The problems of the entry in a study over `archive` with the PVRs `pvrs`.
    pub fn problems(&self, archive: &ArchiveSettings, pvrs: &[String]) -> Vec<String> {
        let source = &self.source;
        let mut problems = Vec::new();
        if let Some(task) = self.tasks.iter().find(|t| !archive.tasks.contains(t)) {
            problems.push(format!(
                "{source} task {task:?} is not among [archive] tasks ({})",
                archive.tasks.join(", ")
            ));
        }
        if let Some(pvr) = self.pvrs.iter().flatten().find(|id| !pvrs.contains(*id)) {
            problems.push(format!("{source} PVR {pvr:?} has no [[pvr]] entry"));
        }
        if self.seeds == 0
            || (self.augmentations.is_empty() && !self.pvr_augmentations)
            || self.tasks.is_empty()
        {
            problems.push(format!(
                "{source} needs at least one seed, one augmentation and one task"
            ));
        }
        if self.seeds > super::MAX_SEEDS {
            problems.push(format!(
                "{source} seeds = {}: at most {}",
                self.seeds,
                super::MAX_SEEDS
            ));
        }
        if let Err(e) = self.kind.check(&self.hyperparameters.settings) {
            problems.push(format!("{source} {e}"));
        }
        problems
    }

    /// What `pvrkit train` is asked for to make the run of one seed on one
    /// task (a multi-task entry: its task set) with `augmentation`.
    pub fn request(
        &self,
        task: &str,
        augmentation: Augmentation,
        seed: u64,
        out: std::path::PathBuf,
    ) -> BcRequest {
        BcRequest {
            tasks: if self.multi_task {
                self.tasks.clone()
            } else {
                vec![task.to_string()]
            },
            policy: self.kind,
            task_conditioning: self.task_conditioning,
            seeds: vec![seed],
            hyperparameters: self.hyperparameters.clone(),
            ..BcRequest::new(task, augmentation, out)
        }
    }
}

/// A size as the study file wrote it (parsed from an `i64`, so it fits one).
fn integer(size: usize) -> toml::Value {
    toml::Value::Integer(i64::try_from(size).unwrap_or(i64::MAX))
}

fn sorted(mut tasks: Vec<String>) -> Vec<String> {
    tasks.sort();
    tasks.dedup();
    tasks
}
