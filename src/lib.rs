//! pvrkit: record expert demonstrations once, encode them once per frozen
//! pre-trained visual representation (PVR), then measure, probe, train and
//! evaluate from the feature cache.
//!
//! The modules follow the data flow (see ARCHITECTURE.md):
//! `archive` (MCAP demos) → `cache` (Parquet features) → `metrics` / `probe` /
//! `policy`, with `stats` for the paper's statistics.

pub mod archive;
pub mod atomic;
pub mod augment;
#[cfg(feature = "python")]
mod bindings;
pub mod cache;
pub mod cleanup;
pub mod defaults;
pub mod device;
pub mod digest;
pub mod encode;
pub mod encoders;
pub mod error;
pub mod evaluate;
pub mod executor;
pub mod image;
pub mod inspect;
pub mod kernels;
pub mod metrics;
pub mod parent;
pub mod parquet_read;
pub mod pca;
pub mod policy;
pub mod probe;
pub mod process;
pub mod proto;
pub mod python;
pub mod record;
pub mod report;
pub mod stats;
pub mod stored_path;
pub mod study;
pub mod suite;

pub use error::{Error, Result};

/// The pvrkit version, recorded in every file pvrkit writes.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
