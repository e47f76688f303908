//! `pvrkit report`: a study's results as `report.md` and a self-contained
//! `report.html`, with the PNG figures under `figures/` (see `pvrkit::report`).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;
use pvrkit::report::{self, EpisodeRef, Options, ReportRequest};

#[derive(Args)]
pub struct ReportArgs {
    /// A study file (`*.toml`: its `out` directory is reported) or a study's
    /// results directory (archive/, cache/, metrics/, probe/, runs/, eval/).
    pub input: PathBuf,
    /// Directory for report.md, report.html and figures/ (created if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// The episode of the PCA figure, `<task>/<split>/<seed>` [default: the
    /// first test episode of the first task].
    #[arg(long)]
    pub pca_episode: Option<EpisodeRef>,
}

pub fn run(args: ReportArgs) -> anyhow::Result<ExitCode> {
    run_request(&ReportRequest {
        results: report::results_dir(&args.input)?,
        out: args.out,
        options: Options {
            pca_episode: args.pca_episode,
        },
    })
}

pub fn run_request(request: &ReportRequest) -> anyhow::Result<ExitCode> {
    let written = report::write(request)?;
    println!(
        "report of {}: {}, {} ({} figures)",
        request.results.display(),
        written.markdown.display(),
        written.html.display(),
        written.figures
    );
    if written.notes > 0 {
        println!(
            "{} note(s) on missing parts, listed at the end of the report",
            written.notes
        );
    }
    Ok(ExitCode::SUCCESS)
}
