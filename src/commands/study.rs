//! `pvrkit study run|status STUDY.toml`: the whole experiment of a study file
//! (see `pvrkit::study` for the file and the output layout).
//!
//! `run` expands the study into its work items (`Study::work_items`: typed
//! requests of the stages, in dependency order, each with a done-check read
//! from disk) and hands them to an executor (`pvrkit::executor`), which runs
//! those not done through each stage's `run_request`, so a study does exactly
//! what the individual commands do and prints what they print. `status`
//! reads the same items' done-checks.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Subcommand};
use pvrkit::cache::{live_holder, remove_stale_under, WriterLock};
use pvrkit::evaluate::EvaluateRequest;
use pvrkit::executor::{ExecutorKind, Observer, Ray, Runner};
use pvrkit::study::{Stage, Study, StudyRecord, Work, WorkItem, LOCK_FILE, STAGE_FILE};

use super::markdown_table;

#[derive(Subcommand)]
pub enum StudyCommand {
    /// Run (or resume) every stage of the study: record, encode, metrics,
    /// probe, train, evaluate, report, inspect.
    Run(StudyRunArgs),
    /// What is done, running and left, read from the output directory.
    Status(StudyStatusArgs),
}

#[derive(Args)]
#[command(after_long_help = "\
A study file (see studies/demo.toml and studies/paper.toml):

  [study]    name, out (output directory, relative to the file; default out/<name>), workers
  [archive]  suite (metaworld, fetch), tasks, train_episodes, test_episodes, camera, image_size,
             max_steps, render, path, record
  [[pvr]]    id (pvrkit pvr list), weights (for PVRs with a checkpoint); one table per PVR
  [train]    augmentations (none, flare, te, te-paper-eq), seeds (0..seeds), steps, batch, lr
  [probe]    seeds, steps
  [evaluate] episodes (per run, on the test seeds)
  [inspect]  episodes (ids <task>/<split>/<seed> written as rerun recordings)

Interrupt it at any time (Ctrl-C); the same command resumes.")]
pub struct StudyRunArgs {
    /// The study file.
    pub study: PathBuf,
    /// Worker processes for recording and evaluation [default: the file's
    /// `workers`, else one per core].
    #[arg(long)]
    pub workers: Option<u32>,
    /// Stop after this stage.
    #[arg(long, value_enum)]
    pub until: Option<Stage>,
    /// What runs the study's work items: `local`, one after the other in
    /// this process; `ray`, each item a Ray task (items whose inputs are
    /// ready run at once, as many as the cluster's CPUs allow; a failed item
    /// is reported and the others go on). With `ray`, `--workers` is per
    /// record or evaluate item [default 1].
    #[arg(long, value_enum, default_value_t)]
    pub executor: ExecutorKind,
    /// The Ray cluster (`--executor ray`): `auto` for the one `ray start
    /// --head` made on this machine, or HOST:PORT of its head; without it,
    /// a local Ray is started for the run and stopped after it.
    #[arg(long, value_name = "ADDRESS")]
    pub address: Option<String>,
    /// CPUs of the local Ray started without --address [default: all].
    #[arg(long, value_name = "N")]
    pub ray_cpus: Option<u32>,
    /// Run this item only (an id from `pvrkit study status --items`), without
    /// the study's lock: what each Ray task runs. Repeated, the items run as
    /// one call (the rollouts of several runs in one pool of workers), so
    /// they must be of one kind. Done already: nothing to do.
    #[arg(long = "item", value_name = "ID", conflicts_with_all = ["until", "address", "ray_cpus"])]
    pub items: Vec<String>,
}

#[derive(Args)]
pub struct StudyStatusArgs {
    /// The study file.
    pub study: PathBuf,
    /// Also list every work item with its id and progress.
    #[arg(long)]
    pub items: bool,
}

pub fn run(command: StudyCommand) -> anyhow::Result<ExitCode> {
    match command {
        StudyCommand::Run(args) => run_study(args),
        StudyCommand::Status(args) => status(args),
    }
}

fn run_study(args: StudyRunArgs) -> anyhow::Result<ExitCode> {
    let study = Study::load(&args.study)?;
    if !args.items.is_empty() {
        return run_items(&study, &args.items, args.workers);
    }
    let out = study.out.clone();
    pvrkit::atomic::create_dir_all(&out)?;
    let _lock = WriterLock::acquire_file(out.join(LOCK_FILE))?;
    let located = study.locate(true)?;
    // Locks a killed run left on outputs it had finished: no item takes them
    // over, since the resumed study skips those items.
    for root in std::iter::once(&out).chain(located.caches.values()) {
        for (path, holder) in remove_stale_under(root) {
            eprintln!(
                "note: removed {}, left by a process that no longer runs ({holder})",
                path.display()
            );
        }
    }
    super::write_json(
        &out.join(pvrkit::study::STUDY_FILE),
        &StudyRecord::new(&study, &located),
    )?;
    let until = args.until.unwrap_or(Stage::Inspect);
    let items: Vec<WorkItem> = study
        .work_items(&located, args.workers)
        .into_iter()
        .filter(|item| item.stage <= until)
        .collect();
    eprintln!(
        "study {} -> {} ({} items, {} executor)",
        study.name,
        out.display(),
        items.len(),
        args.executor.name()
    );
    let mut progress = Announcer {
        out: &out,
        skipped: Vec::new(),
    };
    let ray = Ray {
        study_file: study.file.clone(),
        cwd: std::env::current_dir().context("the current directory")?,
        out: std::path::absolute(&out).with_context(|| format!("the path of {}", out.display()))?,
        address: args.address.clone(),
        local_cpus: args.ray_cpus,
        item_workers: args.workers.unwrap_or(1),
        max_retries: 3,
    };
    let outcome = args
        .executor
        .executor(ray)
        .execute(&items, &InProcess, &mut progress);
    progress.flush_skipped();
    note_uses(&study, &located);
    let _ = std::fs::remove_file(out.join(STAGE_FILE));
    let summary = outcome
        .context("the study stopped; fix what it reported and run the study again to resume")?;
    eprintln!(
        "\n{} item(s) ran, {} were done already",
        summary.ran, summary.skipped
    );
    if until == Stage::Inspect {
        print_outputs(&study, &located);
    }
    Ok(ExitCode::SUCCESS)
}

/// Items of the study, in this process, those not done as one call: what a
/// Ray task runs. No study lock: the run that submitted them holds that; the
/// items' own outputs have their locks.
fn run_items(study: &Study, ids: &[String], workers: Option<u32>) -> anyhow::Result<ExitCode> {
    let located = study.locate(true)?;
    let items = study.work_items(&located, workers);
    let disk = pvrkit::study::DiskState::default();
    let mut pending = Vec::new();
    for id in ids {
        let Some(item) = items.iter().find(|item| &item.id == id) else {
            anyhow::bail!(
                "{}: no work item {id:?} (the study has {} items; `pvrkit study status {} --items` lists them)",
                study.file.display(),
                items.len(),
                study.file.display()
            );
        };
        if item.progress(&disk)?.finished() {
            eprintln!("{}: up to date, nothing to do", item.label());
        } else {
            pending.push(item);
        }
    }
    if pending.is_empty() {
        return Ok(ExitCode::SUCCESS);
    }
    let Some(work) = pvrkit::study::folded_work(&pending) else {
        anyhow::bail!(
            "{}: items {} cannot run as one call (only the seeds of one training condition, or the evaluations of runs with the same settings, can)",
            study.file.display(),
            ids.join(", ")
        );
    };
    for item in &pending {
        eprintln!("=== {}", item.label());
    }
    InProcess.run(&pending, &work)?;
    Ok(ExitCode::SUCCESS)
}

/// Notes in each of the study's caches that exist that this study uses it
/// (what `pvrkit cache ls` shows); after the run, stopped or not, so that
/// caches it made count too.
fn note_uses(study: &Study, located: &pvrkit::study::Located) {
    for dir in located.caches.values() {
        if dir.join(pvrkit::cache::MANIFEST_FILE).is_file() {
            if let Err(error) = pvrkit::cache::store::record_use(dir, &study.name, &study.file) {
                eprintln!("warning: {error}");
            }
        }
    }
}

/// Runs a work item's stage in this process, with the progress and printing
/// of its subcommand.
struct InProcess;

impl Runner for InProcess {
    fn run(&self, items: &[&WorkItem], work: &Work) -> pvrkit::Result<()> {
        let result = match work {
            Work::Record(request) => super::record::run_request(request),
            Work::RequireEpisodes(request) => pvrkit::record::require(request)
                .map(|()| ExitCode::SUCCESS)
                .map_err(Into::into),
            Work::Encode {
                request, timing, ..
            } => create_parent(timing)
                .and_then(|()| super::encode::run_request(request.clone(), Some(timing))),
            Work::Metrics { request, out } => {
                create_parent(out).and_then(|()| super::metrics::run_request(request, Some(out)))
            }
            Work::Probe { request, out } => {
                create_parent(out).and_then(|()| super::probe::run_request(request, Some(out)))
            }
            Work::Train { cache, request, .. } => super::train::run_request(cache, request),
            Work::Evaluate(request) => super::evaluate::run_request(request.clone()),
            Work::EvaluationTables(request) => evaluation_tables(request),
            Work::Report(request) => super::report::run_request(request),
            Work::Inspect(request) => super::inspect::run_request(request),
        };
        let failed = |reason: String| pvrkit::Error::WorkFailed {
            item: items.first().map(|item| item.label()).unwrap_or_default(),
            reason,
        };
        match result {
            Ok(code) if code == ExitCode::SUCCESS => Ok(()),
            Ok(code) => Err(failed(format!("did not finish ({code:?})"))),
            Err(error) => Err(failed(format!("{error:#}"))),
        }
    }
}

fn evaluation_tables(request: &EvaluateRequest) -> anyhow::Result<ExitCode> {
    match pvrkit::evaluate::tables(request)? {
        Some((rows, summary)) => {
            println!("{}", pvrkit::evaluate::summary_markdown(&summary));
            eprintln!(
                "wrote {rows} episodes to {}",
                request
                    .out
                    .join(pvrkit::evaluate::episodes::EPISODES_FILE)
                    .display()
            );
        }
        None => eprintln!("no evaluated episode yet: no tables written"),
    }
    Ok(ExitCode::SUCCESS)
}

/// Prints each piece of work as it starts (and writes it to the stage file
/// `study status` shows), and what was done already, a line per status row.
struct Announcer<'a> {
    out: &'a Path,
    /// Consecutive skipped items, not yet printed.
    skipped: Vec<WorkItem>,
}

impl Announcer<'_> {
    fn flush_skipped(&mut self) {
        let mut groups: Vec<(String, usize)> = Vec::new();
        for item in self.skipped.drain(..) {
            let row = format!("{} {}", item.stage, item.group);
            match groups.last_mut() {
                Some((last, count)) if *last == row => *count += 1,
                _ => groups.push((row, 1)),
            }
        }
        for (row, count) in groups {
            if count == 1 {
                eprintln!("\n=== {row}: up to date, skipped");
            } else {
                eprintln!("\n=== {row}: {count} items up to date, skipped");
            }
        }
    }
}

impl Observer for Announcer<'_> {
    fn skipped(&mut self, item: &WorkItem) {
        self.skipped.push(item.clone());
    }

    fn started(&mut self, items: &[&WorkItem]) {
        self.flush_skipped();
        let label = match items {
            [one] => one.label(),
            [first, ..] => format!("{} (+{} folded in)", first.label(), items.len() - 1),
            [] => return,
        };
        eprintln!("\n=== {label}");
        let _ = std::fs::write(self.out.join(STAGE_FILE), &label);
    }

    fn finished(&mut self, _items: &[&WorkItem]) {}
}

fn create_parent(file: &Path) -> anyhow::Result<()> {
    if let Some(parent) = file.parent() {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    Ok(())
}

fn print_outputs(study: &Study, located: &pvrkit::study::Located) {
    let report = study.report_dir();
    println!("\nstudy {} finished; its outputs:", study.name);
    println!(
        "  archive   {}  (MCAP; open a file with: rerun FILE.mcap)",
        study.archive_dir().display()
    );
    for (pvr, dir) in &located.caches {
        println!("  cache     {}  ({pvr}; Parquet)", dir.display());
    }
    println!(
        "  metrics   {}  probe  {}",
        study.out.join("metrics").display(),
        study.out.join("probe").display()
    );
    println!(
        "  policies  {}/<pvr>/<task>/<augmentation>/seed<k>",
        study.runs_dir().display()
    );
    println!(
        "  success   {}  (episodes.parquet, summary.md)",
        study.eval_dir().display()
    );
    println!(
        "  report    {}  and  {}",
        report.join("report.md").display(),
        report.join("report.html").display()
    );
    for (_, file) in study.inspect_files() {
        println!("  rerun     rerun {}", file.display());
    }
}

fn status(args: StudyStatusArgs) -> anyhow::Result<ExitCode> {
    let study = Study::load(&args.study)?;
    let stages = study.status()?;
    let rows: Vec<Vec<String>> = stages
        .iter()
        .map(|s| {
            vec![
                s.stage.to_string(),
                s.item.clone(),
                format!(
                    "{}/{} {}",
                    s.progress.done, s.progress.total, s.progress.unit
                ),
                match (s.progress.finished(), s.shared) {
                    (true, true) => "reused",
                    (true, false) => "done",
                    (false, _) => "left",
                }
                .to_string(),
            ]
        })
        .collect();
    println!(
        "study {} ({}) -> {}\n",
        study.name,
        study.file.display(),
        study.out.display()
    );
    print!(
        "{}",
        markdown_table(&["stage", "item", "progress", "state"], &rows)
    );
    let without_weights = study.locate(false)?.without_weights;
    if !without_weights.is_empty() {
        let pvrs: Vec<&str> = without_weights.keys().map(String::as_str).collect();
        println!(
            "\nnote: no checkpoint found for {}, so none of their work is done yet: set \
             $PVRKIT_WEIGHTS to a directory of <id>.pth files or give each [[pvr]] a weights \
             path (`pvrkit pvr list` says where each is published)",
            pvrs.join(", ")
        );
    }
    if args.items {
        let disk = pvrkit::study::DiskState::default();
        let mut rows = Vec::new();
        for item in study.work_items(&study.locate(false)?, None) {
            let progress = item.progress(&disk)?;
            rows.push(vec![
                item.id.clone(),
                format!("{}/{} {}", progress.done, progress.total, progress.unit),
                if progress.finished() { "done" } else { "left" }.to_string(),
            ]);
        }
        println!();
        print!("{}", markdown_table(&["item", "progress", "state"], &rows));
    }
    let holder = live_holder(&study.out.join(LOCK_FILE));
    if holder.is_some() {
        if let Some(ray) = ray_status(&study.out) {
            print!("\n{ray}");
        }
    }
    match holder {
        Some(holder) => {
            let stage = std::fs::read_to_string(study.out.join(STAGE_FILE)).unwrap_or_default();
            println!(
                "\nrunning: {} ({holder})",
                if stage.is_empty() { "starting" } else { &stage }
            );
        }
        None => {
            let left = stages.iter().filter(|s| !s.progress.finished()).count();
            if left == 0 {
                println!("\nfinished");
            } else {
                println!(
                    "\nnot running; {left} stage item(s) left: pvrkit study run {}",
                    study.file.display()
                );
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// The Ray run's progress from the driver's status file: per stage, how many
/// items are done, running, failed and left, and which node runs what.
fn ray_status(out: &Path) -> Option<String> {
    let path = out.join(pvrkit::executor::ray::STATUS_FILE);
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
        markdown_table(
            &["stage", "done", "running", "queued", "failed", "left"],
            &rows
        )
    );
    if !running.is_empty() {
        text += &format!("running now:\n{}\n", running.join("\n"));
    }
    Some(text)
}
