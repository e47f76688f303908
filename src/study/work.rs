//! A study as a list of work items: each a typed, idempotent unit of one
//! stage — record a task's episodes, encode the archive with a PVR, measure
//! or probe a cache, train one (PVR, task, augmentation, seed), evaluate one
//! run, write the evaluation tables, the report, one rerun recording — with
//! the items it needs, its inputs and outputs, and a done-check read from disk.
//!
//! The list is in dependency order. An executor (`pvrkit::executor`) runs the
//! items that are not done; `pvrkit study status` reads the same list.

use std::cell::RefCell;
use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::{up_to_date, Located, Study};
use crate::augment::Augmentation;
use crate::device::DeviceRequest;
use crate::encode::EncodeRequest;
use crate::evaluate::episodes;
use crate::evaluate::EvaluateRequest;
use crate::inspect::InspectRequest;
use crate::metrics::{Measured, MetricsRequest};
use crate::policy::train::{read_run, BcRequest};
use crate::policy::Engine;
use crate::probe::ProbeRequest;
use crate::record::RecordRequest;
use crate::report::ReportRequest;
use crate::Result;

/// The stages of a study, in data-flow order.
#[derive(
    Clone,
    Copy,
    Debug,
    PartialEq,
    Eq,
    PartialOrd,
    Ord,
    Hash,
    Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    Record,
    Encode,
    Metrics,
    Probe,
    Train,
    Evaluate,
    Report,
    Inspect,
}

impl std::fmt::Display for Stage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let name = match self {
            Stage::Record => "record",
            Stage::Encode => "encode",
            Stage::Metrics => "metrics",
            Stage::Probe => "probe",
            Stage::Train => "train",
            Stage::Evaluate => "evaluate",
            Stage::Report => "report",
            Stage::Inspect => "inspect",
        };
        f.write_str(name)
    }
}

/// What an item does: a stage's typed request.
#[derive(Clone, Debug)]
pub enum Work {
    Record(RecordRequest),
    /// The episodes a study with `record = false` needs: never recorded,
    /// their absence is an error naming them.
    RequireEpisodes(RecordRequest),
    /// `expected`: the episodes the study's archive will hold (the total
    /// shown before there is an archive to count).
    /// `timing`: where the run's inference time goes (Table III's T_p), if it encodes anything.
    Encode {
        request: EncodeRequest,
        expected: usize,
        timing: PathBuf,
    },
    Metrics {
        request: MetricsRequest,
        out: PathBuf,
    },
    Probe {
        request: ProbeRequest,
        out: PathBuf,
    },
    /// One or more seeds of a (PVR, task, augmentation).
    Train {
        pvr: String,
        cache: PathBuf,
        request: BcRequest,
    },
    /// Rollouts of the request's runs into the study's log (no tables).
    Evaluate(EvaluateRequest),
    /// `episodes.parquet` and the summary over every run of the study.
    EvaluationTables(EvaluateRequest),
    Report(ReportRequest),
    Inspect(InspectRequest),
}

impl Work {
    /// Folds `other` into this work when one call can do both (the seeds of
    /// one training condition train side by side; runs roll out in one pool
    /// of workers). What the result holds is the same either way.
    pub fn absorb(&mut self, other: &Work) -> bool {
        match (self, other) {
            (
                Work::Train { cache, request, .. },
                Work::Train {
                    cache: other_cache,
                    request: other_request,
                    ..
                },
            ) if cache == other_cache && request.same_but_seeds(other_request) => {
                request.seeds.extend(&other_request.seeds);
                true
            }
            (Work::Evaluate(request), Work::Evaluate(other))
                if EvaluateRequest {
                    runs: other.runs.clone(),
                    ..request.clone()
                } == *other =>
            {
                request.runs.extend(other.runs.iter().cloned());
                true
            }
            // The next episode range of the same runs: one call does both.
            (Work::Evaluate(request), Work::Evaluate(other))
                if EvaluateRequest {
                    first_episode: other.first_episode,
                    episodes: other.episodes,
                    ..request.clone()
                } == *other
                    && request.first_episode + request.episodes == other.first_episode =>
            {
                request.episodes += other.episodes;
                true
            }
            _ => false,
        }
    }
}

impl Work {
    /// The CPU cores a training keeps busy (its policy type's), else one.
    pub fn training_cores(&self) -> u32 {
        match self {
            Work::Train { request, .. } if request.engine != Engine::CandleCuda => {
                request.policy.training_cores(&request.hyperparameters)
            }
            _ => 1,
        }
    }

    /// Where the work runs: the GPU for the encodes, trainings and rollouts
    /// asked to run there, else the CPU.
    pub fn device(&self) -> DeviceRequest {
        match self {
            Work::Encode { request, .. } => request.device,
            Work::Train { request, .. } if request.engine == Engine::CandleCuda => {
                DeviceRequest::Cuda
            }
            Work::Evaluate(request) => request.device,
            _ => DeviceRequest::Cpu,
        }
    }
}

/// The work of `items` as one call (see [`Work::absorb`]), or `None` when
/// they cannot be done together.
pub fn folded_work(items: &[&WorkItem]) -> Option<Work> {
    let (first, rest) = items.split_first()?;
    let mut work = first.work.clone();
    rest.iter()
        .all(|item| work.absorb(&item.work))
        .then_some(work)
}

/// One unit of a study.
#[derive(Clone, Debug)]
pub struct WorkItem {
    /// Unique within the study and stable across runs, e.g.
    /// `train/pixels/drawer-open/te/seed0`.
    pub id: String,
    pub stage: Stage,
    /// The `study status` row it counts towards: `archive`, a PVR id,
    /// `tables`, `report.md`, `rerun`.
    pub group: String,
    /// Ids of the items whose outputs this one reads.
    pub needs: Vec<String>,
    pub inputs: Vec<PathBuf>,
    pub outputs: Vec<PathBuf>,
    pub work: Work,
    /// The share of a GPU it runs on (`[device]`); 0 for CPU work.
    pub gpus: f64,
}

/// How far an item has come, read from disk.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct Progress {
    pub done: usize,
    pub total: usize,
    /// What the counts are of (episodes, runs, files).
    pub unit: &'static str,
}

impl Progress {
    pub fn finished(&self) -> bool {
        self.done >= self.total
    }

    fn file(done: bool) -> Progress {
        Progress {
            done: done as usize,
            total: 1,
            unit: "files",
        }
    }
}

/// What the done-checks read more than once, kept between checks while the
/// files behind it are unchanged.
#[derive(Default)]
pub struct DiskState {
    /// Per log file: its (length, modification time) and, per (run, policy
    /// SHA-256), the seeds it holds.
    logs: RefCell<HashMap<PathBuf, LogIndex>>,
    /// Per cache directory: its key hash (a directory never changes key).
    key_hashes: RefCell<HashMap<PathBuf, String>>,
}

type LogIndex = (
    (u64, Option<std::time::SystemTime>),
    HashMap<(String, String), HashSet<Logged>>,
);

/// An evaluated episode of a run: its task, chunk execution and episode seed.
type Logged = (String, Option<String>, u64);

impl DiskState {
    fn logged(&self, log: &Path, out: &Path, run: &str, sha256: &str) -> HashSet<Logged> {
        let stamp = std::fs::metadata(log)
            .map(|m| (m.len(), m.modified().ok()))
            .unwrap_or((0, None));
        let mut logs = self.logs.borrow_mut();
        let stale = logs.get(log).is_none_or(|(seen, _)| *seen != stamp);
        if stale {
            let mut index: HashMap<(String, String), HashSet<Logged>> = HashMap::new();
            for row in episodes::read_log_of(log, out).unwrap_or_default() {
                index
                    .entry((row.run, row.policy_sha256))
                    .or_default()
                    .insert((row.task, row.chunk_execution, row.episode_seed));
            }
            logs.insert(log.to_path_buf(), (stamp, index));
        }
        logs.get(log)
            .and_then(|(_, index)| index.get(&(run.to_string(), sha256.to_string())))
            .cloned()
            .unwrap_or_default()
    }

    fn key_hash(&self, cache: &Path) -> Option<String> {
        if let Some(hash) = self.key_hashes.borrow().get(cache) {
            return Some(hash.clone());
        }
        let hash = crate::cache::Cache::open(cache).ok()?.manifest.key_hash;
        self.key_hashes
            .borrow_mut()
            .insert(cache.to_path_buf(), hash.clone());
        Some(hash)
    }
}

/// An item as `study status --json` lists it: what a scheduler or a cost
/// projection (bench/ray_projection.py) needs of it.
#[derive(Clone, Debug, Serialize)]
pub struct ItemListing {
    pub id: String,
    pub stage: Stage,
    pub group: String,
    pub needs: Vec<String>,
    pub outputs: Vec<PathBuf>,
    pub gpus: f64,
    pub progress: Progress,
    /// A training's policy type and Adam steps per run (its runs are `progress.total`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub policy: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub steps: Option<usize>,
    /// The tasks a training's policy learns (several for a multi-task policy).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tasks: Option<usize>,
    /// The CPU cores a training keeps busy (what a Ray task of it asks for).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cores: Option<u32>,
}

impl WorkItem {
    /// The item with its progress on disk, as `study status --json` lists it.
    pub fn listing(&self, disk: &DiskState) -> Result<ItemListing> {
        let train = match &self.work {
            Work::Train { request, .. } => Some(request),
            _ => None,
        };
        Ok(ItemListing {
            id: self.id.clone(),
            stage: self.stage,
            group: self.group.clone(),
            needs: self.needs.clone(),
            outputs: self.outputs.clone(),
            gpus: self.gpus,
            progress: self.progress(disk)?,
            policy: train.map(|r| r.policy.to_string()),
            steps: train.map(|r| r.hyperparameters.steps),
            tasks: train.map(|r| r.task_set().len()),
            cores: train.map(|_| self.work.training_cores()),
        })
    }

    /// "train pixels drawer-open te seed0": the id as a line of progress.
    pub fn label(&self) -> String {
        self.id.replace('/', " ")
    }

    /// The item's progress, read from its outputs on disk. An error is a
    /// finding that no run can fix (an archive recorded with other settings).
    pub fn progress(&self, disk: &DiskState) -> Result<Progress> {
        Ok(match &self.work {
            Work::Record(request) | Work::RequireEpisodes(request) => {
                let (done, total) = crate::record::coverage(request)?;
                Progress {
                    done,
                    total,
                    unit: "episodes",
                }
            }
            Work::Encode {
                request, expected, ..
            } => {
                let (selected, covered) = crate::encode::coverage(request);
                Progress {
                    done: covered,
                    total: if selected == 0 { *expected } else { selected },
                    unit: "episodes",
                }
            }
            Work::Metrics { request, out } => {
                Progress::file(up_to_date(out, std::slice::from_ref(&request.cache)))
            }
            Work::Probe { request, out } => {
                Progress::file(up_to_date(out, std::slice::from_ref(&request.cache)))
            }
            Work::Train {
                pvr,
                cache,
                request,
            } => {
                let done = request.seeds.iter().filter(|&&seed| {
                    let dir = request.run_dir(pvr, seed);
                    run_is_current(&dir, cache, request, disk)
                });
                Progress {
                    done: done.count(),
                    total: request.seeds.len(),
                    unit: "runs",
                }
            }
            Work::Evaluate(request) => {
                let seeds = request.seeds().unwrap_or_default();
                // Rows of a run are in its own log and its ranges', or in
                // the shared one of older studies.
                let logs = |run: &Path| {
                    let own = request
                        .per_run_logs
                        .as_ref()
                        .and_then(|root| episodes::run_log(root, run).ok());
                    match own {
                        Some(log) => episodes::logs_of_run(&request.out, &log),
                        None => vec![episodes::LOG_FILE.to_string()],
                    }
                    .into_iter()
                    .map(|log| request.out.join(log))
                    .collect::<Vec<PathBuf>>()
                };
                let (mut done, mut total) = (0, 0);
                for run in &request.runs {
                    let Some((info, sha256)) = finished_run(run) else {
                        // Not trained yet: its tasks are in its directory's name (a+b).
                        let tasks = run
                            .parent()
                            .and_then(Path::parent)
                            .and_then(Path::file_name)
                            .map_or(1, |name| name.to_string_lossy().split('+').count());
                        total += tasks * seeds.len();
                        continue;
                    };
                    let logged: HashSet<Logged> = logs(run)
                        .iter()
                        .flat_map(|log| {
                            let id = episodes::run_id(run, &request.out);
                            disk.logged(log, &request.out, &id, &sha256)
                        })
                        .collect();
                    let chunk = info
                        .policy
                        .acts_in_chunks()
                        .then(|| request.chunk_execution.to_string());
                    for task in info.task_list() {
                        total += seeds.len();
                        done += seeds
                            .iter()
                            .filter(|&&seed| logged.contains(&(task.clone(), chunk.clone(), seed)))
                            .count();
                    }
                }
                Progress {
                    done,
                    total,
                    unit: "episodes",
                }
            }
            Work::EvaluationTables(request) => {
                let logs = episodes::log_files(&request.out);
                Progress::file(
                    up_to_date(&request.out.join(episodes::EPISODES_FILE), &logs)
                        && up_to_date(&request.out.join(episodes::SUMMARY_MARKDOWN_FILE), &logs),
                )
            }
            Work::Report(_) | Work::Inspect(_) => {
                let (output, inputs) = (&self.outputs[0], &self.inputs);
                Progress::file(up_to_date(output, inputs))
            }
        })
    }
}

/// Whether `dir` holds a finished run of `request`'s settings on the cache's
/// current key (what `train` would skip; a run of other settings is not
/// done: training it reports the conflict).
fn run_is_current(dir: &Path, cache: &Path, request: &BcRequest, disk: &DiskState) -> bool {
    let Ok(info) = read_run(dir) else {
        return false;
    };
    dir.join(&info.weights).is_file()
        && info.task == crate::policy::train::task_set_name(&request.task_set())
        && info.policy == request.policy
        && info.task_conditioning == request.task_conditioning
        && info.augmentation == request.augmentation
        && info.hyperparameters.without_logging() == request.hyperparameters.without_logging()
        && disk.key_hash(cache).as_deref() == Some(info.cache.key_hash.as_str())
}

/// A finished run's description and the SHA-256 of its policy weights.
fn finished_run(run: &Path) -> Option<(crate::policy::RunInfo, String)> {
    let info = read_run(run).ok()?;
    let sha256 = crate::digest::file_sha256(&run.join(&info.weights)).ok()?;
    Some((info, sha256))
}

impl BcRequest {
    /// Whether `other` is this request with other seeds.
    fn same_but_seeds(&self, other: &BcRequest) -> bool {
        self.task_set() == other.task_set()
            && self.policy == other.policy
            && self.task_conditioning == other.task_conditioning
            && self.augmentation == other.augmentation
            && self.hyperparameters == other.hyperparameters
            && self.out == other.out
            && self.overwrite == other.overwrite
            && self.engine == other.engine
    }
}

impl Study {
    /// Every item of the study, in dependency order, with its archive and
    /// caches where `located` found them. `workers`: processes for recording
    /// and evaluation (`None`: the study file's, else one per core).
    /// What `pvrkit record` is asked for to record `task`'s episodes into the study's archive.
    pub fn record_request(&self, task: &str, workers: Option<u32>) -> RecordRequest {
        let settings = &self.archive;
        RecordRequest {
            suite: settings.suite,
            tasks: vec![task.to_string()],
            train_episodes: settings.train_episodes,
            test_episodes: settings.test_episodes,
            cameras: vec![settings.camera.clone()],
            image_size: settings.image_size,
            max_steps: settings.max_steps,
            render: settings.render.clone(),
            workers,
            ..RecordRequest::new(self.archive_dir())
        }
    }

    pub fn work_items(&self, located: &Located, workers: Option<u32>) -> Vec<WorkItem> {
        let workers = workers.or(self.workers);
        let cache_dir = |pvr: &str| located.cache_dir(pvr);
        let settings = &self.archive;
        let archive = self.archive_dir();
        let mut items = Vec::new();

        let mut recorded = Vec::new();
        for task in &settings.tasks {
            let id = format!("record/{task}");
            recorded.push(id.clone());
            items.push(WorkItem {
                gpus: 0.0,
                id,
                stage: Stage::Record,
                group: "archive".into(),
                needs: Vec::new(),
                inputs: Vec::new(),
                outputs: vec![archive.join(task)],
                work: (if settings.record {
                    Work::Record
                } else {
                    Work::RequireEpisodes
                })(self.record_request(task, workers)),
            });
        }
        let expected =
            settings.tasks.len() * (settings.train_episodes + settings.test_episodes) as usize;

        let shards = self.encode_shards();
        for pvr in &self.pvrs {
            for (shard, id) in self.encode_ids(&pvr.id).into_iter().enumerate() {
                let k = shard as u64 + 1;
                // The episodes each shard holds, before there is an archive to count.
                let share = |k: u64| (expected as u64 * k / shards) as usize;
                items.push(WorkItem {
                    gpus: 0.0,
                    id,
                    stage: Stage::Encode,
                    group: pvr.id.clone(),
                    needs: recorded.clone(),
                    inputs: vec![archive.clone()],
                    outputs: vec![cache_dir(&pvr.id)],
                    work: Work::Encode {
                        request: EncodeRequest {
                            weights: pvr.weights.clone(),
                            camera: Some(settings.camera.clone()),
                            tasks: settings.tasks.clone(),
                            wait_for_lock: true,
                            device: self.device.encode,
                            precision: self.device.precision,
                            shard: (shards > 1).then_some((k, shards)),
                            ..EncodeRequest::new(archive.clone(), &pvr.id, cache_dir(&pvr.id))
                        },
                        expected: share(k) - share(k - 1),
                        timing: self.layout().encode_timing_file(&pvr.id, (k, shards)),
                    },
                });
            }
        }
        let encoded = |pvr: &str| self.encode_ids(pvr);

        // Each PVR's features, and (§V-B) the policy's inputs with each
        // augmentation; a timestep encoding alone (it depends on the episode lengths
        // only, so the first PVR's cache serves).
        for pvr in &self.pvrs {
            let augmented = self
                .augmentations_of(pvr)
                .into_iter()
                .filter(|a| *a != Augmentation::None);
            for augmentation in std::iter::once(Augmentation::None).chain(augmented) {
                let measured = Measured {
                    augmentation,
                    only_augmentation: false,
                };
                items.push(self.metrics_item(
                    &pvr.id,
                    &cache_dir(&pvr.id),
                    measured,
                    &settings.tasks,
                ));
            }
        }
        if let Some(first) = self.pvrs.first() {
            let encodings = self.all_augmentations().into_iter();
            for augmentation in encodings.filter(|a| a.is_timestep_encoding()) {
                let measured = Measured {
                    augmentation,
                    only_augmentation: true,
                };
                items.push(self.metrics_item(
                    &first.id,
                    &cache_dir(&first.id),
                    measured,
                    &settings.tasks,
                ));
            }
        }
        for pvr in &self.pvrs {
            let out = self.probe_file(&pvr.id);
            let mut request = ProbeRequest::new(cache_dir(&pvr.id));
            request.config.seeds = (0..self.probe.seeds).collect();
            request.config.steps = self.probe.steps;
            request.tasks = settings.tasks.clone();
            items.push(WorkItem {
                gpus: 0.0,
                id: format!("probe/{}", pvr.id),
                stage: Stage::Probe,
                group: pvr.id.clone(),
                needs: encoded(&pvr.id),
                inputs: vec![cache_dir(&pvr.id)],
                outputs: vec![out.clone()],
                work: Work::Probe { request, out },
            });
        }

        let cells = self.train_cells();
        for cell in &cells {
            let request = self.train_request(cell);
            items.push(WorkItem {
                gpus: 0.0,
                id: self.train_id(cell),
                stage: Stage::Train,
                group: cell.pvr.clone(),
                needs: encoded(&cell.pvr),
                inputs: vec![cache_dir(&cell.pvr)],
                outputs: vec![self.run_dir(cell)],
                work: Work::Train {
                    pvr: cell.pvr.clone(),
                    cache: cache_dir(&cell.pvr),
                    request,
                },
            });
        }

        let weights: BTreeMap<String, PathBuf> = self
            .pvrs
            .iter()
            .filter_map(|p| Some((p.id.clone(), p.weights.clone()?)))
            .collect();
        let evaluation = |runs: Vec<PathBuf>, tables: bool| EvaluateRequest {
            episodes: self.evaluate.episodes,
            workers,
            weights: weights.clone(),
            tables,
            chunk_execution: self.chunk_execution(),
            device: self.device.evaluate,
            per_run_logs: Some(self.runs_dir()),
            places: episodes::KnownPlaces {
                caches: located.caches.clone(),
                archive: Some(archive.clone()),
            },
            ..EvaluateRequest::new(runs, self.eval_dir())
        };
        let mut evaluated = Vec::new();
        for cell in &cells {
            let train_id = self.train_id(cell);
            let run_log = episodes::run_log(&self.runs_dir(), &self.run_dir(cell))
                .unwrap_or_else(|_| episodes::LOG_FILE.into());
            let ranges = self.evaluation_ranges();
            for &(first, upto) in &ranges {
                let mut id = format!("evaluate/{}", train_id.trim_start_matches("train/"));
                if ranges.len() > 1 {
                    id.push_str(&format!("/episodes-{first}-{upto}"));
                }
                evaluated.push(id.clone());
                items.push(WorkItem {
                    gpus: 0.0,
                    id,
                    stage: Stage::Evaluate,
                    group: cell.pvr.clone(),
                    needs: vec![train_id.clone()],
                    inputs: vec![self.run_dir(cell)],
                    outputs: vec![self.eval_dir().join(episodes::part_log(&run_log, first))],
                    work: Work::Evaluate(EvaluateRequest {
                        first_episode: first,
                        episodes: upto - first,
                        ..evaluation(vec![self.run_dir(cell)], false)
                    }),
                });
            }
        }
        let all_runs: Vec<PathBuf> = cells.iter().map(|cell| self.run_dir(cell)).collect();
        items.push(WorkItem {
            gpus: 0.0,
            id: "evaluate/tables".into(),
            stage: Stage::Evaluate,
            group: "tables".into(),
            needs: evaluated,
            inputs: vec![self.eval_dir().join(episodes::LOGS_DIR)],
            outputs: vec![
                self.eval_dir().join(episodes::EPISODES_FILE),
                self.eval_dir().join(episodes::SUMMARY_FILE),
                self.eval_dir().join(episodes::SUMMARY_MARKDOWN_FILE),
            ],
            work: Work::EvaluationTables(evaluation(all_runs, true)),
        });

        let mut before_report: Vec<String> = items
            .iter()
            .filter(|item| matches!(item.stage, Stage::Metrics | Stage::Probe))
            .map(|item| item.id.clone())
            .collect();
        before_report.push("evaluate/tables".into());
        let report_dir = self.report_dir();
        items.push(WorkItem {
            gpus: 0.0,
            id: "report".into(),
            stage: Stage::Report,
            group: crate::report::MARKDOWN_FILE.into(),
            needs: before_report,
            inputs: vec![
                self.eval_dir(),
                self.layout().metrics_dir(),
                self.layout().probe_dir(),
            ],
            outputs: vec![
                report_dir.join(crate::report::MARKDOWN_FILE),
                report_dir.join(crate::report::HTML_FILE),
            ],
            work: Work::Report(ReportRequest {
                results: self.out.clone(),
                out: report_dir,
                options: Default::default(),
            }),
        });

        let caches: Vec<PathBuf> = self.pvrs.iter().map(|p| cache_dir(&p.id)).collect();
        let all_encoded: Vec<String> = self.pvrs.iter().flat_map(|p| encoded(&p.id)).collect();
        for (episode, file) in self.inspect_files() {
            items.push(WorkItem {
                gpus: 0.0,
                id: format!("inspect/{episode}"),
                stage: Stage::Inspect,
                group: "rerun".into(),
                needs: all_encoded.clone(),
                inputs: caches.clone(),
                outputs: vec![file.clone()],
                work: Work::Inspect(InspectRequest {
                    archive: archive.clone(),
                    caches: caches.clone(),
                    episodes: vec![episode],
                    out: file,
                }),
            });
        }
        for item in &mut items {
            if item.work.device() == DeviceRequest::Cuda {
                item.gpus = self.device.gpus_per_item;
            }
        }
        items
    }

    /// Work items per PVR's encode: `[encode] shards`, else one per
    /// `ENCODE_SHARD_EPISODES` of the archive's episodes.
    pub fn encode_shards(&self) -> u64 {
        let settings = &self.archive;
        let episodes = settings.tasks.len() as u64
            * u64::from(settings.train_episodes + settings.test_episodes);
        self.encode
            .shards
            .unwrap_or_else(|| episodes.div_ceil(crate::defaults::ENCODE_SHARD_EPISODES))
            .max(1)
    }

    /// The ids of `pvr`'s encode items: `encode/<pvr>`, or with shards
    /// `encode/<pvr>/shard-<k>-of-<n>`.
    fn encode_ids(&self, pvr: &str) -> Vec<String> {
        match self.encode_shards() {
            1 => vec![format!("encode/{pvr}")],
            n => (1..=n)
                .map(|k| format!("encode/{pvr}/shard-{k}-of-{n}"))
                .collect(),
        }
    }

    /// The episode ranges (first, end) of each run's evaluation items:
    /// `[evaluate] episodes_per_item` at a time, else one range.
    fn evaluation_ranges(&self) -> Vec<(u32, u32)> {
        let total = self.evaluate.episodes;
        let step = self
            .evaluate
            .episodes_per_item
            .unwrap_or(total)
            .clamp(1, total.max(1));
        (0..total)
            .step_by(step as usize)
            .map(|first| (first, (first + step).min(total)))
            .collect()
    }

    /// The metrics of `pvr`'s cache with an augmentation (or of it alone).
    fn metrics_item(
        &self,
        pvr: &str,
        cache: &Path,
        measured: Measured,
        tasks: &[String],
    ) -> WorkItem {
        let name = super::metrics_name(pvr, measured);
        let out = self.layout().metrics_file(&name);
        WorkItem {
            gpus: 0.0,
            id: format!("metrics/{name}"),
            stage: Stage::Metrics,
            group: if measured.only_augmentation {
                name.clone()
            } else {
                pvr.to_string()
            },
            needs: self.encode_ids(pvr),
            inputs: vec![cache.to_path_buf()],
            outputs: vec![out.clone()],
            work: Work::Metrics {
                request: MetricsRequest {
                    tasks: tasks.to_vec(),
                    measured,
                    ..MetricsRequest::new(cache.to_path_buf())
                },
                out,
            },
        }
    }

    /// Every stage's progress, per status row (stage and group), read from
    /// the output directory alone through the items' done-checks.
    pub fn status(&self) -> Result<Vec<StageStatus>> {
        let disk = DiskState::default();
        let mut rows: Vec<StageStatus> = Vec::new();
        for item in self.work_items(&self.locate(false)?, None) {
            let progress = item.progress(&disk)?;
            let shared = item
                .outputs
                .iter()
                .any(|output| !output.starts_with(&self.out));
            match rows
                .iter_mut()
                .find(|row| row.stage == item.stage && row.item == item.group)
            {
                Some(row) => {
                    row.progress.done += progress.done;
                    row.progress.total += progress.total;
                    row.shared |= shared;
                }
                None => rows.push(StageStatus {
                    stage: item.stage,
                    item: item.group.clone(),
                    progress,
                    shared,
                }),
            }
        }
        Ok(rows)
    }
}

impl Study {
    /// `train/<the run directory under OUT/runs>`, e.g. `train/pixels/drawer-open/te/seed0`.
    fn train_id(&self, cell: &super::TrainCell) -> String {
        let dir = self.run_dir(cell);
        let relative = dir.strip_prefix(self.runs_dir()).unwrap_or(&dir);
        let parts: Vec<String> = relative
            .components()
            .map(|c| c.as_os_str().to_string_lossy().into_owned())
            .collect();
        format!("train/{}", parts.join("/"))
    }
}

/// How far one status row (a stage's items of one group) has come.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct StageStatus {
    pub stage: Stage,
    /// The items' group: `archive`, a PVR id, `tables`, …
    pub item: String,
    /// The sum over its items.
    pub progress: Progress,
    /// Its outputs lie outside the study's directory, in an archive or a
    /// cache store other studies share: `study status` says "reused" when done.
    pub shared: bool,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> Study {
        Study::parse(super::super::tests::SMALL, Path::new("studies/small.toml")).unwrap()
    }

    /// Where `locate` would find the caches, without hashing weights files.
    fn located(study: &Study) -> Located {
        Located {
            archive_id: None,
            caches: study
                .pvrs
                .iter()
                .map(|p| (p.id.clone(), study.cache_root().join(&p.id)))
                .collect(),
            ..Located::default()
        }
    }

    /// The small study with `table` added is refused, saying `said`.
    fn assert_refused(table: &str, said: &str) {
        let text = format!("{}\n{table}\n", super::super::tests::SMALL);
        let error = Study::parse(&text, Path::new("s.toml"))
            .unwrap_err()
            .to_string();
        assert!(error.contains(said), "{error}");
    }

    #[test]
    fn device_settings_reach_the_requests_and_gpu_items_ask_for_their_share() {
        let text = super::super::tests::SMALL.replace(
            "name = \"small\"",
            "name = \"small\"\ndevice = \"cuda\"\n[device]\nevaluate = \"cpu\"\n\
             dtype = \"bf16\"\ngpus_per_item = 0.5",
        );
        let study = Study::parse(&text, Path::new("studies/small.toml")).unwrap();
        let items = study.work_items(&located(&study), None);
        let gpus = |stage: Stage| -> Vec<f64> {
            let mut shares: Vec<f64> = items
                .iter()
                .filter(|i| i.stage == stage)
                .map(|i| i.gpus)
                .collect();
            shares.dedup();
            shares
        };
        assert_eq!(gpus(Stage::Encode), [0.5]);
        assert_eq!(gpus(Stage::Train), [0.5]);
        assert_eq!(
            gpus(Stage::Evaluate),
            [0.0],
            "evaluate = \"cpu\" over the study's cuda"
        );
        assert_eq!(gpus(Stage::Metrics), [0.0]);
        for item in &items {
            match &item.work {
                Work::Encode { request, .. } => {
                    assert_eq!(request.device, DeviceRequest::Cuda);
                    assert_eq!(request.precision, crate::encoders::Precision::Bf16);
                }
                Work::Train { request, .. } => assert_eq!(request.engine, Engine::CandleCuda),
                Work::Evaluate(request) => assert_eq!(request.device, DeviceRequest::Cpu),
                _ => {}
            }
        }
        // The precision is in the caches' keys; f32 keys stay as they were.
        let key = study.cache_key(&study.pvrs[0]).unwrap();
        assert_eq!(key.preprocessing["precision"], "bf16");
        assert!(small()
            .cache_key(&small().pvrs[0])
            .unwrap()
            .preprocessing
            .get("precision")
            .is_none());

        // A study plans placements: `auto` and shares outside (0, 1] are refused.
        for (table, said) in [
            ("[device]\ntrain = \"auto\"", "[device] train = \"auto\""),
            ("[device]\ngpus_per_item = 0.0", "gpus_per_item = 0"),
            ("[device]\ngpu = \"cuda\"", "unknown field `gpu`"),
            (
                "[device]\ntrain = \"cuda\"\n[[policy]]\nkind = \"mlp-chunk\"",
                "mlp-chunk policies train on the CPU only",
            ),
        ] {
            assert_refused(table, said);
        }
    }

    #[test]
    fn a_study_expands_into_items_in_dependency_order() {
        let study = small();
        let items = study.work_items(&located(&study), None);
        let count = |stage: Stage| items.iter().filter(|i| i.stage == stage).count();
        // 2 tasks, 2 PVRs, 2 augmentations, 2 seeds.
        assert_eq!(count(Stage::Record), 2);
        assert_eq!(count(Stage::Encode), 2);
        // Per PVR its features and with TE; TE alone once; a probe per PVR.
        assert_eq!(count(Stage::Metrics), 2 * 2 + 1);
        assert_eq!(count(Stage::Probe), 2);
        assert!(items.iter().any(|i| i.id == "metrics/r3m+te"));
        assert!(items.iter().any(|i| i.id == "metrics/te-alone"));
        assert_eq!(count(Stage::Train), 16);
        assert_eq!(count(Stage::Evaluate), 16 + 1, "one per run and the tables");
        assert_eq!(count(Stage::Report) + count(Stage::Inspect), 2);
        let mut seen = HashSet::new();
        for item in &items {
            for need in &item.needs {
                assert!(
                    seen.contains(need),
                    "{} needs {need}, listed later",
                    item.id
                );
            }
            assert!(seen.insert(item.id.clone()), "{} twice", item.id);
        }
        let train = items
            .iter()
            .find(|i| i.id == "train/r3m/button-press-wall/te/seed1")
            .expect("a train item per cell");
        assert_eq!(train.needs, ["encode/r3m"]);
        assert_eq!(
            train.outputs,
            [Path::new(
                "studies/out/small/runs/r3m/button-press-wall/te/seed1"
            )]
        );
        let Work::Evaluate(evaluate) = &items
            .iter()
            .find(|i| i.id == "evaluate/r3m/button-press-wall/te/seed1")
            .expect("an evaluate item per run")
            .work
        else {
            panic!("not an evaluation")
        };
        assert_eq!(evaluate.runs, train.outputs);
        assert!(
            !evaluate.tables,
            "the tables are written once, by their own item"
        );
        assert_eq!(
            evaluate.weights.get("r3m").map(PathBuf::as_path),
            Some(Path::new("studies/weights/r3m.pt"))
        );
    }

    #[test]
    fn encodes_split_into_shard_items_and_evaluations_into_episode_ranges() {
        let text = super::super::tests::SMALL.replace(
            "[train]",
            "[encode]\nshards = 4\n[evaluate]\nepisodes = 5\nepisodes_per_item = 2\n[train]",
        );
        let study = Study::parse(&text, Path::new("studies/small.toml")).unwrap();
        let items = study.work_items(&located(&study), None);
        let encodes: Vec<&WorkItem> = items
            .iter()
            .filter(|i| i.stage == Stage::Encode && i.group == "pixels")
            .collect();
        let ids: Vec<&str> = encodes.iter().map(|i| i.id.as_str()).collect();
        assert_eq!(
            ids,
            (1..=4)
                .map(|k| format!("encode/pixels/shard-{k}-of-4"))
                .collect::<Vec<_>>()
        );
        // 6 episodes before there is an archive: the shards' shares add up.
        let shares: Vec<usize> = encodes
            .iter()
            .map(|i| match &i.work {
                Work::Encode {
                    request, expected, ..
                } => {
                    assert_eq!(request.shard.map(|(_, n)| n), Some(4));
                    *expected
                }
                _ => unreachable!(),
            })
            .collect();
        assert_eq!(shares.iter().sum::<usize>(), 6, "{shares:?}");
        let train = items
            .iter()
            .find(|i| i.id == "train/pixels/drawer-open/none/seed0")
            .unwrap();
        assert_eq!(train.needs, ids, "training waits for every shard");
        let mut seen = HashSet::new();
        for item in &items {
            for need in &item.needs {
                assert!(
                    seen.contains(need),
                    "{} needs {need}, not listed before",
                    item.id
                );
            }
            seen.insert(item.id.clone());
        }

        let run = "evaluate/pixels/drawer-open/none/seed0";
        let ranges: Vec<(&str, u32, u32)> = items
            .iter()
            .filter(|i| i.id.starts_with(run))
            .map(|i| match &i.work {
                Work::Evaluate(r) => (i.id.as_str(), r.first_episode, r.episodes),
                _ => unreachable!(),
            })
            .collect();
        assert_eq!(
            ranges,
            [
                (&*format!("{run}/episodes-0-2"), 0, 2),
                (&*format!("{run}/episodes-2-4"), 2, 2),
                (&*format!("{run}/episodes-4-5"), 4, 1),
            ]
        );
        let tables = items.iter().find(|i| i.id == "evaluate/tables").unwrap();
        assert!(tables.needs.iter().any(|n| n == &ranges[2].0));
        // Each range writes a log of its own; the tables read them all.
        let outputs: Vec<String> = items
            .iter()
            .filter(|i| i.id.starts_with(run))
            .map(|i| i.outputs[0].file_name().unwrap().to_string_lossy().into())
            .collect();
        assert_eq!(
            outputs,
            ["seed0.jsonl", "seed0.from-2.jsonl", "seed0.from-4.jsonl"]
        );

        // Consecutive ranges of a run join into one call (the local executor's
        // folding); a gap or another run's range does not.
        let work = |id: &str| items.iter().find(|i| i.id == id).unwrap().work.clone();
        let mut joined = work(&format!("{run}/episodes-0-2"));
        assert!(!joined.absorb(&work(&format!("{run}/episodes-4-5"))));
        assert!(joined.absorb(&work(&format!("{run}/episodes-2-4"))));
        assert!(joined.absorb(&work(&format!("{run}/episodes-4-5"))));
        let Work::Evaluate(request) = &joined else {
            panic!()
        };
        assert_eq!((request.first_episode, request.episodes), (0, 5));
        assert_eq!(request.seeds().unwrap().len(), 5);
        assert!(!joined.absorb(&work("evaluate/r3m/drawer-open/none/seed0/episodes-2-4")));

        // Without [encode] the shards follow the archive's size: 6 episodes, one item.
        assert_eq!(small().encode_shards(), 1);
        for (table, said) in [
            ("[encode]\nshards = 0", "[encode] shards = 0"),
            ("[encode]\nshards = 7", "from 1 to the archive's 6 episodes"),
            (
                "[evaluate]\nepisodes_per_item = 0",
                "[evaluate] episodes_per_item = 0",
            ),
        ] {
            assert_refused(table, said);
        }
    }

    #[test]
    fn seeds_of_one_condition_fold_together_and_other_conditions_do_not() {
        let study = small();
        let items = study.work_items(&located(&study), None);
        let work = |id: &str| items.iter().find(|i| i.id == id).unwrap().work.clone();
        let mut seed0 = work("train/pixels/drawer-open/none/seed0");
        assert!(seed0.absorb(&work("train/pixels/drawer-open/none/seed1")));
        let Work::Train { request, .. } = &seed0 else {
            panic!()
        };
        assert_eq!(request.seeds, [0, 1]);
        assert!(!seed0.absorb(&work("train/pixels/drawer-open/te/seed0")));
        assert!(!seed0.absorb(&work("train/r3m/drawer-open/none/seed0")));
        assert!(!seed0.absorb(&work("evaluate/pixels/drawer-open/none/seed0")));

        let mut evaluate = work("evaluate/pixels/drawer-open/none/seed0");
        assert!(evaluate.absorb(&work("evaluate/r3m/button-press-wall/te/seed1")));
        let Work::Evaluate(request) = &evaluate else {
            panic!()
        };
        assert_eq!(request.runs.len(), 2);
        assert!(!evaluate.absorb(&work("evaluate/tables")));
    }

    #[test]
    fn done_checks_read_the_outputs_on_disk() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("s");
        let text = super::super::tests::SMALL.replace(
            "name = \"small\"",
            &format!("name = \"small\"\nout = {:?}", out.display().to_string()),
        );
        let study = Study::parse(&text, &dir.path().join("s.toml")).unwrap();
        let disk = DiskState::default();
        let items = study.work_items(&located(&study), None);
        let progress = |id: &str| {
            items
                .iter()
                .find(|i| i.id == id)
                .unwrap()
                .progress(&disk)
                .unwrap()
        };
        assert_eq!(
            progress("record/drawer-open"),
            Progress {
                done: 0,
                total: 3,
                unit: "episodes"
            }
        );
        assert_eq!(
            progress("encode/pixels").total,
            6,
            "before there is an archive: the episodes it will hold"
        );
        assert!(!progress("metrics/pixels").finished());
        // A metrics file newer than its cache is done; the cache changing
        // after it makes it stale again.
        let cache = located(&study).cache_dir("pixels");
        std::fs::create_dir_all(&cache).unwrap();
        std::fs::write(cache.join("x"), "").unwrap();
        std::thread::sleep(std::time::Duration::from_millis(20));
        std::fs::create_dir_all(study.metrics_file("pixels").parent().unwrap()).unwrap();
        std::fs::write(study.metrics_file("pixels"), "{}").unwrap();
        assert!(progress("metrics/pixels").finished());
        std::thread::sleep(std::time::Duration::from_millis(20));
        std::fs::write(cache.join("y"), "").unwrap();
        assert!(!progress("metrics/pixels").finished());
        assert_eq!(
            progress("train/pixels/drawer-open/none/seed0"),
            Progress {
                done: 0,
                total: 1,
                unit: "runs"
            }
        );
        assert_eq!(progress("evaluate/pixels/drawer-open/none/seed0").total, 50);
    }
}
