//! `pvrkit metrics`: short- and long-range temporal entanglement of a cache's
//! features, per task and averaged over tasks: arguments → `pvrkit::metrics`
//! (`MetricsRequest` → `measure`) → the table and the JSON report.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::Args;
use pvrkit::augment::Augmentation;
use pvrkit::defaults;
use pvrkit::metrics::{self, Measured, MetricsRequest};

use super::{markdown_table, write_json};

#[derive(Args)]
pub struct MetricsArgs {
    /// The feature cache (`pvrkit encode --cache`).
    #[arg(long)]
    pub cache: PathBuf,
    /// Split whose episodes to measure.
    #[arg(long, default_value = defaults::METRICS_SPLIT)]
    pub split: String,
    /// Comma-separated tasks [default: every task in the split].
    #[arg(long, value_delimiter = ',')]
    pub tasks: Vec<String>,
    /// Measure the features with this augmentation appended as the trainer
    /// appends it ("PVR+TE", "PVR+FLARE"): the same vectors as the policy's
    /// input without its 4 proprio values.
    #[arg(long, value_enum, default_value_t = Augmentation::None)]
    pub augment: Augmentation,
    /// Measure the augmentation vector alone (the TE encoding, or FLARE's two
    /// differences), without the PVR features.
    #[arg(long, requires = "augment")]
    pub only_augmentation: bool,
    /// Also write the numbers as JSON to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

impl From<&MetricsArgs> for MetricsRequest {
    fn from(args: &MetricsArgs) -> Self {
        MetricsRequest {
            cache: args.cache.clone(),
            split: args.split.clone(),
            tasks: args.tasks.clone(),
            measured: Measured {
                augmentation: args.augment,
                only_augmentation: args.only_augmentation,
            },
        }
    }
}

pub fn run(args: MetricsArgs) -> anyhow::Result<ExitCode> {
    run_request(&MetricsRequest::from(&args), args.json.as_deref())
}

/// Runs the stage, prints its table and writes `json` if asked.
pub fn run_request(request: &MetricsRequest, json: Option<&Path>) -> anyhow::Result<ExitCode> {
    let report = metrics::measure(request)?;
    let result = &report.entanglement;
    let provenance = &report.provenance;
    let what = match (report.augment, report.only_augmentation) {
        (Augmentation::None, _) => provenance.pvr.clone(),
        (kind, true) => format!("{kind} alone"),
        (kind, false) => format!("{}+{kind}", provenance.pvr),
    };
    println!(
        "temporal entanglement of {what} ({}-d), split {}, cache {} ({})\n",
        result.dim,
        report.split,
        provenance.cache.display(),
        provenance.key_hash
    );
    let mut rows: Vec<Vec<String>> = result
        .tasks
        .iter()
        .map(|t| {
            vec![
                t.task.clone(),
                t.episodes.to_string(),
                t.frames.to_string(),
                format!("{:.4}", t.short_range),
                format!("{:.4}", t.long_range),
            ]
        })
        .collect();
    rows.push(vec![
        "all tasks".into(),
        result.episodes.to_string(),
        result.frames.to_string(),
        format!("{:.4}", result.short_range),
        format!("{:.4}", result.long_range),
    ]);
    print!(
        "{}",
        markdown_table(
            &["task", "episodes", "frames", "short-range", "long-range"],
            &rows
        )
    );
    if result.undefined_pairs + result.undefined_frames > 0 {
        println!(
            "\nleft out (zero vectors, whose cosine is undefined): {} consecutive pair(s) of \
             the short-range mean, {} frame(s) of the long-range mean",
            result.undefined_pairs, result.undefined_frames
        );
    }
    if let Some(path) = json {
        write_json(path, &report)?;
    }
    Ok(ExitCode::SUCCESS)
}
