//! `pvrkit study run|status|check STUDY.toml`: the whole experiment of a study file
//! (see `pvrkit::study` for the file and the output layout). `run` is
//! `study_run.rs`, `status` is `study_status.rs`, `check` is `study_check.rs`.

use std::process::ExitCode;

use clap::Subcommand;

use super::study_check::{self, StudyCheckArgs};
use super::study_run::{self, StudyRunArgs};
use super::study_status::{self, StudyStatusArgs};

#[derive(Subcommand)]
pub enum StudyCommand {
    /// Run (or resume) every stage of the study: record, encode, metrics,
    /// probe, train, evaluate, report, inspect.
    Run(StudyRunArgs),
    /// What is done, running and left, read from the output directory.
    Status(StudyStatusArgs),
    /// Every problem of the study (settings, tasks, PVRs and checkpoints,
    /// outputs, archive and caches) at once, before anything runs; `run`
    /// refuses on the same list.
    Check(StudyCheckArgs),
}

pub fn run(command: StudyCommand) -> anyhow::Result<ExitCode> {
    match command {
        StudyCommand::Run(args) => study_run::run(args),
        StudyCommand::Status(args) => study_status::run(args),
        StudyCommand::Check(args) => study_check::run(args),
    }
}
