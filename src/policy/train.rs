//! Behaviour cloning from the feature cache (paper §III, §V): the policy
//! MLP trained per (PVR, task, augmentation, seed), one run directory each.
//!
//! A run directory holds `weights.safetensors` and `run.json`; `run.json` is
//! written last, so its presence marks a finished run. Both are written
//! atomically (temp file + rename), so a killed run leaves nothing half-made.
//! One process at a time trains a run directory: it holds the directory's
//! [`RUN_LOCK_FILE`] (the cache's `WriterLock`) from `plan` to the end.

use std::collections::HashMap;
use std::ops::Range;
use std::path::{Path, PathBuf};

use std::sync::Mutex;

use super::device::Engine;
use super::kind::PolicyKind;
use super::mlp::Mlp;
pub use super::recipe::{Hyperparameters, InputLayout, PolicySettings};
use super::seam::Policy;
use super::training::{Dataset, LossPoint, Observer, TrainConfig, TrainedPolicy};
pub use super::types::mlp::InputNorm;
use crate::augment::{Augmentation, OnlineAugmenter};
use crate::cache::{Cache, CacheKey, Selection, WriterLock, ACTION_DIM, PROPRIO_DIM};
use crate::{Error, Result};

pub const WEIGHTS_FILE: &str = "weights.safetensors";
/// How long a run took to train: beside run.json, not in it (timing is not reproducible).
pub const TIMING_FILE: &str = "timing.json";
pub const RUN_FILE: &str = "run.json";
/// The lock of the process training a run directory, in it.
pub const RUN_LOCK_FILE: &str = "_run.lock";

/// The split a policy trains on.
pub const TRAIN_SPLIT: &str = "train";

/// The settings of a run for seed `seed`, as the trainers take them.
fn engine_config(h: &Hyperparameters, seed: u64) -> TrainConfig {
    TrainConfig {
        steps: h.steps,
        batch: h.batch,
        lr: h.lr,
        seed,
        sampling: h.sampling,
        log_every: h.log_every.min(h.steps).max(1),
    }
}

/// Whether a multi-task policy is told which task it acts on.
#[derive(
    Clone,
    Copy,
    Debug,
    Default,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum TaskConditioning {
    /// Not at all: the task is to be read from the observation (what the paper describes).
    #[default]
    None,
    /// A one-hot of the task (in the sorted task set) at the end of every input row.
    Onehot,
}

impl TaskConditioning {
    pub fn is_none(&self) -> bool {
        *self == TaskConditioning::None
    }
}

/// The name of a set of tasks, as run directories and `run.json`'s `task` spell
/// it: the sorted tasks joined by `+` (one task: its own name).
pub fn task_set_name(tasks: &[String]) -> String {
    tasks.join("+")
}

/// The cache a run was trained on.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CacheRef {
    /// The cache directory: relative to the run directory in the file
    /// (`stored_path`), resolved when read.
    pub dir: PathBuf,
    /// Where it was when the run was trained (a hint, `stored_path::resolve`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dir_hint: Option<PathBuf>,
    pub key: CacheKey,
    pub key_hash: String,
    /// The identity of the archive the features come from.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub archive_id: Option<String>,
}

/// `run.json`.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RunInfo {
    pub pvrkit_version: String,
    pub pvr: String,
    pub cache: CacheRef,
    /// The task, or the name of the task set of a multi-task policy ([`task_set_name`]).
    pub task: String,
    /// The tasks of a multi-task policy, sorted; absent for one task.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub tasks: Vec<String>,
    #[serde(default, skip_serializing_if = "TaskConditioning::is_none")]
    pub task_conditioning: TaskConditioning,
    pub augmentation: Augmentation,
    pub seed: u64,
    /// The policy type. Written only for types other than the MLP, so an MLP
    /// run's run.json is what it was before there were other types (and older
    /// files, which have no such field, read as the MLP).
    #[serde(default, skip_serializing_if = "PolicyKind::is_default")]
    pub policy: PolicyKind,
    pub hyperparameters: Hyperparameters,
    pub input: InputLayout,
    /// Train-split episode ids the samples were drawn from, and their frames.
    pub train_episodes: Vec<String>,
    pub train_frames: usize,
    pub loss_curve: Vec<LossPoint>,
    /// Training time. Not written to run.json, which the same inputs and seed
    /// make byte for byte, but to [`TIMING_FILE`] beside it (older run.json
    /// files that hold it still read).
    #[serde(default, skip_serializing)]
    pub wall_seconds: f64,
    pub weights: String,
    /// What trained it, written only when not the fused CPU path (which
    /// every older run used). Not part of [`RunInfo::same_training`]: the
    /// engines agree to rounding.
    #[serde(default, skip_serializing_if = "Engine::is_fused_cpu")]
    pub engine: Engine,
}

impl RunInfo {
    /// The tasks the policy was trained on (and is evaluated on).
    pub fn task_list(&self) -> Vec<String> {
        if self.tasks.is_empty() {
            vec![self.task.clone()]
        } else {
            self.tasks.clone()
        }
    }

    /// Whether `other` is the same training (everything but results and timing).
    fn same_training(&self, other: &RunInfo) -> bool {
        self.cache.key_hash == other.cache.key_hash
            && self.task == other.task
            && self.tasks == other.tasks
            && self.task_conditioning == other.task_conditioning
            && self.augmentation == other.augmentation
            && self.seed == other.seed
            && self.policy == other.policy
            && self.hyperparameters.without_logging() == other.hyperparameters.without_logging()
            && self.input == other.input
            && self.train_episodes == other.train_episodes
    }
}

/// `<out>/<pvr>/<task>/<augmentation>/seed<k>` for the MLP. Other policy
/// types name themselves before the augmentation (`ct-te`), and a one-hot
/// task conditioning after it (`ct-te-onehot`); `task` is a task set's name.
pub fn run_dir(
    out: &Path,
    pvr: &str,
    task: &str,
    augmentation: Augmentation,
    seed: u64,
) -> PathBuf {
    policy_run_dir(
        out,
        pvr,
        task,
        PolicyKind::default(),
        augmentation,
        TaskConditioning::None,
        seed,
    )
}

/// [`run_dir`] for any policy type and task conditioning.
pub fn policy_run_dir(
    out: &Path,
    pvr: &str,
    task: &str,
    policy: PolicyKind,
    augmentation: Augmentation,
    conditioning: TaskConditioning,
    seed: u64,
) -> PathBuf {
    let mut condition = policy.condition(augmentation);
    if conditioning == TaskConditioning::Onehot {
        condition.push_str("-onehot");
    }
    out.join(pvr)
        .join(task)
        .join(condition)
        .join(format!("seed{seed}"))
}

/// Appends one policy input row: `[features, proprio, extra, task one-hot]`
/// (`task`: the task's index and the number of tasks, with a one-hot
/// conditioning). The trainer and the acting policy both build their inputs here.
pub fn push_input(
    features: &[f32],
    proprio: &[f32; PROPRIO_DIM],
    extra: &[f32],
    task: Option<(usize, usize)>,
    out: &mut Vec<f32>,
) {
    out.extend_from_slice(features);
    out.extend_from_slice(proprio);
    out.extend_from_slice(extra);
    if let Some((index, count)) = task {
        out.extend((0..count).map(|k| if k == index { 1.0 } else { 0.0 }));
    }
}

/// The training set of a set of tasks: inputs and expert actions of every
/// frame of their train-split episodes, augmented per episode.
#[derive(Clone, Debug)]
pub struct BcData {
    pub layout: InputLayout,
    pub inputs: Vec<f32>,
    pub targets: Vec<f32>,
    pub episodes: Vec<String>,
    /// The rows of each of `episodes`, for windows of consecutive steps.
    pub episode_rows: Vec<Range<usize>>,
}

impl BcData {
    pub fn rows(&self) -> usize {
        self.targets.len() / ACTION_DIM
    }

    pub fn dataset(&self) -> Result<Dataset<'_>> {
        Dataset::new(
            &self.inputs,
            self.layout.input_dim,
            &self.targets,
            ACTION_DIM,
        )?
        .with_episodes(&self.episode_rows)
    }
}

/// The tasks that have episodes in `split`, sorted.
pub fn tasks_in(cache: &Cache, split: &str) -> Result<Vec<String>> {
    let mut tasks: Vec<String> = cache
        .stored()?
        .into_iter()
        .filter(|stored| stored.split == split)
        .map(|stored| stored.task)
        .collect();
    tasks.sort();
    tasks.dedup();
    Ok(tasks)
}

/// Loads the train split of `tasks` (sorted, without repeats) and builds the policy inputs.
pub fn load_bc_data(
    cache: &Cache,
    tasks: &[String],
    augmentation: Augmentation,
    conditioning: TaskConditioning,
) -> Result<BcData> {
    if tasks.is_empty() {
        return Err(Error::InvalidArgument("no task to train on".into()));
    }
    let valid = tasks_in(cache, TRAIN_SPLIT)?;
    if let Some(missing) = tasks.iter().find(|task| !valid.contains(task)) {
        return Err(Error::UnknownTask {
            path: cache.dir.clone(),
            task: missing.clone(),
            split: TRAIN_SPLIT.to_string(),
            valid: if valid.is_empty() {
                "none".into()
            } else {
                valid.join(", ")
            },
        });
    }
    let selection = Selection {
        splits: Some(vec![TRAIN_SPLIT.to_string()]),
        tasks: Some(tasks.to_vec()),
    };
    let features = cache.load(&selection)?;
    let task_dim = match conditioning {
        TaskConditioning::None => 0,
        TaskConditioning::Onehot => tasks.len(),
    };
    let layout = InputLayout::with_tasks(features.dim, augmentation, task_dim);
    let mut inputs = Vec::with_capacity(features.rows() * layout.input_dim);
    let mut targets = Vec::with_capacity(features.rows() * ACTION_DIM);
    let mut episode_rows = Vec::with_capacity(features.episodes.len());
    for episode in &features.episodes {
        let first = targets.len() / ACTION_DIM;
        episode_rows.push(first..first + episode.rows.len());
        let rows = episode.rows.clone();
        let values = &features.values[rows.start * features.dim..rows.end * features.dim];
        // FLARE's history and TE's step index both live within the episode.
        let extra = augmentation.apply_episode(values, features.dim, true);
        let task = tasks
            .iter()
            .position(|task| *task == episode.task)
            .filter(|_| task_dim > 0)
            .map(|index| (index, task_dim));
        for (n, row) in rows.enumerate() {
            let e = layout.extra_dim;
            push_input(
                features.row(row),
                &features.proprio[row],
                &extra[n * e..(n + 1) * e],
                task,
                &mut inputs,
            );
            targets.extend_from_slice(&features.action[row]);
        }
    }
    if let Some(bad) = inputs.iter().position(|v| !v.is_finite()) {
        let row = bad / layout.input_dim;
        let episode = features.episodes.iter().find(|e| e.rows.contains(&row));
        return Err(Error::BadCache {
            path: cache.dir.clone(),
            reason: format!(
                "episode {}: a policy input at row {row} is not finite",
                episode.map(|e| e.id.as_str()).unwrap_or("?")
            ),
        });
    }
    Ok(BcData {
        layout,
        inputs,
        targets,
        episodes: features.episodes.iter().map(|e| e.id.clone()).collect(),
        episode_rows,
    })
}

/// Refuses to use a run with a cache of another key (another PVR, weights,
/// preprocessing, camera or image size): its features mean something else.
pub fn check_cache(run: &RunInfo, run_dir: &Path, cache: &Cache) -> Result<()> {
    if cache.manifest.key_hash != run.cache.key_hash || cache.manifest.key.pvr != run.pvr {
        return Err(Error::RunCacheMismatch {
            run: run_dir.to_path_buf(),
            cache: cache.dir.clone(),
            run_key: format!("{} {}", run.pvr, run.cache.key_hash),
            cache_key: format!("{} {}", cache.manifest.key.pvr, cache.manifest.key_hash),
        });
    }
    Ok(())
}

/// Reads a run directory's `run.json`.
pub fn read_run(dir: &Path) -> Result<RunInfo> {
    let path = dir.join(RUN_FILE);
    let text = std::fs::read_to_string(&path).map_err(|source| Error::io(&path, source))?;
    let mut info: RunInfo = serde_json::from_str(&text).map_err(|error| Error::BadRun {
        path,
        reason: format!("does not parse: {error}"),
    })?;
    info.cache.dir =
        crate::stored_path::resolve(&info.cache.dir, dir, info.cache.dir_hint.as_deref());
    Ok(info)
}

/// A finished run: its description and policy.
#[derive(Clone, Debug)]
pub struct Run {
    pub dir: PathBuf,
    pub info: RunInfo,
    pub policy: Box<dyn Policy>,
}

impl Run {
    pub fn load(dir: &Path) -> Result<Self> {
        let info = read_run(dir)?;
        let policy = info.policy.load(&dir.join(&info.weights))?;
        if policy.input_dim() != info.input.input_dim || policy.output_dim() != ACTION_DIM {
            return Err(Error::BadRun {
                path: dir.to_path_buf(),
                reason: format!(
                    "the weights take {} inputs and give {} outputs; run.json says {} and {ACTION_DIM}",
                    policy.input_dim(),
                    policy.output_dim(),
                    info.input.input_dim
                ),
            });
        }
        Ok(Run {
            dir: dir.to_path_buf(),
            info,
            policy,
        })
    }

    /// The network of an MLP run (`None` for other policy types).
    pub fn mlp(&self) -> Option<&Mlp> {
        self.policy.as_any().downcast_ref::<Mlp>()
    }
}

/// A trained policy acting step by step from PVR features: the augmentation
/// (keeping FLARE's history) and the policy (keeping its own). The encoder is
/// the caller's.
#[derive(Clone, Debug)]
pub struct FeaturePolicy {
    pub run: Run,
    augmenter: OnlineAugmenter,
    input: Vec<f32>,
    /// The task acted on, as its index in the run's tasks and their number,
    /// when the policy takes a one-hot of it.
    task: Option<(usize, usize)>,
}

impl FeaturePolicy {
    pub fn new(run: Run) -> Self {
        FeaturePolicy {
            augmenter: OnlineAugmenter::new(run.info.augmentation),
            input: Vec::with_capacity(run.info.input.input_dim),
            task: None,
            run,
        }
    }

    /// Forgets the episode's history: call before every episode. `task`: the
    /// task of the episode, which a policy trained with a one-hot of its task
    /// needs (and any other must have been trained on).
    pub fn reset(&mut self, task: Option<&str>) -> Result<()> {
        self.augmenter.reset();
        self.run.policy.reset();
        let tasks = self.run.info.task_list();
        let index = match task {
            Some(task) => Some(tasks.iter().position(|t| t == task).ok_or_else(|| {
                Error::InvalidArgument(format!(
                    "{}: the policy was trained on {}, not on {task}",
                    self.run.dir.display(),
                    tasks.join(", ")
                ))
            })?),
            None => None,
        };
        self.task = match (self.run.info.task_conditioning, index) {
            (TaskConditioning::None, _) => None,
            (TaskConditioning::Onehot, Some(index)) => Some((index, tasks.len())),
            (TaskConditioning::Onehot, None) if tasks.len() == 1 => Some((0, 1)),
            (TaskConditioning::Onehot, None) => {
                return Err(Error::InvalidArgument(format!(
                    "{}: the policy takes a one-hot of its task; say which of {} it acts on",
                    self.run.dir.display(),
                    tasks.join(", ")
                )))
            }
        };
        Ok(())
    }

    /// The action at step `step` of an episode, given the frame's features.
    pub fn act(
        &mut self,
        step: u32,
        features: &[f32],
        proprio: &[f32; PROPRIO_DIM],
    ) -> Result<[f32; ACTION_DIM]> {
        let layout = self.run.info.input;
        if features.len() != layout.feature_dim {
            return Err(Error::InvalidArgument(format!(
                "{}: the policy takes {}-d features, got {}",
                self.run.dir.display(),
                layout.feature_dim,
                features.len()
            )));
        }
        let augmented = self.augmenter.push(step, features);
        self.input.clear();
        push_input(
            features,
            proprio,
            &augmented[layout.feature_dim..],
            self.task,
            &mut self.input,
        );
        self.run.policy.act(&self.input)
    }
}

/// What became of one seed.
#[derive(Clone, Debug)]
pub enum SeedOutcome {
    /// Trained now.
    Trained { dir: PathBuf, info: RunInfo },
    /// A finished run with the same settings was already there.
    Skipped { dir: PathBuf, info: RunInfo },
}

/// What to train.
#[derive(Clone, Debug)]
pub struct BcRequest {
    /// One task, or several for one multi-task policy (sorted by `plan`).
    pub tasks: Vec<String>,
    pub policy: PolicyKind,
    pub task_conditioning: TaskConditioning,
    pub augmentation: Augmentation,
    pub seeds: Vec<u64>,
    pub hyperparameters: Hyperparameters,
    pub out: PathBuf,
    /// Retrain seeds whose run directory holds a finished run with other settings.
    pub overwrite: bool,
    /// What trains the policy (`Engine::for_device`).
    pub engine: Engine,
}

/// The seeds of a request that still need training, with their run
/// directories and descriptions (loss curve and time empty).
pub struct Plan {
    pub data: BcData,
    pub pending: Vec<(PathBuf, RunInfo)>,
    pub finished: Vec<SeedOutcome>,
    /// Every run directory's lock, held until `execute` ends.
    lock: WriterLock,
}

impl BcRequest {
    /// The paper's recipe (src/defaults.rs) for `task`, seeds 0..5, on the CPU fast path.
    pub fn new(task: &str, augmentation: Augmentation, out: PathBuf) -> Self {
        BcRequest {
            tasks: vec![task.to_string()],
            policy: PolicyKind::default(),
            task_conditioning: TaskConditioning::None,
            augmentation,
            seeds: (0..crate::defaults::TRAIN_SEEDS).collect(),
            hyperparameters: PolicyKind::default().defaults(),
            out,
            overwrite: false,
            engine: Engine::FusedCpu,
        }
    }

    fn check(&self) -> Result<()> {
        let h = &self.hyperparameters;
        if h.steps == 0 || h.batch == 0 || h.log_every == 0 {
            return Err(Error::InvalidArgument(
                "--steps, --batch and --log-every must be at least 1".into(),
            ));
        }
        if !(h.lr.is_finite() && h.lr > 0.0) {
            return Err(Error::InvalidArgument(format!(
                "--lr {} is not a positive number",
                h.lr
            )));
        }
        if self.seeds.is_empty() {
            return Err(Error::InvalidArgument("no seed to train".into()));
        }
        if self.tasks.is_empty() || self.tasks.iter().any(String::is_empty) {
            return Err(Error::InvalidArgument(format!(
                "--task {:?}: no task to train on, or an empty task name",
                self.tasks.join(",")
            )));
        }
        self.policy.check(&h.settings)?;
        Ok(())
    }

    /// The run directory of `seed` on the PVR `pvr`.
    pub fn run_dir(&self, pvr: &str, seed: u64) -> PathBuf {
        policy_run_dir(
            &self.out,
            pvr,
            &task_set_name(&self.task_set()),
            self.policy,
            self.augmentation,
            self.task_conditioning,
            seed,
        )
    }

    /// The tasks, sorted and without repeats: the task set's canonical order.
    pub fn task_set(&self) -> Vec<String> {
        let mut tasks = self.tasks.clone();
        tasks.sort();
        tasks.dedup();
        tasks
    }
}

/// Checks the request, loads the data and decides, per seed, whether to
/// train or skip.
pub fn plan(cache: &Cache, request: &BcRequest) -> Result<Plan> {
    request.check()?;
    let tasks = request.task_set();
    let task = task_set_name(&tasks);
    let data = load_bc_data(
        cache,
        &tasks,
        request.augmentation,
        request.task_conditioning,
    )?;
    let longest = data.episode_rows.iter().map(|r| r.len()).max().unwrap_or(0);
    request
        .policy
        .check_episodes(&request.hyperparameters.settings, longest, &cache.dir)?;
    let pvr = &cache.manifest.key.pvr;
    // The locks come first: what the directories hold is read under them, so
    // a second trainer finds the first one's runs finished, or is refused.
    let mut lock_files = Vec::new();
    for &seed in &request.seeds {
        let dir = request.run_dir(pvr, seed);
        crate::atomic::create_dir_all(&dir)?;
        let lock_file = dir.join(RUN_LOCK_FILE);
        if !lock_files.contains(&lock_file) {
            lock_files.push(lock_file);
        }
    }
    let lock = WriterLock::acquire_files(lock_files)?;
    let mut pending = Vec::new();
    let mut finished = Vec::new();
    for &seed in &request.seeds {
        let dir = request.run_dir(pvr, seed);
        let info = RunInfo {
            pvrkit_version: crate::VERSION.to_string(),
            pvr: pvr.clone(),
            cache: CacheRef {
                dir: cache
                    .dir
                    .canonicalize()
                    .unwrap_or_else(|_| cache.dir.clone()),
                key: cache.manifest.key.clone(),
                dir_hint: None,
                key_hash: cache.manifest.key_hash.clone(),
                archive_id: cache.manifest.source_archive_id.clone(),
            },
            task: task.clone(),
            tasks: if tasks.len() > 1 {
                tasks.clone()
            } else {
                Vec::new()
            },
            task_conditioning: request.task_conditioning,
            augmentation: request.augmentation,
            seed,
            policy: request.policy,
            hyperparameters: request.hyperparameters.clone(),
            input: data.layout,
            train_episodes: data.episodes.clone(),
            train_frames: data.rows(),
            loss_curve: Vec::new(),
            wall_seconds: 0.0,
            weights: WEIGHTS_FILE.to_string(),
            engine: request.engine,
        };
        if dir.join(RUN_FILE).exists() {
            let existing = read_run(&dir)?;
            if existing.same_training(&info) && dir.join(WEIGHTS_FILE).exists() {
                finished.push(SeedOutcome::Skipped {
                    dir,
                    info: existing,
                });
                continue;
            }
            if !request.overwrite {
                return Err(Error::RunConflict {
                    path: dir,
                    reason: describe_difference(&existing, &info),
                });
            }
        }
        pending.push((dir, info));
    }
    Ok(Plan {
        data,
        pending,
        finished,
        lock,
    })
}

fn describe_difference(existing: &RunInfo, wanted: &RunInfo) -> String {
    let mut parts = Vec::new();
    if existing.cache.key_hash != wanted.cache.key_hash {
        parts.push(format!(
            "cache key {} vs {}",
            existing.cache.key_hash, wanted.cache.key_hash
        ));
    }
    if existing.policy != wanted.policy {
        parts.push(format!(
            "policy {:?} vs {:?}",
            existing.policy, wanted.policy
        ));
    }
    if existing.hyperparameters.without_logging() != wanted.hyperparameters.without_logging() {
        parts.push("hyperparameters".to_string());
    }
    if existing.train_episodes != wanted.train_episodes {
        parts.push(format!(
            "train episodes ({} then, {} now)",
            existing.train_episodes.len(),
            wanted.train_episodes.len()
        ));
    }
    if existing.input != wanted.input {
        parts.push("input layout".to_string());
    }
    if parts.is_empty() {
        parts.push("the weights file is missing".to_string());
    }
    parts.join(", ")
}

/// Trains the plan's pending seeds (side by side where there are enough
/// cores) and writes each run directory.
pub fn execute(plan: Plan, observer: Observer) -> Result<Vec<SeedOutcome>> {
    let Plan {
        data,
        pending,
        mut finished,
        lock: _lock,
    } = plan;
    if pending.is_empty() {
        return Ok(finished);
    }
    let dataset = data.dataset()?;
    let configs: Vec<TrainConfig> = pending
        .iter()
        .map(|(_, info)| engine_config(&info.hyperparameters, info.seed))
        .collect();
    // Each seed is written as soon as it is trained: a crash later loses only the seeds still running.
    let trained_now = Mutex::new(vec![None; pending.len()]);
    let write = |index: usize, trained: TrainedPolicy| -> Result<()> {
        let (dir, mut info) = pending[index].clone();
        info.loss_curve = trained.curve;
        info.wall_seconds = trained.seconds;
        write_run(&dir, &info, trained.policy.as_ref())?;
        if let Ok(mut outcomes) = trained_now.lock() {
            outcomes[index] = Some(SeedOutcome::Trained { dir, info });
        }
        Ok(())
    };
    // One plan trains one policy type with one recipe on one engine (`plan`
    // sets them for every seed; only the seed differs).
    let (_, first) = &pending[0];
    first.policy.train_each(
        &dataset,
        &first.hyperparameters.settings,
        &first.input,
        &configs,
        first.engine,
        observer,
        &write,
    )?;
    let trained_now = trained_now
        .into_inner()
        .map_err(|_| Error::InvalidArgument("a training thread panicked".into()))?;
    finished.extend(trained_now.into_iter().flatten());
    Ok(finished)
}

fn write_run(dir: &Path, info: &RunInfo, policy: &dyn Policy) -> Result<()> {
    crate::atomic::create_dir_all(dir)?;
    let metadata = HashMap::from([
        ("pvrkit.pvr".to_string(), info.pvr.clone()),
        ("pvrkit.cache_key".to_string(), info.cache.key_hash.clone()),
        ("pvrkit.task".to_string(), info.task.clone()),
        (
            "pvrkit.augmentation".to_string(),
            info.augmentation.to_string(),
        ),
        ("pvrkit.seed".to_string(), info.seed.to_string()),
        ("pvrkit.version".to_string(), info.pvrkit_version.clone()),
    ]);
    policy.save(&dir.join(WEIGHTS_FILE), &metadata)?;
    crate::atomic::write_json(
        &dir.join(TIMING_FILE),
        &serde_json::json!({ "wall_seconds": info.wall_seconds }),
    )?;
    // The cache as the file holds it: relative to the run directory.
    let mut stored = info.clone();
    let (cache_dir, hint) = crate::stored_path::store(&info.cache.dir, dir);
    stored.cache.dir = cache_dir;
    stored.cache.dir_hint = Some(hint);
    let text = serde_json::to_string_pretty(&stored).map_err(|error| Error::BadRun {
        path: dir.join(RUN_FILE),
        reason: error.to_string(),
    })?;
    // Last: run.json marks the run finished.
    crate::atomic::write_atomically(&dir.join(RUN_FILE), (text + "\n").as_bytes())
}
