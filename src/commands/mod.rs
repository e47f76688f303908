//! One file per subcommand: argument definitions (clap) and the glue from
//! arguments to the library. Each `run` returns the process exit code.

pub mod archive;
pub mod cache;
pub mod encode;
pub mod metrics;
pub mod probe;
mod progress;
pub mod pvr;
pub mod record;
pub mod schema;
pub mod stats;
pub mod train;
