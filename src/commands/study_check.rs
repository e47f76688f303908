//! `pvrkit study check STUDY.toml`: every problem of the study — its
//! settings, the suite's tasks, the PVRs and their checkpoints, the outputs,
//! the archive and caches it points at — listed at once, before anything
//! runs (`pvrkit::study::check`; `study run` refuses on the same list).

use std::path::PathBuf;
use std::process::ExitCode;

use super::PROBLEMS_FOUND;
use clap::Args;

#[derive(Args)]
#[command(after_long_help = "\
Exit status: 0 when the study is ready to run, 3 when problems were found (each printed on
its own line, naming its table or entry), 1 when the file cannot be read as a study.")]
pub struct StudyCheckArgs {
    /// The study file.
    pub study: PathBuf,
}

pub fn run(args: StudyCheckArgs) -> anyhow::Result<ExitCode> {
    let report = pvrkit::study::check::check_file(&args.study)?;
    for note in &report.study.notes {
        eprintln!("note: {note}");
    }
    if report.problems.is_empty() {
        println!("{}: no problems; ready to run", args.study.display());
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "{}: {} problem(s)",
        args.study.display(),
        report.problems.len()
    );
    for problem in &report.problems {
        println!("  - {problem}");
    }
    Ok(ExitCode::from(PROBLEMS_FOUND))
}
