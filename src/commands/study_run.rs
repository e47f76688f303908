//! `pvrkit study run STUDY.toml`: the study's work items (`Study::work_items`:
//! typed requests of the stages, in dependency order, each with a done-check
//! read from disk) handed by `pvrkit::study::run` to an executor
//! (`pvrkit::executor`), which runs those not done here through each stage's
//! `run_request`, so a study does exactly what the individual commands do and
//! prints what they print.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use pvrkit::evaluate::EvaluateRequest;
use pvrkit::executor::{ExecutorOptions, Observer, Runner};
use pvrkit::study::{Layout, RunRequest, Stage, Study, Work, WorkItem};

#[derive(Args)]
#[command(after_long_help = "\
A study file (see studies/demo.toml, studies/paper.toml and studies/video.toml):

  [study]    name, out (output directory, relative to the file; default out/<name>), workers
  [archive]  suite (metaworld, fetch), tasks, train_episodes, test_episodes, camera, image_size,
             max_steps, render, path, record
  [[pvr]]    id (pvrkit pvr list), weights (for PVRs with a checkpoint), augmentations (the
             single-task policies' for this PVR; [] trains nothing on it); one table per PVR
  [[policy]] kind (a policy type; pvrkit train --help lists them), pvrs, tasks, multi_task
             (one policy over the tasks' union), augmentations (none, flare, te, te-paper-eq),
             seeds (0..seeds), steps, batch, lr, task_conditioning, chunk_execution, and the
             type's own keys (its pvrkit train options, e.g. input_norm, width; data/README.md
             lists them); one table per policy
  [train]    the paper's MLP in short: augmentations, seeds, steps, batch, lr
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
    #[command(flatten)]
    pub executor: ExecutorOptions,
    /// Run this item only (an id from `pvrkit study status --items`), without
    /// the study's lock: what each Ray task runs. Repeated, the items run as
    /// one call (the rollouts of several runs in one pool of workers), so
    /// they must be of one kind. Done already: nothing to do.
    #[arg(long = "item", value_name = "ID", conflicts_with_all = ["until", "address", "ray_cpus"])]
    pub items: Vec<String>,
}

pub fn run(args: StudyRunArgs) -> anyhow::Result<ExitCode> {
    // The whole study is checked before a first item runs (a Ray task's
    // single item was, by the run that planned it).
    let study = if args.items.is_empty() {
        pvrkit::study::check::checked(&args.study)?
    } else {
        Study::load(&args.study)?
    };
    if args.items.is_empty() {
        for note in &study.notes {
            eprintln!("note: {note}");
        }
    }
    let mut progress = Announcer {
        study: &study.name,
        out: &study.out,
        skipped: Vec::new(),
    };
    if !args.items.is_empty() {
        pvrkit::study::run_items(&study, &args.items, args.workers, &InProcess, &mut progress)?;
        progress.flush_skipped();
        return Ok(ExitCode::SUCCESS);
    }
    let request = RunRequest {
        until: args.until,
        workers: args.workers,
        executor: args.executor,
    };
    let outcome = pvrkit::study::run(&study, &request, &InProcess, &mut progress);
    progress.flush_skipped();
    let outcome = outcome
        .context("the study stopped; fix what it reported and run the study again to resume")?;
    eprintln!(
        "\n{} item(s) ran, {} were done already",
        outcome.summary.ran, outcome.summary.skipped
    );
    if request.until.is_none_or(|until| until == Stage::Inspect) {
        print_outputs(&study, &outcome.located);
    }
    Ok(ExitCode::SUCCESS)
}

/// Runs a work item's stage in this process, with the progress and printing
/// of its subcommand.
pub struct InProcess;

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
            // Its own messages (above) say why; an ExitCode shows no number.
            Ok(_) => Err(failed("failed; its messages are above".into())),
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
pub struct Announcer<'a> {
    pub study: &'a str,
    pub out: &'a Path,
    /// Consecutive skipped items, not yet printed.
    pub skipped: Vec<WorkItem>,
}

impl Announcer<'_> {
    pub fn flush_skipped(&mut self) {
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
        let _ = std::fs::write(Layout::new(self.out).stage_file(), &label);
    }

    fn finished(&mut self, _items: &[&WorkItem]) {}

    fn planned(&mut self, items: &[WorkItem], executor: &str) {
        eprintln!(
            "study {} -> {} ({} items, {executor} executor)",
            self.study,
            self.out.display(),
            items.len()
        );
    }

    fn note(&mut self, text: &str) {
        eprintln!("note: {text}");
    }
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
