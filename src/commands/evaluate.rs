//! `pvrkit evaluate`: closed-loop rollouts of trained policies in MetaWorld
//! (see `pvrkit::evaluation`; the rollouts run in `pvrkit_collect.evaluate`).

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use pvrkit::defaults;
use pvrkit::evaluation::{self, EpisodeRow, RunSpec, Summary};

use super::{markdown_table, write_json};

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
    let seeds = pvrkit::archive::split_seeds(&args.split, args.episodes)
        .ok_or_else(|| anyhow::anyhow!("--split {}: expected test or train", args.split))?;
    anyhow::ensure!(args.episodes > 0, "--episodes must be at least 1");
    let weights: BTreeMap<String, PathBuf> = args.weights.iter().cloned().collect();

    // Every check before any rollout: runs, caches, archives, encoders.
    let run_dirs = evaluation::find_runs(&args.runs)?;
    let mut specs = Vec::new();
    let mut checked_encoders = HashSet::new();
    let mut preparer = evaluation::RunPreparer::default();
    for dir in &run_dirs {
        let (info, spec) = preparer.prepare(dir, &weights)?;
        if checked_encoders.insert((info.pvr.clone(), info.cache.key_hash.clone())) {
            let file = weights.get(&info.pvr).map(PathBuf::as_path);
            let encoder = pvrkit::encoders::load(&info.pvr, file, &candle_core::Device::Cpu)?;
            pvrkit::policy::act::check_encoder(dir, &info.cache.key, &encoder)?;
        }
        specs.push(spec);
    }
    eprintln!(
        "evaluating {} runs x {} episodes ({} seeds {}..={})",
        specs.len(),
        args.episodes,
        args.split,
        seeds[0],
        seeds[seeds.len() - 1]
    );

    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating the evaluation directory {}", args.out.display()))?;
    let spec_file = tempfile::NamedTempFile::new().context("creating the evaluation spec")?;
    std::fs::write(
        spec_file.path(),
        serde_json::to_vec(&serde_json::json!({ "runs": specs, "episode_seeds": seeds }))?,
    )
    .context("writing the evaluation spec")?;
    let mut collect_args = vec![
        "evaluate".to_string(),
        "--spec".into(),
        spec_file.path().display().to_string(),
        "--out".into(),
        args.out.display().to_string(),
    ];
    if let Some(workers) = args.workers {
        collect_args.extend(["--workers".into(), workers.to_string()]);
    }
    let descriptor_file = pvrkit::proto::descriptor_set_file()?;
    if let Some(record) = &args.record {
        collect_args.extend([
            "--record".into(),
            record.display().to_string(),
            "--descriptor-set".into(),
            descriptor_file.path().display().to_string(),
        ]);
    }
    let status = pvrkit::python::run_collect(&collect_args, &[])?;

    // Whatever finished is written out, an interrupted run included.
    let rows = rows_asked_for(&args.out, &specs, &seeds)?;
    if !rows.is_empty() {
        write_outputs(&args.out, &rows)?;
    }
    let code = pvrkit::python::exit_code(status, "the Python evaluation")?;
    if code == 0 && rows.len() < specs.len() * seeds.len() {
        anyhow::bail!(
            "only {} of {} episodes are in {}",
            rows.len(),
            specs.len() * seeds.len(),
            args.out.join(evaluation::LOG_FILE).display()
        );
    }
    Ok(ExitCode::from(code))
}

/// The log's rows for these runs (at their current weights) and seeds, one
/// per (run, seed), in run then seed order.
fn rows_asked_for(out: &Path, specs: &[RunSpec], seeds: &[u64]) -> anyhow::Result<Vec<EpisodeRow>> {
    let wanted: HashSet<(&str, &str)> = specs
        .iter()
        .map(|s| (s.run.as_str(), s.policy_sha256.as_str()))
        .collect();
    let seeds: HashSet<u64> = seeds.iter().copied().collect();
    let mut rows: BTreeMap<(String, u64), EpisodeRow> = BTreeMap::new();
    for row in evaluation::read_log(&out.join(evaluation::LOG_FILE))? {
        if wanted.contains(&(row.run.as_str(), row.policy_sha256.as_str()))
            && seeds.contains(&row.episode_seed)
        {
            rows.insert((row.run.clone(), row.episode_seed), row);
        }
    }
    Ok(rows.into_values().collect())
}

fn write_outputs(out: &Path, rows: &[EpisodeRow]) -> anyhow::Result<()> {
    evaluation::write_episodes(rows, &out.join(evaluation::EPISODES_FILE))?;
    let summary = evaluation::summarize(rows)?;
    write_json(
        &out.join(evaluation::SUMMARY_FILE),
        &serde_json::json!({
            "pvrkit_version": pvrkit::VERSION,
            "episodes": rows.len(),
            "runs": summary.runs,
            "conditions": summary.conditions,
        }),
    )?;
    let markdown = summary_markdown(&summary);
    std::fs::write(out.join("summary.md"), &markdown)
        .with_context(|| format!("writing {}", out.join("summary.md").display()))?;
    println!("{markdown}");
    eprintln!(
        "wrote {} episodes to {}",
        rows.len(),
        out.join(evaluation::EPISODES_FILE).display()
    );
    Ok(())
}

fn summary_markdown(summary: &Summary) -> String {
    let conditions: Vec<Vec<String>> = summary
        .conditions
        .iter()
        .map(|c| {
            vec![
                c.pvr.clone(),
                c.task.clone(),
                c.augmentation.clone(),
                c.seeds.to_string(),
                format!("{:.3}", c.iqm_success),
                format!("{:.3}", c.mean_success),
                format!("{:.3}..{:.3}", c.min_success, c.max_success),
            ]
        })
        .collect();
    let runs: Vec<Vec<String>> = summary
        .runs
        .iter()
        .map(|r| {
            vec![
                r.run.clone(),
                r.episodes.to_string(),
                r.successes.to_string(),
                format!("{:.3}", r.success_rate),
            ]
        })
        .collect();
    format!(
        "## Success per condition (IQM over seeds)\n\n{}\n## Success per run\n\n{}",
        markdown_table(
            &[
                "pvr",
                "task",
                "augmentation",
                "seeds",
                "IQM success",
                "mean",
                "range"
            ],
            &conditions
        ),
        markdown_table(&["run", "episodes", "successes", "success rate"], &runs)
    )
}
