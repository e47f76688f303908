//! `pvrkit study run|status STUDY.toml`: the whole experiment of a study file
//! (see `pvrkit::study` for the file and the output layout).
//!
//! `run` executes the stages in data-flow order by calling the other
//! subcommands with the arguments a user would type, so a study does exactly
//! what the individual commands do. Each stage resumes on its own terms:
//! recording skips complete episodes, encoding is incremental, training
//! skips finished seeds, evaluation finished episodes; metrics, probe, report
//! and inspection are redone only when their inputs are newer.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context};
use clap::{Args, FromArgMatches, Subcommand};
use pvrkit::cache::{live_holder, WriterLock};
use pvrkit::encode::EncodeRequest;
use pvrkit::metrics::MetricsRequest;
use pvrkit::probe::ProbeRequest;
use pvrkit::record::RecordRequest;
use pvrkit::study::{up_to_date, Study, LOCK_FILE, STAGE_FILE};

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
}

#[derive(Args)]
pub struct StudyStatusArgs {
    /// The study file.
    pub study: PathBuf,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, clap::ValueEnum)]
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

pub fn run(command: StudyCommand) -> anyhow::Result<ExitCode> {
    match command {
        StudyCommand::Run(args) => run_study(args),
        StudyCommand::Status(args) => status(args),
    }
}

/// Parses `args` as subcommand `name` would, so every default stays where
/// the subcommand defines it.
fn subcommand_args<A: Args + FromArgMatches>(
    name: &'static str,
    args: Vec<String>,
) -> anyhow::Result<A> {
    let command = A::augment_args(clap::Command::new(name));
    let matches = command
        .try_get_matches_from(std::iter::once(name.to_string()).chain(args))
        .with_context(|| format!("building the arguments of pvrkit {name}"))?;
    Ok(A::from_arg_matches(&matches)?)
}

fn path(path: &Path) -> String {
    path.display().to_string()
}

/// Runs one stage's subcommand, failing the study if it fails.
fn stage(out: &Path, label: &str, result: anyhow::Result<ExitCode>) -> anyhow::Result<()> {
    let code = result.with_context(|| format!("study stage {label}"))?;
    if code != ExitCode::SUCCESS {
        bail!("study stage {label} did not finish ({code:?}); fix what it reported and run the study again to resume");
    }
    let _ = std::fs::remove_file(out.join(STAGE_FILE));
    Ok(())
}

fn announce(out: &Path, label: &str) {
    eprintln!("\n=== {label}");
    let _ = std::fs::write(out.join(STAGE_FILE), label);
}

fn run_study(args: StudyRunArgs) -> anyhow::Result<ExitCode> {
    let study = Study::load(&args.study)?;
    let out = study.out.clone();
    std::fs::create_dir_all(&out)
        .with_context(|| format!("creating the study directory {}", out.display()))?;
    let _lock = WriterLock::acquire_file(out.join(LOCK_FILE))?;
    super::write_json(&out.join("study.json"), &study)?;
    let workers = args.workers.or(study.workers);
    let until = args.until.unwrap_or(Stage::Inspect);
    let archive = study.archive_dir();
    let settings = &study.archive;
    eprintln!("study {} -> {}", study.name, out.display());

    // Always handed to the recorder, even when complete: it checks that the
    // archive's settings are the study's, and records only what is missing.
    announce(&out, "record");
    let record = RecordRequest {
        tasks: settings.tasks.clone(),
        train_episodes: settings.train_episodes,
        test_episodes: settings.test_episodes,
        cameras: vec![settings.camera.clone()],
        image_size: settings.image_size,
        max_steps: settings.max_steps,
        render: settings.render.clone(),
        workers,
        ..RecordRequest::new(archive.clone())
    };
    stage(&out, "record", super::record::run_request(&record))?;
    if until == Stage::Record {
        return Ok(ExitCode::SUCCESS);
    }

    for pvr in &study.pvrs {
        let cache = study.cache_dir(&pvr.id);
        announce(&out, &format!("encode {}", pvr.id));
        let request = EncodeRequest {
            weights: pvr.weights.clone(),
            camera: Some(settings.camera.clone()),
            ..EncodeRequest::new(archive.clone(), &pvr.id, cache)
        };
        stage(&out, "encode", super::encode::run_request(request))?;
    }
    if until == Stage::Encode {
        return Ok(ExitCode::SUCCESS);
    }

    for pvr in &study.pvrs {
        let cache = study.cache_dir(&pvr.id);
        let metrics = study.metrics_file(&pvr.id);
        if up_to_date(&metrics, std::slice::from_ref(&cache)) {
            eprintln!("\n=== metrics {}: up to date, skipped", pvr.id);
        } else {
            announce(&out, &format!("metrics {}", pvr.id));
            create_parent(&metrics)?;
            let request = MetricsRequest::new(cache);
            stage(
                &out,
                "metrics",
                super::metrics::run_request(&request, Some(&metrics)),
            )?;
        }
    }
    if until == Stage::Metrics {
        return Ok(ExitCode::SUCCESS);
    }

    for pvr in &study.pvrs {
        let cache = study.cache_dir(&pvr.id);
        let probe = study.probe_file(&pvr.id);
        if up_to_date(&probe, std::slice::from_ref(&cache)) {
            eprintln!("\n=== probe {}: up to date, skipped", pvr.id);
        } else {
            announce(&out, &format!("probe {}", pvr.id));
            create_parent(&probe)?;
            let mut request = ProbeRequest::new(cache);
            request.config.seeds = (0..study.probe.seeds).collect();
            request.config.steps = study.probe.steps;
            stage(
                &out,
                "probe",
                super::probe::run_request(&request, Some(&probe)),
            )?;
        }
    }
    if until == Stage::Probe {
        return Ok(ExitCode::SUCCESS);
    }

    let train = &study.train;
    for pvr in &study.pvrs {
        for task in &settings.tasks {
            for augmentation in &train.augmentations {
                announce(&out, &format!("train {} {task} {augmentation}", pvr.id));
                let args = vec![
                    "--cache".into(),
                    path(&study.cache_dir(&pvr.id)),
                    "--task".into(),
                    task.clone(),
                    "--augment".into(),
                    augmentation.to_string(),
                    "--seeds".into(),
                    format!("0..{}", train.seeds),
                    "--steps".into(),
                    train.steps.to_string(),
                    "--batch".into(),
                    train.batch.to_string(),
                    "--lr".into(),
                    train.lr.to_string(),
                    "--out".into(),
                    path(&study.runs_dir()),
                ];
                stage(
                    &out,
                    "train",
                    super::train::run(subcommand_args("train", args)?),
                )?;
            }
        }
    }
    if until == Stage::Train {
        return Ok(ExitCode::SUCCESS);
    }

    announce(&out, "evaluate");
    let mut evaluate = vec!["--runs".to_string()];
    evaluate.extend(
        study
            .train_cells()
            .iter()
            .map(|cell| path(&study.run_dir(cell))),
    );
    evaluate.extend([
        "--episodes".into(),
        study.evaluate.episodes.to_string(),
        "--out".into(),
        path(&study.eval_dir()),
    ]);
    for pvr in &study.pvrs {
        if let Some(weights) = &pvr.weights {
            evaluate.extend(["--weights".into(), format!("{}={}", pvr.id, path(weights))]);
        }
    }
    if let Some(workers) = workers {
        evaluate.extend(["--workers".into(), workers.to_string()]);
    }
    stage(
        &out,
        "evaluate",
        super::evaluate::run(subcommand_args("evaluate", evaluate)?),
    )?;
    if until == Stage::Evaluate {
        return Ok(ExitCode::SUCCESS);
    }

    announce(&out, "report");
    let report = vec![path(&out), "--out".into(), path(&study.report_dir())];
    stage(
        &out,
        "report",
        super::report::run(subcommand_args("report", report)?),
    )?;
    if until == Stage::Report {
        return Ok(ExitCode::SUCCESS);
    }

    let caches: Vec<PathBuf> = study.pvrs.iter().map(|p| study.cache_dir(&p.id)).collect();
    for (episode, file) in study.inspect_files() {
        if up_to_date(&file, &caches) {
            eprintln!("\n=== inspect {episode}: up to date, skipped");
            continue;
        }
        announce(&out, &format!("inspect {episode}"));
        create_parent(&file)?;
        let mut inspect = vec!["--archive".into(), path(&archive)];
        for cache in &caches {
            inspect.extend(["--cache".into(), path(cache)]);
        }
        inspect.extend([
            "--episode".into(),
            episode.clone(),
            "--out".into(),
            path(&file),
        ]);
        stage(
            &out,
            "inspect",
            super::inspect::run(subcommand_args("inspect", inspect)?),
        )?;
    }

    print_outputs(&study);
    Ok(ExitCode::SUCCESS)
}

fn create_parent(file: &Path) -> anyhow::Result<()> {
    if let Some(parent) = file.parent() {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    Ok(())
}

fn print_outputs(study: &Study) {
    let report = study.report_dir();
    println!("\nstudy {} finished; its outputs:", study.name);
    println!(
        "  archive   {}  (MCAP; open a file with: rerun FILE.mcap)",
        study.archive_dir().display()
    );
    println!(
        "  caches    {}/<pvr>  (Parquet)",
        study.out.join("cache").display()
    );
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
    let stages = study.status();
    let rows: Vec<Vec<String>> = stages
        .iter()
        .map(|s| {
            vec![
                s.stage.to_string(),
                s.item.clone(),
                format!("{}/{} {}", s.done, s.total, s.unit),
                if s.finished() { "done" } else { "left" }.to_string(),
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
            let left = stages.iter().filter(|s| !s.finished()).count();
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
