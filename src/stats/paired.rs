//! Everything `pvrkit stats` reports for one pair of conditions: means, IQMs
//! with bootstrap intervals, the Wilcoxon signed-rank test and the paired
//! t-test, on the same pairs.

use super::bootstrap::{paired_iqm_intervals, BootstrapConfig, PairedIqmIntervals};
use super::ttest::{ttest_rel, TTestResult};
use super::wilcoxon::{wilcoxon, WilcoxonResult};
use super::{check_paired, iqm, mean};
use crate::Result;

#[derive(Debug)]
pub struct PairedComparison {
    pub n: usize,
    pub mean_a: f64,
    pub mean_b: f64,
    /// mean(a − b), which equals mean(a) − mean(b).
    pub mean_difference: f64,
    pub iqm_a: f64,
    pub iqm_b: f64,
    /// IQM(a) − IQM(b): the gap between the two aggregates (not the IQM of
    /// the differences).
    pub iqm_difference: f64,
    pub intervals: PairedIqmIntervals,
    /// A test that is undefined for these pairs (say, all differences zero)
    /// is an error here, and the other numbers still stand.
    pub wilcoxon: Result<WilcoxonResult>,
    pub ttest: Result<TTestResult>,
}

/// Compares paired samples a and b (pair i is `(a[i], b[i])`); `strata` as in
/// [`paired_iqm_intervals`].
pub fn compare_paired(
    a: &[f64],
    b: &[f64],
    strata: Option<&[usize]>,
    bootstrap: &BootstrapConfig,
) -> Result<PairedComparison> {
    check_paired("paired comparison", a, b, 1)?;
    let differences: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
    let iqm_a = iqm(a)?;
    let iqm_b = iqm(b)?;
    Ok(PairedComparison {
        n: a.len(),
        mean_a: mean(a),
        mean_b: mean(b),
        mean_difference: mean(&differences),
        iqm_a,
        iqm_b,
        iqm_difference: iqm_a - iqm_b,
        intervals: paired_iqm_intervals(a, b, strata, bootstrap)?,
        wilcoxon: wilcoxon(a, b),
        ttest: ttest_rel(a, b),
    })
}
