//! The library's error type: every variant says what went wrong and where
//! (which file, which episode, which offset), so the CLI can print it as is.

use std::path::PathBuf;

pub type Result<T, E = Error> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    #[error("{path}: not a pvrkit archive directory ({reason})")]
    NotAnArchive { path: PathBuf, reason: String },

    #[error("{path}: corrupt MCAP data at byte offset {offset}: {reason}")]
    CorruptMcap {
        path: PathBuf,
        offset: u64,
        reason: String,
    },

    #[error("{path}: {reason}")]
    BadEpisode { path: PathBuf, reason: String },

    #[error("{path}: message on {topic} at log time {log_time_ns} ns does not decode as {schema}: {reason}")]
    BadMessage {
        path: PathBuf,
        topic: String,
        schema: String,
        log_time_ns: u64,
        reason: String,
    },

    #[error("{0}")]
    InvalidArgument(String),

    #[error("{program}: {reason}")]
    External { program: String, reason: String },

    #[error("{path}: locked by another writer ({holder}); wait for it to finish, or remove the file if that process is gone")]
    CacheLocked { path: PathBuf, holder: String },

    #[error("{path}: this cache holds features of another key ({found}); refusing to mix them with {wanted}. Use another --cache directory")]
    CacheKeyMismatch {
        path: PathBuf,
        found: String,
        wanted: String,
    },

    #[error("{path}: {reason}")]
    BadCache { path: PathBuf, reason: String },

    #[error("{path}: {source}")]
    Parquet {
        path: PathBuf,
        #[source]
        source: parquet::errors::ParquetError,
    },

    #[error("{path}: {source}")]
    Arrow {
        path: PathBuf,
        #[source]
        source: arrow::error::ArrowError,
    },

    #[error("{episode}, step {step}: the encoder output holds NaN or Inf (feature {index})")]
    NonFiniteFeature {
        episode: String,
        step: usize,
        index: usize,
    },

    /// A statistic was given fewer values than it is defined for.
    #[error("{test}: needs at least {min} values, got {n}")]
    TooFewValues {
        test: &'static str,
        n: usize,
        min: usize,
    },

    #[error("{test}: {sample}[{index}] is {value}, not a finite number")]
    NonFiniteValue {
        test: &'static str,
        sample: &'static str,
        index: usize,
        value: f64,
    },

    #[error("{test}: the paired samples have different lengths ({x_len} and {y_len})")]
    LengthMismatch {
        test: &'static str,
        x_len: usize,
        y_len: usize,
    },

    #[error(
        "{test}: {sample} is constant (every value is {value}), so the correlation is undefined"
    )]
    ConstantInput {
        test: &'static str,
        sample: &'static str,
        value: f64,
    },

    #[error("{test}: all {n} paired differences are {value}, so {consequence}")]
    ConstantDifferences {
        test: &'static str,
        n: usize,
        value: f64,
        consequence: &'static str,
    },

    #[error("{function}: {reason}")]
    NumericalFailure {
        function: &'static str,
        reason: String,
    },

    /// A results table (CSV/Parquet) that cannot be used as a whole.
    #[error("{path}: {reason}")]
    BadTable { path: PathBuf, reason: String },

    #[error("{path}: column {column:?}: {reason}")]
    BadColumn {
        path: PathBuf,
        column: String,
        reason: String,
    },

    /// `row` counts data rows from 1, after the header.
    #[error("{path}: row {row}, column {column:?}: {reason}")]
    BadCell {
        path: PathBuf,
        row: usize,
        column: String,
        reason: String,
    },

    #[error("unknown PVR id {id:?}; valid ids: {valid}")]
    UnknownPvr { id: String, valid: String },

    #[error("no weights for PVR {id}: {looked}; {hint}")]
    WeightsNotFound {
        id: String,
        looked: String,
        hint: String,
    },

    #[error("{path}: cannot read as a checkpoint: {reason}")]
    BadCheckpoint { path: PathBuf, reason: String },

    #[error("{path}: weights do not fit PVR {id}: {report}")]
    WeightsMismatch {
        path: PathBuf,
        id: String,
        report: String,
    },

    #[error("encoder {id}: {context}: {}", candle_message(source))]
    Model {
        id: String,
        context: String,
        #[source]
        source: candle_core::Error,
    },

    #[error("policy {policy}: {context}: {}", candle_message(source))]
    PolicyModel {
        policy: String,
        context: String,
        #[source]
        source: candle_core::Error,
    },

    #[error("study item {item}: {reason}")]
    WorkFailed { item: String, reason: String },

    #[error("--device {device}: {reason}")]
    DeviceUnavailable { device: String, reason: String },

    #[error("{path}: no {split} episodes of task {task:?}; tasks with {split} episodes in this cache: {valid}")]
    UnknownTask {
        path: PathBuf,
        task: String,
        split: String,
        valid: String,
    },

    #[error("{run}: this policy was trained on features of {run_key}, but {cache} holds features of {cache_key}; use a cache of the same PVR and key")]
    RunCacheMismatch {
        run: PathBuf,
        cache: PathBuf,
        run_key: String,
        cache_key: String,
    },

    #[error("{path}: {reason}")]
    BadRun { path: PathBuf, reason: String },

    #[error("{path}: holds a finished run with other settings ({reason}); pass --overwrite to retrain it, or choose another --out")]
    RunConflict { path: PathBuf, reason: String },

    #[error("{path}: {reason}")]
    BadStudy { path: PathBuf, reason: String },

    #[error("{path}: {reason}")]
    BadEvaluation { path: PathBuf, reason: String },

    #[error("{path}: not a directory, so the output directory {wanted} cannot be made there")]
    NotADirectory { path: PathBuf, wanted: PathBuf },

    /// An input found when the run was planned that is gone when its turn comes.
    #[error("{path}: the file is gone; it was there when this {stage} began (deleted or moved while it ran?). What was finished before it is kept; run the {stage} again to go on without it")]
    InputVanished { path: PathBuf, stage: &'static str },

    /// `pvrkit record` into an archive made with other software versions.
    #[error("{archive}: its episode {episode} was recorded with other versions than this recording would have: {differences}. Record into another archive, or pass --allow-mixed-versions to mix them (`pvrkit archive validate` will report the mix)")]
    MixedVersions {
        archive: PathBuf,
        episode: PathBuf,
        differences: String,
    },
}

/// A candle error as one line for a person: without the backtrace candle
/// attaches when `RUST_BACKTRACE` is set, its contexts joined.
pub fn candle_message(error: &candle_core::Error) -> String {
    use candle_core::Error as Candle;
    match error {
        Candle::WithBacktrace { inner, .. } => candle_message(inner),
        Candle::Context { inner, context } => format!("{context}: {}", candle_message(inner)),
        Candle::WithPath { inner, path } => {
            format!("{}: {}", path.display(), candle_message(inner))
        }
        other => other.to_string().lines().collect::<Vec<_>>().join("; "),
    }
}

impl Error {
    /// Wraps an I/O error with the path it concerns.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }

    /// This error, or [`Error::InputVanished`] if it says that `path` does
    /// not exist: for inputs that existed when `stage` planned its work.
    pub fn vanished(self, path: &std::path::Path, stage: &'static str) -> Self {
        match &self {
            Error::Io { path: at, source }
                if at == path && source.kind() == std::io::ErrorKind::NotFound =>
            {
                Error::InputVanished {
                    path: path.to_path_buf(),
                    stage,
                }
            }
            _ => self,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_model_error_reads_as_one_line_without_candles_backtrace() {
        let candle = candle_core::Error::WithBacktrace {
            inner: Box::new(candle_core::Error::Msg("shape mismatch".into())),
            backtrace: Box::new(std::backtrace::Backtrace::force_capture()),
        };
        let error = Error::Model {
            id: "vc1-vitb16".into(),
            context: "forward".into(),
            source: candle,
        };
        assert_eq!(
            error.to_string(),
            "encoder vc1-vitb16: forward: shape mismatch"
        );
    }
}
