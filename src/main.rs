//! The `pvrkit` command line. This is the only place that turns errors into
//! exit codes: every subcommand returns `anyhow::Result`.

use clap::{Parser, Subcommand};

mod commands;

/// pvrkit: record expert demonstrations once, encode them once per frozen
/// pre-trained visual representation (PVR), then measure, probe, train and
/// evaluate from the feature cache.
#[derive(Parser)]
#[command(name = "pvrkit", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Record MetaWorld expert rollouts into an MCAP archive (runs the Python recorder).
    Record(commands::record::RecordArgs),
    /// Inspect and check a recorded archive.
    #[command(subcommand)]
    Archive(commands::archive::ArchiveCommand),
    /// Encode an archive's frames with one PVR into a Parquet feature cache
    /// (incremental: only new or changed episodes are encoded).
    Encode(commands::encode::EncodeArgs),
    /// Inspect a feature cache.
    #[command(subcommand)]
    Cache(commands::cache::CacheCommand),
    /// The PVR zoo: list the encoders, inspect and convert checkpoint files.
    #[command(subcommand)]
    Pvr(commands::pvr::PvrCommand),
    /// Short- and long-range temporal entanglement of a cache's features.
    Metrics(commands::metrics::MetricsArgs),
    /// The task-progression probe: how well a shallow MLP on the features
    /// predicts progress on held-out episodes.
    Probe(commands::probe::ProbeArgs),
    /// Train the paper's behaviour-cloning MLP policy on a cache's features,
    /// one run directory per seed (finished seeds are skipped).
    Train(commands::train::TrainArgs),
    /// The protobuf schemas pvrkit writes and reads.
    #[command(subcommand)]
    Schema(commands::schema::SchemaCommand),
    /// Paired tests (Wilcoxon, t-test, IQM with bootstrap intervals) of two
    /// conditions in a CSV/Parquet results file.
    Stats(commands::stats::StatsArgs),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Record(args) => commands::record::run(args),
        Command::Archive(command) => commands::archive::run(command),
        Command::Encode(args) => commands::encode::run(args),
        Command::Cache(command) => commands::cache::run(command),
        Command::Pvr(command) => commands::pvr::run(command),
        Command::Metrics(args) => commands::metrics::run(args),
        Command::Probe(args) => commands::probe::run(args),
        Command::Train(args) => commands::train::run(args),
        Command::Schema(command) => commands::schema::run(command),
        Command::Stats(args) => commands::stats::run(args),
    };
    match result {
        Ok(code) => code,
        Err(error) => {
            eprintln!("error: {error:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
