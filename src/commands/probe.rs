//! `pvrkit probe`: the task-progression probe of a cache's features:
//! arguments → `pvrkit::probe` (`ProbeRequest` → `run`) → the table and the
//! JSON report.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::Args;
use pvrkit::defaults;
use pvrkit::probe::{self, ProbeConfig, ProbeRequest};

use super::{markdown_table, progress, write_json};

#[derive(Args)]
pub struct ProbeArgs {
    /// The feature cache (`pvrkit encode --cache`).
    #[arg(long)]
    pub cache: PathBuf,
    /// Split the probe is trained on.
    #[arg(long, default_value = defaults::PROBE_TRAIN_SPLIT)]
    pub train_split: String,
    /// Split the loss is measured on (held-out seeds).
    #[arg(long, default_value = defaults::PROBE_TEST_SPLIT)]
    pub test_split: String,
    /// Comma-separated tasks [default: every task of the cache].
    #[arg(long, value_delimiter = ',')]
    pub tasks: Vec<String>,
    /// Keep episodes whose expert failed (left out by default: their
    /// progress labels reach 1 without the task being done).
    #[arg(long)]
    pub include_failed: bool,
    /// Number of seeds (0, 1, ..., N-1); the loss is reported as mean and
    /// spread over them.
    #[arg(long, default_value_t = defaults::PROBE_SEEDS)]
    pub seeds: u64,
    /// Training steps per seed.
    #[arg(long, default_value_t = defaults::PROBE_STEPS)]
    pub steps: usize,
    /// Frames per training batch.
    #[arg(long, default_value_t = defaults::PROBE_BATCH)]
    pub batch: usize,
    /// Adam learning rate.
    #[arg(long, default_value_t = defaults::PROBE_LR)]
    pub lr: f32,
    /// Comma-separated hidden layer widths of the probe.
    #[arg(long, value_delimiter = ',', default_value = defaults::PROBE_HIDDEN_ARG)]
    pub hidden: Vec<usize>,
    /// Also write the numbers as JSON to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

impl From<&ProbeArgs> for ProbeRequest {
    fn from(args: &ProbeArgs) -> Self {
        ProbeRequest {
            cache: args.cache.clone(),
            train_split: args.train_split.clone(),
            test_split: args.test_split.clone(),
            tasks: args.tasks.clone(),
            include_failed: args.include_failed,
            config: ProbeConfig {
                hidden: args.hidden.clone(),
                steps: args.steps,
                batch: args.batch,
                lr: args.lr,
                seeds: (0..args.seeds).collect(),
            },
        }
    }
}

pub fn run(args: ProbeArgs) -> anyhow::Result<ExitCode> {
    run_request(&ProbeRequest::from(&args), args.json.as_deref())
}

/// Runs the stage with progress on the terminal, prints its table and writes
/// `json` if asked.
pub fn run_request(request: &ProbeRequest, json: Option<&Path>) -> anyhow::Result<ExitCode> {
    let config = &request.config;
    let seeds = config.seeds.len();
    let bar = progress::bar((config.steps * seeds) as u64, "steps");
    let name = request
        .cache
        .file_name()
        .unwrap_or_default()
        .to_string_lossy();
    bar.set_prefix(format!("probe {name}"));
    let done: Vec<std::sync::atomic::AtomicUsize> = (0..seeds)
        .map(|_| std::sync::atomic::AtomicUsize::new(0))
        .collect();
    let observer = |seed: usize, steps: usize, loss: f32| {
        let before = done[seed].swap(steps, std::sync::atomic::Ordering::Relaxed);
        bar.inc((steps - before.min(steps)) as u64);
        bar.set_message(format!("loss {loss:.4}"));
    };
    let report = probe::run(request, &observer)?;
    bar.finish_and_clear();
    let result = &report.result;

    println!(
        "task-progression loss (test MSE) of {} ({}-d), probe {:?} trained on {} frames of '{}', {seeds} seed(s)\n",
        report.provenance.pvr,
        report.dim,
        config.hidden,
        result.train_frames,
        report.train_split,
    );
    print!("{}", loss_table(result));
    if report.failed_left_out > 0 {
        println!(
            "\nleft out: {} episode(s) whose expert failed (--include-failed keeps them)",
            report.failed_left_out
        );
    }
    if let Some(path) = json {
        write_json(path, &report)?;
    }
    Ok(ExitCode::SUCCESS)
}

/// A row per task and one over all of them: the probe's loss beside the constant predictor's.
fn loss_table(result: &probe::ProbeResult) -> String {
    let mut rows: Vec<Vec<String>> = result
        .tasks
        .iter()
        .map(|t| {
            vec![
                t.task.clone(),
                t.test_episodes.to_string(),
                t.test_frames.to_string(),
                format!("{:.4} ± {:.4}", t.mean, t.std),
                format!("{:.4}", t.constant),
            ]
        })
        .collect();
    rows.push(vec![
        "all tasks".into(),
        result
            .tasks
            .iter()
            .map(|t| t.test_episodes)
            .sum::<usize>()
            .to_string(),
        result
            .tasks
            .iter()
            .map(|t| t.test_frames)
            .sum::<usize>()
            .to_string(),
        format!("{:.4} ± {:.4}", result.mean, result.std),
        format!("{:.4}", result.constant),
    ]);
    markdown_table(
        &[
            "task",
            "test episodes",
            "test frames",
            "probe MSE (mean ± sd over seeds)",
            "constant predictor MSE",
        ],
        &rows,
    )
}
