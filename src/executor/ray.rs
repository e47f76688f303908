//! The Ray executor: every item that is not done becomes a Ray task on a
//! cluster (or on a Ray started for the run), which runs `pvrkit study run
//! STUDY --item ID` as a subprocess on whichever node Ray picks.
//!
//! This side plans: it reads the done-checks, drops what is done, and writes
//! the items left with their dependencies and resources into a plan file.
//! Ray itself is driven from Python (`python -m pvrkit_collect ray-run`,
//! python/collect/pvrkit_collect/ray_run.py): it submits an item once the
//! items it needs have finished, retries an item whose worker or node died,
//! reports a failing item and goes on with the others, and prints one JSON
//! event per line, which are turned into the observer's calls here.
//!
//! Evaluation items with few episodes are folded, several to a task, as the
//! local executor folds them (`Work::absorb`): each task starts a `pvrkit`
//! and a Python worker (MuJoCo, a GL context), which would otherwise be a
//! large share of a two-episode item (see `FOLD_EPISODES`).
//!
//! Every item writes its outputs atomically and skips finished work, so a
//! retried item redoes only what it had not finished. The study's `out`
//! directory must be on storage every node sees; the driver checks that with
//! a probe task per node before it submits anything.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use serde::{Deserialize, Serialize};

use super::{Context, Executor, Observer, Runner, Summary};
use crate::study::{DiskState, Stage, Work, WorkItem};
use crate::{Error, Result};

/// The plan the Python driver reads.
pub const PLAN_FILE: &str = "plan.json";
/// Where the driver keeps each item's state (`pvrkit study status` shows it).
pub const STATUS_FILE: &str = ".ray-run.json";
/// Each item's output (its `pvrkit` subprocess's stdout and stderr), by id.
pub const LOGS_DIR: &str = "logs/ray";

/// How to reach Ray and how to run the items.
#[derive(Clone, Debug)]
pub struct Ray {
    /// The study file each item's `pvrkit study run --item` reads, as the
    /// user named it: every item runs in `cwd`, so that each output names
    /// its paths exactly as the local executor's do.
    pub study_file: PathBuf,
    /// The directory the items run in (on every node: shared storage).
    pub cwd: PathBuf,
    /// The study's output directory (shared by every node).
    pub out: PathBuf,
    /// `auto`, `HOST:PORT` or `ray://HOST:PORT`; `None`: a local Ray just for this run.
    pub address: Option<String>,
    /// CPUs of the local Ray (`None`: all of this machine's).
    pub local_cpus: Option<u32>,
    /// Worker processes of each record and evaluate item, and the CPUs Ray
    /// reserves for it.
    pub item_workers: u32,
    /// Retries of an item whose worker or node died.
    pub max_retries: u32,
}

/// The Ray executor's options (`pvrkit study run --executor ray`).
#[derive(Clone, Debug, Default, clap::Args)]
pub struct RayOptions {
    /// The Ray cluster (`--executor ray`): `auto` for the one `ray start
    /// --head` made on this machine, or HOST:PORT of its head; without it,
    /// a local Ray is started for the run and stopped after it.
    #[arg(long, value_name = "ADDRESS")]
    pub address: Option<String>,
    /// CPUs of the local Ray started without --address [default: all].
    #[arg(long, value_name = "N")]
    pub ray_cpus: Option<u32>,
}

impl Ray {
    /// The executor for the study of `context`, run from this directory.
    pub fn new(options: &RayOptions, context: &Context) -> Result<Ray> {
        let cwd = std::env::current_dir().map_err(|e| Error::io(".", e))?;
        Ok(Ray {
            study_file: context.study_file.clone(),
            out: std::path::absolute(&context.out).map_err(|e| Error::io(&context.out, e))?,
            cwd,
            address: options.address.clone(),
            local_cpus: options.ray_cpus,
            item_workers: context.workers.unwrap_or(1),
            max_retries: 3,
        })
    }
}

/// The Ray run's progress from the driver's status file: per stage, how many
/// items are done, running, failed and left, and which node runs what.
pub fn live_status(out: &Path) -> Option<String> {
    let path = out.join(STATUS_FILE);
    let status: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()?;
    let items = status.get("items")?.as_object()?;
    const STATES: [&str; 5] = ["done", "running", "submitted", "failed", "left"];
    let mut per_stage: std::collections::BTreeMap<String, [usize; 5]> = Default::default();
    let mut running = Vec::new();
    for (id, item) in items {
        let stage = item["stage"].as_str().unwrap_or("?").to_string();
        let state = match item["state"].as_str().unwrap_or("left") {
            "blocked" | "cancelled" => "failed",
            other => other,
        };
        if let Some(k) = STATES.iter().position(|s| *s == state) {
            per_stage.entry(stage).or_default()[k] += 1;
        }
        if state == "running" {
            running.push(format!(
                "  {id} on {}",
                item["node"].as_str().unwrap_or("?")
            ));
        }
    }
    let rows: Vec<Vec<String>> = per_stage
        .into_iter()
        .map(|(stage, counts)| {
            std::iter::once(stage)
                .chain(counts.iter().map(usize::to_string))
                .collect()
        })
        .collect();
    let mut text = format!(
        "ray run (nodes: {}):\n{}",
        status["nodes"]
            .as_array()
            .map(|nodes| nodes
                .iter()
                .filter_map(|n| n.as_str())
                .collect::<Vec<_>>()
                .join(", "))
            .unwrap_or_default(),
        crate::report::markdown_table(
            &["stage", "done", "running", "queued", "failed", "left"],
            &rows
        )
    );
    if !running.is_empty() {
        text += &format!("running now:\n{}\n", running.join("\n"));
    }
    Some(text)
}

#[derive(Serialize)]
struct Plan<'a> {
    study: String,
    out: String,
    logs: String,
    status_file: String,
    max_retries: u32,
    items: Vec<PlannedItem<'a>>,
}

#[derive(Serialize)]
struct PlannedItem<'a> {
    id: &'a str,
    stage: Stage,
    /// The items left that it needs (those done already are not waited for).
    needs: Vec<&'a str>,
    num_cpus: u32,
    /// The share of a GPU (`[device]`): Ray runs the task only on a node with that much free.
    num_gpus: f64,
    argv: Vec<String>,
    cwd: String,
    /// Extra environment of the subprocess: its thread pools sized to its CPUs.
    env: BTreeMap<String, String>,
}

/// One line the driver prints.
#[derive(Debug, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
enum Event {
    /// The cluster, once connected and checked.
    Cluster {
        nodes: Vec<String>,
        cpus: f64,
    },
    Submitted {
        id: String,
    },
    Finished {
        id: String,
        node: String,
    },
    Failed {
        id: String,
        reason: String,
    },
    /// Not run: an item it needs failed.
    Blocked {
        id: String,
        failed_need: String,
    },
    /// The run stopped (Ctrl-C): the items still submitted were cancelled.
    Cancelled {
        left: usize,
    },
}

/// Evaluation items fold into one Ray task until it holds this many episodes:
/// a task's start-up (~2 s) is then a few percent of it. The paper's 50
/// episodes per run make one item a task; the demo's 2 make ten.
pub const FOLD_EPISODES: u32 = 20;

/// The most items a task of `work`'s kind holds.
fn fold_limit(work: &Work) -> usize {
    match work {
        Work::Evaluate(request) => (FOLD_EPISODES / request.episodes.max(1)).max(1) as usize,
        _ => 1,
    }
}

/// Whether `a` and `b` evaluate the same runs (other episode ranges of them).
fn ranges_of_one_run(a: &Work, b: &Work) -> bool {
    matches!((a, b), (Work::Evaluate(a), Work::Evaluate(b)) if a.runs == b.runs)
}

/// One Ray task: consecutive items of one PVR (in the study's dependency
/// order) that one call does. It starts once every item's inputs are done.
struct Task<'a> {
    id: String,
    members: Vec<&'a WorkItem>,
}

/// `left` in tasks of one item each, or several where they fold.
fn tasks<'a>(left: &[&'a WorkItem]) -> Vec<Task<'a>> {
    let mut groups: Vec<(Vec<&'a WorkItem>, Work)> = Vec::new();
    for &item in left {
        if let Some((members, work)) = groups.last_mut() {
            // Only items of one PVR (`group`): a PVR whose inputs fail blocks its own tasks only.
            // Never a run's episode ranges: they were split to run side by side.
            if members.len() < fold_limit(work)
                && members[0].group == item.group
                && !ranges_of_one_run(work, &item.work)
                && work.absorb(&item.work)
            {
                members.push(item);
                continue;
            }
        }
        groups.push((vec![item], item.work.clone()));
    }
    groups
        .into_iter()
        .map(|(members, _)| Task {
            id: match members.len() {
                1 => members[0].id.clone(),
                n => format!("{}+{}", members[0].id, n - 1),
            },
            members,
        })
        .collect()
}

impl Ray {
    /// The CPUs an item asks Ray for: the workers of its recording or
    /// rollouts, the cores its training keeps busy, else one (its thread pool
    /// is sized to match).
    fn cpus(&self, item: &WorkItem) -> u32 {
        match item.stage {
            Stage::Record | Stage::Evaluate => self.item_workers,
            _ => item.work.training_cores(),
        }
    }

    fn plan<'a>(&self, tasks: &'a [Task<'a>]) -> Result<Plan<'a>> {
        let pvrkit = std::env::current_exe().map_err(|source| Error::io("pvrkit", source))?;
        let task_of: HashMap<&str, &str> = tasks
            .iter()
            .flat_map(|task| {
                task.members
                    .iter()
                    .map(|item| (item.id.as_str(), task.id.as_str()))
            })
            .collect();
        let items = tasks
            .iter()
            .map(|task| {
                let stage = task.members[0].stage;
                let cpus = task
                    .members
                    .iter()
                    .map(|item| self.cpus(item))
                    .max()
                    .unwrap_or(1);
                let threads = cpus.to_string();
                // The tasks left holding what its items need (those done are not waited for).
                let needs: HashSet<&str> = task
                    .members
                    .iter()
                    .flat_map(|item| &item.needs)
                    .filter_map(|need| task_of.get(need.as_str()).copied())
                    .filter(|need| *need != task.id)
                    .collect();
                let mut needs: Vec<&str> = needs.into_iter().collect();
                needs.sort_unstable();
                let mut argv = vec![
                    pvrkit.display().to_string(),
                    "study".into(),
                    "run".into(),
                    self.study_file.display().to_string(),
                ];
                for item in &task.members {
                    argv.extend(["--item".into(), item.id.clone()]);
                }
                argv.extend(["--workers".into(), self.item_workers.to_string()]);
                PlannedItem {
                    id: &task.id,
                    stage,
                    needs,
                    num_cpus: cpus,
                    num_gpus: task
                        .members
                        .iter()
                        .map(|item| item.gpus)
                        .fold(0.0, f64::max),
                    argv,
                    cwd: self.cwd.display().to_string(),
                    env: [("RAYON_NUM_THREADS", threads.as_str())]
                        .into_iter()
                        .map(|(k, v)| (k.to_string(), v.to_string()))
                        .collect(),
                }
            })
            .collect();
        Ok(Plan {
            study: self.study_file.display().to_string(),
            out: self.out.display().to_string(),
            logs: self.out.join(LOGS_DIR).display().to_string(),
            status_file: self.out.join(STATUS_FILE).display().to_string(),
            max_retries: self.max_retries,
            items,
        })
    }
}

impl Executor for Ray {
    fn execute(
        &self,
        items: &[WorkItem],
        _runner: &dyn Runner,
        observer: &mut dyn Observer,
    ) -> Result<Summary> {
        let disk = DiskState::default();
        let mut summary = Summary::default();
        let mut left = Vec::new();
        for item in items {
            if item.progress(&disk)?.finished() {
                observer.skipped(item);
                summary.skipped += 1;
            } else {
                left.push(item);
            }
        }
        if left.is_empty() {
            return Ok(summary);
        }
        let scratch = tempfile::tempdir().map_err(|e| Error::io(std::env::temp_dir(), e))?;
        let plan_file = scratch.path().join(PLAN_FILE);
        let tasks = tasks(&left);
        crate::atomic::write_json(&plan_file, &self.plan(&tasks)?)?;

        let python = crate::python::interpreter()?;
        let mut command = Command::new(&python);
        command
            .args(["-m", "pvrkit_collect", "ray-run", "--plan"])
            .arg(&plan_file)
            .stdout(Stdio::piped());
        match (&self.address, self.local_cpus) {
            (Some(address), _) => command.args(["--address", address]),
            (None, Some(cpus)) => command.args(["--num-cpus", &cpus.to_string()]),
            (None, None) => &mut command,
        };
        let mut driver = command.spawn().map_err(|source| Error::External {
            program: python.display().to_string(),
            reason: format!("could not start the Ray driver: {source}"),
        })?;
        let by_id: HashMap<&str, &[&WorkItem]> = tasks
            .iter()
            .map(|task| (task.id.as_str(), task.members.as_slice()))
            .collect();
        let mut failures: Vec<String> = Vec::new();
        let mut cancelled = None;
        if let Some(stdout) = driver.stdout.take() {
            for line in std::io::BufReader::new(stdout).lines() {
                let line = line.map_err(|source| Error::io("the Ray driver's output", source))?;
                // Anything that is not an event (a library's print) passes through.
                let Ok(event) = serde_json::from_str::<Event>(&line) else {
                    eprintln!("{line}");
                    continue;
                };
                let item = |id: &str| by_id.get(id).copied();
                match event {
                    Event::Cluster { nodes, cpus } => eprintln!(
                        "ray: {} node(s), {cpus} CPUs: {}",
                        nodes.len(),
                        nodes.join(", ")
                    ),
                    Event::Submitted { id } => {
                        if let Some(members) = item(&id) {
                            observer.started(members);
                        }
                    }
                    Event::Finished { id, node } => {
                        if let Some(members) = item(&id) {
                            for item in members {
                                eprintln!("done: {} (on {node})", item.label());
                            }
                            observer.finished(members);
                            summary.ran += members.len();
                        }
                    }
                    Event::Failed { id, reason } => {
                        eprintln!("FAILED: {id}: {reason}");
                        failures.push(format!("{id}: {reason}"));
                    }
                    Event::Blocked { id, failed_need } => {
                        failures.push(format!("{id}: not run, it needs {failed_need}"));
                    }
                    Event::Cancelled { left } => cancelled = Some(left),
                }
            }
        }
        let status = driver.wait().map_err(|source| Error::External {
            program: python.display().to_string(),
            reason: format!("waiting for the Ray driver: {source}"),
        })?;
        if let Some(left) = cancelled {
            return Err(Error::WorkFailed {
                item: "ray".into(),
                reason: format!("interrupted; {left} item(s) cancelled"),
            });
        }
        if !failures.is_empty() {
            return Err(Error::WorkFailed {
                item: format!("{} of {} items", failures.len(), left.len()),
                reason: format!(
                    "the others finished; each item's output is in {}:\n  {}",
                    self.out.join(LOGS_DIR).display(),
                    failures.join("\n  ")
                ),
            });
        }
        if !status.success() {
            return Err(Error::External {
                program: "python -m pvrkit_collect ray-run".into(),
                reason: format!("the Ray driver failed ({status}); see its message above"),
            });
        }
        Ok(summary)
    }
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::*;
    use crate::evaluate::EvaluateRequest;
    use crate::metrics::MetricsRequest;

    fn item(id: &str, stage: Stage, needs: &[&str], work: Work) -> WorkItem {
        WorkItem {
            gpus: 0.0,
            id: id.into(),
            stage,
            group: "g".into(),
            needs: needs.iter().map(|n| n.to_string()).collect(),
            inputs: Vec::new(),
            outputs: Vec::new(),
            work,
        }
    }

    fn evaluate(id: &str, episodes: u32, needs: &[&str]) -> WorkItem {
        let mut request = EvaluateRequest::new(vec![PathBuf::from(id)], "eval".into());
        request.episodes = episodes;
        item(id, Stage::Evaluate, needs, Work::Evaluate(request))
    }

    #[test]
    fn a_runs_episode_ranges_stay_tasks_of_their_own() {
        let range = |id: &str, run: &str, first: u32| {
            let mut request = EvaluateRequest::new(vec![PathBuf::from(run)], "eval".into());
            (request.first_episode, request.episodes) = (first, 2);
            item(id, Stage::Evaluate, &[], Work::Evaluate(request))
        };
        let items = [
            range("a0", "a", 0),
            range("a2", "a", 2),
            range("b2", "b", 2),
            range("c2", "c", 2),
        ];
        let left: Vec<&WorkItem> = items.iter().collect();
        let ids: Vec<String> = tasks(&left).into_iter().map(|t| t.id).collect();
        // The same range of other runs still folds, as the local executor's does.
        assert_eq!(ids, ["a0", "a2+2"]);
    }

    #[test]
    fn evaluations_with_few_episodes_fold_into_tasks_of_twenty_episodes() {
        let metrics = item(
            "metrics",
            Stage::Metrics,
            &[],
            Work::Metrics {
                request: MetricsRequest::new("cache".into()),
                out: "m.json".into(),
            },
        );
        let mut items = vec![metrics];
        // 23 two-episode evaluations of one PVR and setting, then others.
        items.extend(
            (0..23).map(|i| evaluate(&format!("e{i:02}"), 2, &["metrics", "done-earlier"])),
        );
        // Another PVR's evaluation of the same setting: a task of its own.
        let mut other = evaluate("q0", 2, &[]);
        other.group = "another-pvr".into();
        items.push(other);
        items.extend((0..2).map(|i| evaluate(&format!("p{i}"), 50, &[])));
        let left: Vec<&WorkItem> = items.iter().collect();
        let tasks = tasks(&left);
        let ids: Vec<&str> = tasks.iter().map(|t| t.id.as_str()).collect();
        assert_eq!(
            ids,
            ["metrics", "e00+9", "e10+9", "e20+2", "q0", "p0", "p1"]
        );
        assert_eq!(tasks[3].members.len(), 3);

        let ray = Ray {
            study_file: "study.toml".into(),
            cwd: ".".into(),
            out: "out".into(),
            address: None,
            local_cpus: None,
            item_workers: 1,
            max_retries: 1,
        };
        let plan = serde_json::to_value(ray.plan(&tasks).unwrap()).unwrap();
        let task = &plan["items"][1];
        // Needs name tasks, and only those left: the item done earlier is not waited for.
        assert_eq!(task["needs"], serde_json::json!(["metrics"]));
        let argv: Vec<&str> = task["argv"]
            .as_array()
            .unwrap()
            .iter()
            .map(|a| a.as_str().unwrap())
            .collect();
        let items: Vec<&str> = argv
            .windows(2)
            .filter(|w| w[0] == "--item")
            .map(|w| w[1])
            .collect();
        assert_eq!(
            items,
            (0..10).map(|i| format!("e{i:02}")).collect::<Vec<_>>()
        );
        assert!(Path::new(argv[0]).is_absolute());
        assert_eq!(task["num_gpus"], 0.0, "CPU items ask for no GPU");

        // A GPU item asks Ray for its share of a GPU, folded or not.
        let mut on_gpu = evaluate("g0", 50, &[]);
        on_gpu.gpus = 0.25;
        let left = vec![&on_gpu];
        let gpu_tasks = super::tasks(&left);
        let plan = serde_json::to_value(ray.plan(&gpu_tasks).unwrap()).unwrap();
        assert_eq!(plan["items"][0]["num_gpus"], 0.25);
    }
}
