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
    /// Episodes per run: N, on the first N seeds of --split, or A..B, on its
    /// seeds A to B-1 (0-based; e.g. 25..50 for the second half of 50), so
    /// that parts of one evaluation run as separate processes.
    #[arg(long, value_parser = parse_episodes, default_value_t = EpisodeRange(0, defaults::EVAL_EPISODES))]
    pub episodes: EpisodeRange,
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

/// `--episodes`: the first seed's index and the count.
#[derive(Clone, Copy, Debug)]
pub struct EpisodeRange(u32, u32);

impl std::fmt::Display for EpisodeRange {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.0 {
            0 => write!(f, "{}", self.1),
            first => write!(f, "{first}..{}", first + self.1),
        }
    }
}

fn parse_episodes(text: &str) -> Result<EpisodeRange, String> {
    let number = |part: &str| {
        part.trim()
            .parse::<u32>()
            .map_err(|_| format!("'{text}' is not N or A..B (episode counts)"))
    };
    match text.split_once("..") {
        None => Ok(EpisodeRange(0, number(text)?)),
        Some((first, end)) => {
            let (first, end) = (number(first)?, number(end)?);
            if end <= first {
                return Err(format!("'{text}': the range A..B needs A < B"));
            }
            Ok(EpisodeRange(first, end - first))
        }
    }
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
        first_episode: args.episodes.0,
        episodes: args.episodes.1,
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn episodes_are_a_count_or_a_range_of_seeds() {
        let parsed = |text: &str| parse_episodes(text).map(|r| (r.0, r.1));
        assert_eq!(parsed("50"), Ok((0, 50)));
        assert_eq!(parsed("25..50"), Ok((25, 25)));
        assert_eq!(EpisodeRange(25, 25).to_string(), "25..50");
        assert_eq!(EpisodeRange(0, 50).to_string(), "50");
        assert!(parsed("50..25").unwrap_err().contains("A < B"));
        assert!(parsed("a..b").unwrap_err().contains("not N or A..B"));
    }
}
