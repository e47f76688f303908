//! `pvrkit evaluate`: closed-loop rollouts of trained policies in MetaWorld
//! (see `pvrkit::evaluate`; the rollouts run in `pvrkit_collect.evaluate`).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;
use pvrkit::defaults;
use pvrkit::evaluate::{self, EvaluateRequest};
use pvrkit::evaluation;

#[derive(Args)]
#[command(after_long_help = "\
Outputs in --out:
  episodes.jsonl    the log the rollouts append to, one JSON row per finished episode
                    (an interrupted evaluation resumes from it; delete it to start over)
  episodes.parquet  one row per episode of the runs asked for (data/README.md)
  summary.json      success per run, and per (PVR, task, augmentation) the IQM over seeds
  summary.md        the same as Markdown tables

Example:
  pvrkit evaluate --runs runs/ --episodes 50 --out eval/")]
pub struct EvaluateArgs {
    /// Run directories (`pvrkit train --out .../seed<k>`), or directories
    /// holding them (searched recursively).
    #[arg(long, num_args = 1.., required = true)]
    pub runs: Vec<PathBuf>,
    /// Episodes per run, on the first seeds of --split.
    #[arg(long, default_value_t = defaults::EVAL_EPISODES)]
    pub episodes: u32,
    /// Seed range to evaluate on: `test` (the archive's test seeds, never
    /// trained on) or `train`.
    #[arg(long, default_value = "test")]
    pub split: String,
    /// Worker processes (each with its own simulator and policies).
    #[arg(long)]
    pub workers: Option<u32>,
    /// The weights file of a PVR that has one, as PVR=FILE (repeatable)
    /// [default: as `pvrkit encode` finds it].
    #[arg(long, value_parser = parse_weights)]
    pub weights: Vec<(String, PathBuf)>,
    /// Also write every rollout as an MCAP episode (the archive format), one
    /// archive per run: RECORD/<pvr>/<task>/<augmentation>/seed<k>/<task>/test/<seed>.mcap.
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Evaluation directory.
    #[arg(long)]
    pub out: PathBuf,
}

fn parse_weights(text: &str) -> Result<(String, PathBuf), String> {
    match text.split_once('=') {
        Some((pvr, file)) if !pvr.is_empty() && !file.is_empty() => {
            Ok((pvr.to_string(), PathBuf::from(file)))
        }
        _ => Err(format!("'{text}' is not PVR=FILE")),
    }
}

pub fn run(args: EvaluateArgs) -> anyhow::Result<ExitCode> {
    run_request(EvaluateRequest {
        episodes: args.episodes,
        split: args.split,
        workers: args.workers,
        weights: args.weights.into_iter().collect(),
        record: args.record,
        ..EvaluateRequest::new(args.runs, args.out)
    })
}

pub fn run_request(request: EvaluateRequest) -> anyhow::Result<ExitCode> {
    let out = request.out.clone();
    let plan = evaluate::plan(request)?;
    eprintln!(
        "evaluating {} runs x {} episodes ({} seeds {}..={})",
        plan.specs.len(),
        plan.seeds.len(),
        plan.request.split,
        plan.seeds[0],
        plan.seeds[plan.seeds.len() - 1]
    );
    let outcome = evaluate::execute(&plan)?;
    if let Some(summary) = &outcome.summary {
        println!("{}", evaluate::summary_markdown(summary));
        eprintln!(
            "wrote {} episodes to {}",
            outcome.rows.len(),
            out.join(evaluation::EPISODES_FILE).display()
        );
    }
    Ok(ExitCode::from(outcome.exit_code))
}
