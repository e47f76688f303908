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
use pvrkit::cache::{live_holder, WriterLock};
use pvrkit::evaluate::EvaluateRequest;
use pvrkit::executor::{ExecutorKind, Observer, Runner};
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
  [archive]  tasks, train_episodes, test_episodes, camera, image_size, max_steps, render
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
    /// this process.
    #[arg(long, value_enum, default_value_t)]
    pub executor: ExecutorKind,
}

#[derive(Args)]
pub struct StudyStatusArgs {
    /// The study file.
    pub study: PathBuf,
}

pub fn run(command: StudyCommand) -> anyhow::Result<ExitCode> {
    match command {
        StudyCommand::Run(args) => run_study(args),
        StudyCommand::Status(args) => status(args),
    }
}

fn run_study(args: StudyRunArgs) -> anyhow::Result<ExitCode> {
    let study = Study::load(&args.study)?;
    let out = study.out.clone();
    std::fs::create_dir_all(&out)
        .with_context(|| format!("creating the study directory {}", out.display()))?;
    let _lock = WriterLock::acquire_file(out.join(LOCK_FILE))?;
    let located = study.locate(true)?;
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
    let outcome = args
        .executor
        .executor()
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
            Work::Encode { request, .. } => super::encode::run_request(request.clone()),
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
                    .join(pvrkit::evaluation::EPISODES_FILE)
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
    match live_holder(&study.out.join(LOCK_FILE)) {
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
