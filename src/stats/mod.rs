//! The paper's statistics: IQM, bootstrap intervals, Wilcoxon signed-rank, paired t-test, correlations.
//!
//! Every test matches SciPy 1.17 (`trim_mean`, `wilcoxon`, `ttest_rel`,
//! `pearsonr`, `spearmanr`, `binomtest(k, n).proportion_ci(method="wilson")`,
//! `norm.ppf`; the stratified bootstrap on numpy's own resamples) to 1e-6 on
//! the fixtures that `scripts/fixtures/make_stats_fixtures.py` writes to
//! `tests/fixtures/stats/`.
//! All p-values are two-sided. Where SciPy would answer NaN (constant input,
//! all-zero differences, too few values) pvrkit returns an [`Error`] that
//! says which case it is; non-finite inputs are errors too.
//!
//! - [`iqm()`]: the interquartile mean exactly as rliable / `trim_mean(x, 0.25)`
//!   (whole values trimmed; the [`iqm`](mod@iqm) module says why not fractional);
//! - [`bootstrap`]: seeded percentile intervals for IQMs, among them rliable's
//!   stratified bootstrap over tasks ([`stratified_iqm_interval()`]);
//! - [`wilson`]: Wilson intervals for a success rate over episodes, and the
//!   episodes a ±5-point interval needs ([`episodes_for_half_width()`]);
//! - [`wilcoxon()`], [`ttest_rel()`], [`pearson()`], [`spearman()`];
//! - [`compare_paired()`]: all of the above for one pair of conditions, and
//!   [`table`] to read such pairs from CSV/Parquet (`pvrkit stats`).

pub mod bootstrap;
pub mod correlation;
pub mod distributions;
pub mod iqm;
pub mod paired;
mod rank;
pub mod summary;
pub mod table;
pub mod ttest;
pub mod wilcoxon;
pub mod wilson;

#[cfg(test)]
mod scipy_fixtures;

pub use bootstrap::{
    iqm_interval, iqm_interval_from_draws, paired_iqm_intervals, stratified_iqm_interval,
    BootstrapConfig, Interval,
};
pub use correlation::{pearson, spearman, CorrelationResult};
pub use iqm::{iqm, trimmed_mean};
pub use paired::{compare_paired, PairedComparison};
pub use ttest::{ttest_rel, TTestResult};
pub use wilcoxon::{wilcoxon, WilcoxonMethod, WilcoxonResult};
pub use wilson::{episodes_for_half_width, wilson_interval, WilsonInterval};

use crate::{Error, Result};

/// Every value finite, or an error naming the first that is not.
pub(crate) fn check_finite(test: &'static str, sample: &'static str, values: &[f64]) -> Result<()> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(Error::NonFiniteValue {
            test,
            sample,
            index,
            value: values[index],
        }),
        None => Ok(()),
    }
}

/// Paired samples: equal lengths, at least `min` pairs, all finite.
pub(crate) fn check_paired(test: &'static str, x: &[f64], y: &[f64], min: usize) -> Result<()> {
    if x.len() != y.len() {
        return Err(Error::LengthMismatch {
            test,
            x_len: x.len(),
            y_len: y.len(),
        });
    }
    if x.len() < min {
        return Err(Error::TooFewValues {
            test,
            n: x.len(),
            min,
        });
    }
    check_finite(test, "x", x)?;
    check_finite(test, "y", y)
}

/// Arithmetic mean of a non-empty slice.
pub(crate) fn mean(values: &[f64]) -> f64 {
    values.iter().sum::<f64>() / values.len() as f64
}
