//! `pvrkit inspect`: a rerun recording (.rrd) of archive episodes next to
//! their features, one or several PVRs side by side (see `pvrkit::inspect`).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;
use pvrkit::inspect::{self, InspectRequest};

#[derive(Args)]
pub struct InspectArgs {
    /// The archive the caches were encoded from (`pvrkit record --out`).
    #[arg(long)]
    pub archive: PathBuf,
    /// Feature caches to show, one per PVR (`pvrkit encode --cache`);
    /// repeatable or comma-separated.
    #[arg(long, value_delimiter = ',', required = true)]
    pub cache: Vec<PathBuf>,
    /// Episodes to show, as `<task>/<split>/<seed>` (e.g. drawer-open/test/1000000);
    /// repeatable or comma-separated.
    #[arg(long, value_delimiter = ',', required = true)]
    pub episode: Vec<String>,
    /// The rerun recording to write (.rrd); open it with `rerun FILE.rrd`.
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(args: InspectArgs) -> anyhow::Result<ExitCode> {
    run_request(&InspectRequest {
        archive: args.archive,
        caches: args.cache,
        episodes: args.episode,
        out: args.out,
    })
}

/// Checks and computes everything, prints what will be shown, writes the recording.
pub fn run_request(request: &InspectRequest) -> anyhow::Result<ExitCode> {
    let plan = inspect::plan(request)?;
    for episode in plan.episodes() {
        let pvrs: Vec<String> = episode
            .pvrs
            .iter()
            .map(|(name, dim)| format!("{name} {dim}-d"))
            .collect();
        println!(
            "{}: {} steps, {} ({})",
            episode.id,
            episode.steps,
            episode.cameras.join(", "),
            pvrs.join(", ")
        );
    }
    Ok(ExitCode::from(inspect::execute(&plan)?))
}
