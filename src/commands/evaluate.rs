//! `pvrkit evaluate`: closed-loop rollouts of trained policies in MetaWorld
//! (see `pvrkit::evaluate`; the rollouts run in `pvrkit_collect.evaluate`).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;
use pvrkit::defaults;
use pvrkit::device::DeviceRequest;
use pvrkit::evaluate::episodes;
use pvrkit::evaluate::{self, EvaluateRequest};
use pvrkit::policy::ChunkExecution;

#[derive(Args)]
#[command(after_long_help = "\
Outputs in --out:
  episodes.jsonl    the log the rollouts append to, one JSON row per finished episode
                    (an interrupted evaluation resumes from it; delete it to start over)
  episodes.parquet  one row per episode of the runs asked for (data/README.md)
  summary.json      success per run and task, and per (PVR, task, policy, augmentation,
                    chunk execution) the IQM over seeds
  summary.md        the same as Markdown tables, and for multi-task policies the mean
                    over their tasks

A multi-task policy (`pvrkit train --task a,b`) is rolled out on each of its tasks.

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
    /// How causal-transformer policies execute their action chunks: re-plan
    /// every step and take the newest chunk's first action (`receding`), run a
    /// whole chunk then re-plan (`open-loop`), or average the overlapping
    /// chunks with ACT's weights exp(−0.01·i) (`temporal-ensemble`). Recorded
    /// in every row; MLP policies have no chunks.
    #[arg(long, value_enum, default_value_t = ChunkExecution::Receding)]
    pub chunk_execution: ChunkExecution,
    /// Where the workers run the PVR encoders: `cuda` (GPU 0; a build with
    /// `--features cuda`), `cpu`, or `auto` (the GPU where there is one). The
    /// encoders run at the precision of each run's cache; policies act on the CPU.
    #[arg(long, value_enum, default_value_t = DeviceRequest::Auto)]
    pub device: DeviceRequest,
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
        chunk_execution: args.chunk_execution,
        device: args.device,
        ..EvaluateRequest::new(args.runs, args.out)
    })
}

pub fn run_request(request: EvaluateRequest) -> anyhow::Result<ExitCode> {
    let out = request.out.clone();
    let plan = evaluate::plan(request)?;
    eprintln!(
        "evaluating {} (run, task) pairs x {} episodes ({} seeds {}..={}), encoders on the {}",
        plan.specs.len(),
        plan.seeds.len(),
        plan.request.split,
        plan.seeds[0],
        plan.seeds[plan.seeds.len() - 1],
        plan.device
    );
    let outcome = evaluate::execute(&plan)?;
    if let Some(summary) = &outcome.summary {
        println!("{}", evaluate::summary_markdown(summary));
        eprintln!(
            "wrote {} episodes to {}",
            outcome.rows.len(),
            out.join(episodes::EPISODES_FILE).display()
        );
    }
    Ok(ExitCode::from(outcome.exit_code))
}
