//! One file per subcommand: argument definitions (clap) and the glue from
//! arguments to the library. Each `run` returns the process exit code.

pub mod archive;
pub mod cache;
pub mod encode;
pub mod evaluate;
pub mod inspect;
pub mod metrics;
pub mod probe;
mod progress;
pub mod pvr;
pub mod record;
pub mod report;
pub mod schema;
pub mod stats;
pub mod study;
pub mod study_check;
pub mod study_run;
pub mod study_status;
pub mod train;

/// The exit status of a check that found problems in the data (`archive
/// validate`, `study check`); 1 is an error of its own, 2 a usage error.
pub const PROBLEMS_FOUND: u8 = 3;

/// Writes `value` as pretty JSON to `path` (atomically).
pub fn write_json(path: &std::path::Path, value: &impl serde::Serialize) -> anyhow::Result<()> {
    // Into directories made if missing, as every other output (`--out`) is.
    if let Some(dir) = path.parent().filter(|dir| !dir.as_os_str().is_empty()) {
        pvrkit::atomic::create_dir_all(dir)?;
    }
    Ok(pvrkit::atomic::write_json(path, value)?)
}

pub use pvrkit::report::markdown_table;
