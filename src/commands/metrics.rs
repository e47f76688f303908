//! `pvrkit metrics`: short- and long-range temporal entanglement of a cache's
//! features, per task and averaged over tasks (see `pvrkit::metrics`).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;
use pvrkit::augment::Augmentation;
use pvrkit::cache::{Cache, Selection};
use pvrkit::metrics::{self, Entanglement, Measured};

use super::{markdown_table, write_json, CacheProvenance};

#[derive(Args)]
pub struct MetricsArgs {
    /// The feature cache (`pvrkit encode --cache`).
    #[arg(long)]
    pub cache: PathBuf,
    /// Split whose episodes to measure.
    #[arg(long, default_value = "train")]
    pub split: String,
    /// Comma-separated tasks [default: every task in the split].
    #[arg(long, value_delimiter = ',')]
    pub tasks: Vec<String>,
    /// Measure the features with this augmentation appended, exactly as the
    /// trainer builds its inputs ("PVR+TE", "PVR+FLARE").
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

/// What `--json` writes.
#[derive(serde::Serialize)]
struct Report<'a> {
    #[serde(flatten)]
    provenance: CacheProvenance<'a>,
    split: &'a str,
    augment: Augmentation,
    only_augmentation: bool,
    #[serde(flatten)]
    entanglement: &'a Entanglement,
}

pub fn run(args: MetricsArgs) -> anyhow::Result<ExitCode> {
    let cache = Cache::open(&args.cache)?;
    let selection = Selection {
        splits: Some(vec![args.split.clone()]),
        tasks: (!args.tasks.is_empty()).then(|| args.tasks.clone()),
    };
    let features = cache.load(&selection)?;
    if let Some(missing) = args.tasks.iter().find(|t| !features.tasks().contains(t)) {
        anyhow::bail!(
            "{}: no episode of task '{missing}' in split '{}' (tasks there: {})",
            cache.dir.display(),
            args.split,
            cache
                .load(&Selection::split(&args.split))
                .map(|all| all.tasks().join(", "))
                .unwrap_or_default()
        );
    }
    if features.episodes.is_empty() {
        anyhow::bail!(
            "{}: split '{}' holds no episode",
            cache.dir.display(),
            args.split
        );
    }
    let measured = Measured {
        augmentation: args.augment,
        only_augmentation: args.only_augmentation,
    };
    let result = metrics::entanglement(&features, measured)?;

    let what = match (args.augment, args.only_augmentation) {
        (Augmentation::None, _) => cache.manifest.key.pvr.clone(),
        (kind, true) => format!("{kind} alone"),
        (kind, false) => format!("{}+{kind}", cache.manifest.key.pvr),
    };
    println!(
        "temporal entanglement of {what} ({}-d), split {}, cache {} ({})\n",
        result.dim,
        args.split,
        cache.dir.display(),
        cache.manifest.key_hash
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
    if let Some(path) = &args.json {
        let report = Report {
            provenance: CacheProvenance::of(&cache),
            split: &args.split,
            augment: args.augment,
            only_augmentation: args.only_augmentation,
            entanglement: &result,
        };
        write_json(path, &report)?;
    }
    Ok(ExitCode::SUCCESS)
}
