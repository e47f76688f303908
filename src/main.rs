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
    /// Record expert rollouts (MetaWorld, or Fetch with `--suite fetch`) into an MCAP
    /// archive (runs the Python recorder).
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
    /// Train the paper's behaviour-cloning policy on a cache's features — the
    /// MLP, or the causal transformer (`--policy ct`, one or several tasks) —
    /// one run directory per seed (finished seeds are skipped).
    Train(commands::train::TrainArgs),
    /// Roll trained policies out in MetaWorld on test seeds (closed loop):
    /// success per episode as Parquet, IQM over seeds per condition.
    Evaluate(commands::evaluate::EvaluateArgs),
    /// Run a whole study from a TOML file (record, encode, metrics, probe,
    /// train, evaluate), resuming where it stopped; show its status, or check it before it runs.
    #[command(subcommand)]
    Study(commands::study::StudyCommand),
    /// The paper's tables and figures from a study's results, as Markdown and
    /// a self-contained HTML page with PNG figures.
    Report(commands::report::ReportArgs),
    /// Write a rerun recording (.rrd) of episodes: frames, the PCA trajectory
    /// of their features per PVR, similarity to the next frame, actions.
    Inspect(commands::inspect::InspectArgs),
    /// The protobuf schemas pvrkit writes and reads.
    #[command(subcommand)]
    Schema(commands::schema::SchemaCommand),
    /// Paired tests (Wilcoxon, t-test, IQM with bootstrap intervals) of two
    /// conditions in a CSV/Parquet results file.
    Stats(commands::stats::StatsArgs),
}

fn main() -> std::process::ExitCode {
    pvrkit::parent::follow();
    quiet_on_closed_pipes();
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
        Command::Evaluate(args) => commands::evaluate::run(args),
        Command::Study(command) => commands::study::run(command),
        Command::Report(args) => commands::report::run(args),
        Command::Inspect(args) => commands::inspect::run(args),
        Command::Schema(command) => commands::schema::run(command),
        Command::Stats(args) => commands::stats::run(args),
    };
    match result {
        Ok(code) => code,
        Err(error) => {
            eprintln!("error: {}", message(&error));
            std::process::ExitCode::FAILURE
        }
    }
}

/// A closed stdout or stderr (`pvrkit … | head`) ends the process quietly, as
/// it ends `cat` or `grep` (killed by SIGPIPE: exit status 141 in a shell),
/// instead of the panic of Rust's `println!` on EPIPE. Rust ignores SIGPIPE
/// before `main`; this restores the default. Children are unaffected: Rust
/// resets it for the processes it spawns, and Python ignores it itself.
fn quiet_on_closed_pipes() {
    #[cfg(unix)]
    // SAFETY: setting a signal's disposition to its default touches no memory.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

/// The error and its causes, each cause once: a library error shows its I/O
/// source already (`path: Permission denied (os error 13)`), which anyhow's
/// chain would print a second time.
fn message(error: &anyhow::Error) -> String {
    let mut text = String::new();
    for cause in error.chain() {
        let cause = cause.to_string();
        // A cause the message already says (by its first line: a library
        // error's source may add a backtrace under it) is not said again.
        let said = cause.lines().next().unwrap_or_default();
        if !text.contains(said) {
            if !text.is_empty() {
                text.push_str(": ");
            }
            text.push_str(&cause);
        }
    }
    text
}
