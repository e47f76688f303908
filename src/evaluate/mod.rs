//! The evaluate stage (`pvrkit evaluate`): closed-loop rollouts of trained
//! policies on the archive's test seeds.
//!
//! [`plan`] checks everything before any rollout — each run, its cache, the
//! archive the cache came from and that archive's rendering, the PVR's
//! encoder against the cache key (see `episodes`). [`execute`] hands
//! the runs to the Python rollouts (`python -m pvrkit_collect evaluate`,
//! MetaWorld stepping, the Rust policy through pyo3), which append one row per
//! finished episode to the log; an interrupted evaluation resumes from it.
//! [`write_tables`] turns the log's rows into `episodes.parquet` and the
//! summary (IQM over seeds per condition). One process at a time appends to a
//! log: [`plan`] takes the lock beside each log it will write
//! (`episodes.jsonl.lock`, the cache's `WriterLock`) and holds it to the end.

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};

use crate::cache::WriterLock;
use crate::device::DeviceRequest;
pub mod episodes;

use self::episodes::{EpisodeRow, RunSpec, Summary};
use crate::policy::ChunkExecution;
use crate::{defaults, Error, Result};

/// Which runs to roll out, on which seeds, into which evaluation directory.
#[derive(Clone, Debug, PartialEq)]
pub struct EvaluateRequest {
    /// Run directories, or directories holding them (searched recursively).
    pub runs: Vec<PathBuf>,
    /// Episodes per run, on the seeds of `split` from `first_episode` on.
    pub episodes: u32,
    /// The index of the first seed (0: the split's first): a study's
    /// episode-range items evaluate a run's seeds in parts.
    pub first_episode: u32,
    /// `test` (the archive's test seeds, never trained on) or `train`.
    pub split: String,
    /// Worker processes; `None`: one per core.
    pub workers: Option<u32>,
    /// Weights files of PVRs that have one [default: as `encode` finds them].
    pub weights: BTreeMap<String, PathBuf>,
    /// Also write every rollout as an MCAP episode under this directory.
    pub record: Option<PathBuf>,
    pub out: PathBuf,
    /// Write `episodes.parquet` and the summary of the runs asked for. A study
    /// that evaluates run by run writes them once, over all its runs.
    pub tables: bool,
    /// How transformer policies execute their action chunks (the MLP has none).
    pub chunk_execution: ChunkExecution,
    /// Where the rollout workers run the PVR encoders (the policies act on the CPU).
    pub device: DeviceRequest,
    /// `Some(runs root)`: each run's rows go to its own log
    /// (`episodes::run_log`), as a study's evaluations do; `None`: all to
    /// `episodes.jsonl`. The tables read both.
    pub per_run_logs: Option<PathBuf>,
    /// Where a study keeps the runs' caches and archive (looked in first).
    pub places: episodes::KnownPlaces,
}

impl EvaluateRequest {
    /// The paper's evaluation (src/defaults.rs) of `runs` into `out`.
    pub fn new(runs: Vec<PathBuf>, out: PathBuf) -> Self {
        EvaluateRequest {
            runs,
            episodes: defaults::EVAL_EPISODES,
            first_episode: 0,
            split: "test".into(),
            workers: None,
            weights: BTreeMap::new(),
            record: None,
            out,
            tables: true,
            chunk_execution: ChunkExecution::default(),
            device: DeviceRequest::Cpu,
            per_run_logs: None,
            places: episodes::KnownPlaces::default(),
        }
    }
}

/// A checked request: every run prepared, the seeds chosen, its logs locked.
pub struct Plan {
    pub request: EvaluateRequest,
    pub specs: Vec<RunSpec>,
    pub seeds: Vec<u64>,
    /// The device the request resolved to here (`cpu` or `cuda`), which the workers use.
    pub device: DeviceRequest,
    _lock: WriterLock,
}

/// What [`execute`] did.
pub struct Outcome {
    /// The Python rollouts' exit code (0: every episode ran).
    pub exit_code: u8,
    /// The log's rows of the runs and seeds asked for.
    pub rows: Vec<EpisodeRow>,
    /// The summary written, when the request asked for tables and rows exist.
    pub summary: Option<Summary>,
}

/// Checks the runs, their caches, archives and encoders before any rollout.
pub fn plan(request: EvaluateRequest) -> Result<Plan> {
    if request.episodes == 0 {
        return Err(Error::InvalidArgument(
            "--episodes must be at least 1".into(),
        ));
    }
    let seeds = request.seeds()?;
    // Before any rollout: a GPU asked for and missing is said once, here.
    let device = if request.device.is_gpu()? {
        DeviceRequest::Cuda
    } else {
        DeviceRequest::Cpu
    };
    // Made first: the rows name runs relative to it, through its real path.
    crate::atomic::create_dir_all(&request.out)?;
    let specs = prepare(&request, true)?;
    let lock = lock_logs(&request.out, &specs)?;
    Ok(Plan {
        request,
        specs,
        seeds,
        device,
        _lock: lock,
    })
}

/// The lock of every log the specs append to (`<log>.lock` beside it), in
/// name order. Without it two evaluations of one log would both roll out
/// every episode missing from it, and each would take the other's line being
/// written for one a crash cut off, and cut it.
fn lock_logs(out: &Path, specs: &[RunSpec]) -> Result<WriterLock> {
    let logs: std::collections::BTreeSet<&str> = specs.iter().map(|s| s.log.as_str()).collect();
    let mut lock_files = Vec::new();
    for log in logs {
        let path = out.join(format!("{log}.lock"));
        if let Some(dir) = path.parent() {
            crate::atomic::create_dir_all(dir)?;
        }
        lock_files.push(path);
    }
    WriterLock::acquire_files(lock_files)
}

impl EvaluateRequest {
    /// The episode seeds the request asks for.
    pub fn seeds(&self) -> Result<Vec<u64>> {
        let upto = self
            .first_episode
            .checked_add(self.episodes)
            .ok_or_else(|| {
                Error::InvalidArgument(format!(
                    "--episodes {}..: {} more episodes run past the last seed",
                    self.first_episode, self.episodes
                ))
            })?;
        let seeds = crate::archive::split_seeds(&self.split, upto).ok_or_else(|| {
            Error::InvalidArgument(format!("--split {}: expected test or train", self.split))
        })?;
        Ok(seeds[self.first_episode as usize..].to_vec())
    }
}

/// Every run of the request, ready to roll out; with `check_encoders`, each
/// PVR's weights (once per cache key) are found, hashed and checked against the key.
fn prepare(request: &EvaluateRequest, check_encoders: bool) -> Result<Vec<RunSpec>> {
    let mut specs = Vec::new();
    let mut checked_encoders = HashSet::new();
    let mut preparer = episodes::RunPreparer::new(request.places.clone());
    for dir in &episodes::find_runs(&request.runs)? {
        let (info, mut run_specs) =
            preparer.prepare(dir, &request.out, &request.weights, request.chunk_execution)?;
        if let Some(root) = &request.per_run_logs {
            let log = episodes::part_log(&episodes::run_log(root, dir)?, request.first_episode);
            for spec in &mut run_specs {
                spec.log.clone_from(&log);
            }
        }
        if check_encoders
            && checked_encoders.insert((info.pvr.clone(), info.cache.key_hash.clone()))
        {
            let file = request.weights.get(&info.pvr).map(PathBuf::as_path);
            // The weights' hash and the key, at the cache's precision: what the
            // workers' encoders will be (built there, on their device).
            let precision = crate::encoders::Precision::of_key(&info.cache.key.preprocessing);
            let identity = crate::encoders::identify(&info.pvr, file, precision)?;
            crate::policy::act::check_encoder(dir, &info.cache.key, &info.pvr, &identity)?;
        }
        specs.extend(run_specs);
    }
    Ok(specs)
}

/// Runs the rollouts still missing from the log (progress on the inherited
/// terminal), then writes the tables of whatever finished, an interrupted
/// run included.
pub fn execute(plan: &Plan) -> Result<Outcome> {
    let request = &plan.request;
    let out = &request.out;
    crate::atomic::create_dir_all(out)?;
    let spec_file =
        tempfile::NamedTempFile::new().map_err(|e| Error::io(std::env::temp_dir(), e))?;
    // Rows of these runs may be in their other ranges' logs too (a study's
    // split evaluation joined again): the workers skip what those hold.
    let mut read_logs: Vec<String> = plan
        .specs
        .iter()
        .flat_map(|spec| episodes::logs_of_run(out, &spec.log))
        .collect();
    read_logs.sort();
    read_logs.dedup();
    let spec = serde_json::json!({
        "runs": plan.specs,
        "episode_seeds": plan.seeds,
        "device": plan.device,
        "read_logs": read_logs,
    });
    crate::atomic::write_json(spec_file.path(), &spec)?;
    let mut collect_args = vec![
        "evaluate".to_string(),
        "--spec".into(),
        spec_file.path().display().to_string(),
        "--out".into(),
        out.display().to_string(),
    ];
    if let Some(workers) = request.workers {
        collect_args.extend(["--workers".into(), workers.to_string()]);
    }
    let descriptor_file = crate::proto::descriptor_set_file()?;
    if let Some(record) = &request.record {
        collect_args.extend([
            "--record".into(),
            record.display().to_string(),
            "--descriptor-set".into(),
            descriptor_file.path().display().to_string(),
        ]);
    }
    let status = crate::python::run_collect(&collect_args, &[])?;

    let rows = rows_asked_for(out, &plan.specs, &plan.seeds)?;
    let summary = if request.tables && !rows.is_empty() {
        Some(write_tables(out, &rows)?)
    } else {
        None
    };
    let exit_code = crate::python::exit_code(status, "the Python evaluation")?;
    let expected = plan.specs.len() * plan.seeds.len();
    if exit_code == 0 && rows.len() < expected {
        return Err(Error::BadEvaluation {
            path: out.to_path_buf(),
            reason: format!("only {} of {expected} episodes are in its logs", rows.len()),
        });
    }
    Ok(Outcome {
        exit_code,
        rows,
        summary,
    })
}

/// Writes the tables over every run and seed of `request` that the log of
/// `request.out` holds (no rollouts): how a study that evaluates run by run
/// writes them once at the end. Returns the rows' count and the summary, or
/// `None` when the log holds none of them.
pub fn tables(request: &EvaluateRequest) -> Result<Option<(usize, Summary)>> {
    let rows = rows_asked_for(&request.out, &prepare(request, false)?, &request.seeds()?)?;
    if rows.is_empty() {
        return Ok(None);
    }
    Ok(Some((rows.len(), write_tables(&request.out, &rows)?)))
}

/// The logs' rows for these runs (at their current weights), tasks, chunk
/// executions and seeds, one per (run, task, chunk execution, seed), in that order.
pub fn rows_asked_for(out: &Path, specs: &[RunSpec], seeds: &[u64]) -> Result<Vec<EpisodeRow>> {
    let wanted: HashSet<(&str, &str, &str, Option<&str>)> = specs
        .iter()
        .map(|s| {
            (
                s.run_id.as_str(),
                s.policy_sha256.as_str(),
                s.task.as_str(),
                s.chunk_execution.as_deref(),
            )
        })
        .collect();
    let seeds: HashSet<u64> = seeds.iter().copied().collect();
    type Key = (String, String, Option<String>, u64);
    let mut rows: BTreeMap<Key, EpisodeRow> = BTreeMap::new();
    for row in episodes::read_logs(out)? {
        let key = (
            row.run.as_str(),
            row.policy_sha256.as_str(),
            row.task.as_str(),
            row.chunk_execution.as_deref(),
        );
        if wanted.contains(&key) && seeds.contains(&row.episode_seed) {
            let key = (
                row.run.clone(),
                row.task.clone(),
                row.chunk_execution.clone(),
                row.episode_seed,
            );
            rows.insert(key, row);
        }
    }
    Ok(rows.into_values().collect())
}

/// `episodes.parquet`, `summary.json` and `summary.md` of `rows` in `out`.
pub fn write_tables(out: &Path, rows: &[EpisodeRow]) -> Result<Summary> {
    episodes::write_episodes(rows, &out.join(episodes::EPISODES_FILE))?;
    let summary = episodes::summarize(rows)?;
    crate::atomic::write_json(
        &out.join(episodes::SUMMARY_FILE),
        &serde_json::json!({
            "pvrkit_version": crate::VERSION,
            "episodes": rows.len(),
            "runs": summary.runs,
            "conditions": summary.conditions,
        }),
    )?;
    crate::atomic::write_atomically(
        &out.join(episodes::SUMMARY_MARKDOWN_FILE),
        summary_markdown(&summary).as_bytes(),
    )?;
    Ok(summary)
}

/// The summary as Markdown tables (summary.md).
pub fn summary_markdown(summary: &Summary) -> String {
    use crate::report::markdown_table;
    let conditions: Vec<Vec<String>> = summary
        .conditions
        .iter()
        .map(|c| {
            vec![
                c.pvr.clone(),
                c.task.clone(),
                policy_label(&c.policy, c.chunk_execution.as_deref()),
                c.augmentation.clone(),
                c.seeds.to_string(),
                format!("{:.3}", c.iqm_success),
                format!("{:.3}", c.mean_success),
                format!("{:.3}..{:.3}", c.min_success, c.max_success),
            ]
        })
        .collect();
    let runs: Vec<Vec<String>> = summary
        .runs
        .iter()
        .map(|r| {
            vec![
                r.run.clone(),
                r.task.clone(),
                r.episodes.to_string(),
                r.successes.to_string(),
                format!("{:.3}", r.success_rate),
            ]
        })
        .collect();
    format!(
        "## Success per condition (IQM over seeds)\n\n{}\n{}## Success per run\n\n{}",
        markdown_table(
            &[
                "pvr",
                "task",
                "policy",
                "augmentation",
                "seeds",
                "IQM success",
                "mean",
                "range"
            ],
            &conditions
        ),
        task_averages(summary),
        markdown_table(
            &["run", "task", "episodes", "successes", "success rate"],
            &runs
        )
    )
}

/// `mlp`, or `ct (receding)`: the policy and how it executed its chunks.
pub fn policy_label(policy: &str, chunk_execution: Option<&str>) -> String {
    match chunk_execution {
        Some(mode) => format!("{policy} ({mode})"),
        None => policy.to_string(),
    }
}

/// For runs rolled out on several tasks (multi-task policies): the mean
/// over their tasks of each condition's IQM success; empty when there are none.
fn task_averages(summary: &episodes::Summary) -> String {
    use crate::report::markdown_table;
    let mut tasks_of_run: BTreeMap<&str, HashSet<&str>> = BTreeMap::new();
    for run in &summary.runs {
        tasks_of_run.entry(&run.run).or_default().insert(&run.task);
    }
    if tasks_of_run.values().all(|tasks| tasks.len() < 2) {
        return String::new();
    }
    type Condition = (String, String, String, Option<String>);
    let mut by_condition: BTreeMap<Condition, Vec<f64>> = BTreeMap::new();
    for c in &summary.conditions {
        let key = (
            c.pvr.clone(),
            c.policy.clone(),
            c.augmentation.clone(),
            c.chunk_execution.clone(),
        );
        by_condition.entry(key).or_default().push(c.iqm_success);
    }
    let rows: Vec<Vec<String>> = by_condition
        .into_iter()
        .map(|((pvr, policy, augmentation, chunk), iqms)| {
            vec![
                pvr,
                policy_label(&policy, chunk.as_deref()),
                augmentation,
                iqms.len().to_string(),
                format!("{:.3}", iqms.iter().sum::<f64>() / iqms.len() as f64),
            ]
        })
        .collect();
    format!(
        "## Success averaged over tasks (mean of the tasks' IQM)\n\n{}\n",
        markdown_table(
            &["pvr", "policy", "augmentation", "tasks", "mean IQM success"],
            &rows
        )
    )
}
