//! `pvrkit probe`: the task-progression probe of a cache's features (see
//! `pvrkit::probe`).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;
use pvrkit::cache::{Cache, Selection};
use pvrkit::defaults;
use pvrkit::probe::{self, ProbeConfig, ProbeResult};

use super::{markdown_table, progress, write_json, CacheProvenance};

#[derive(Args)]
pub struct ProbeArgs {
    /// The feature cache (`pvrkit encode --cache`).
    #[arg(long)]
    pub cache: PathBuf,
    /// Split the probe is trained on.
    #[arg(long, default_value = "train")]
    pub train_split: String,
    /// Split the loss is measured on (held-out seeds).
    #[arg(long, default_value = "test")]
    pub test_split: String,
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

#[derive(serde::Serialize)]
struct Report<'a> {
    #[serde(flatten)]
    provenance: CacheProvenance<'a>,
    train_split: &'a str,
    test_split: &'a str,
    config: &'a ProbeConfig,
    #[serde(flatten)]
    result: &'a ProbeResult,
}

pub fn run(args: ProbeArgs) -> anyhow::Result<ExitCode> {
    let cache = Cache::open(&args.cache)?;
    let train = cache.load(&Selection::split(&args.train_split))?;
    let test = cache.load(&Selection::split(&args.test_split))?;
    for (split, features) in [(&args.train_split, &train), (&args.test_split, &test)] {
        if features.episodes.is_empty() {
            anyhow::bail!("{}: split '{split}' holds no episode", cache.dir.display());
        }
    }
    let config = ProbeConfig {
        hidden: args.hidden.clone(),
        steps: args.steps,
        batch: args.batch,
        lr: args.lr,
        seeds: (0..args.seeds).collect(),
    };
    let bar = progress::bar(args.steps as u64 * args.seeds, "steps");
    bar.set_prefix(format!("probe {}", cache.manifest.key.pvr));
    let done: Vec<std::sync::atomic::AtomicUsize> = (0..args.seeds)
        .map(|_| std::sync::atomic::AtomicUsize::new(0))
        .collect();
    let observer = |seed: usize, steps: usize, loss: f32| {
        let before = done[seed].swap(steps, std::sync::atomic::Ordering::Relaxed);
        bar.inc((steps - before.min(steps)) as u64);
        bar.set_message(format!("loss {loss:.4}"));
    };
    let result = probe::progression_probe(&train, &test, &config, &observer)?;
    bar.finish_and_clear();

    println!(
        "task-progression loss (test MSE) of {} ({}-d), probe {:?} trained on {} frames of '{}', {} seed(s)\n",
        cache.manifest.key.pvr,
        train.dim,
        config.hidden,
        result.train_frames,
        args.train_split,
        args.seeds
    );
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
    print!(
        "{}",
        markdown_table(
            &[
                "task",
                "test episodes",
                "test frames",
                "probe MSE (mean ± sd over seeds)",
                "constant predictor MSE"
            ],
            &rows
        )
    );
    if let Some(path) = &args.json {
        let report = Report {
            provenance: CacheProvenance::of(&cache),
            train_split: &args.train_split,
            test_split: &args.test_split,
            config: &config,
            result: &result,
        };
        write_json(path, &report)?;
    }
    Ok(ExitCode::SUCCESS)
}
