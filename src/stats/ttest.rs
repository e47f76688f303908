//! The paired t-test, two-sided, as `scipy.stats.ttest_rel(x, y)`: a
//! one-sample t-test of d = x − y against 0 with n − 1 degrees of freedom.
//!
//! Fewer than two pairs is an error (the variance needs two). Differences
//! that are all equal (all zero included) have zero variance, so t is 0/0 or
//! ±∞; SciPy returns NaN or ±∞ there, pvrkit an [`Error::ConstantDifferences`].

use serde::Serialize;

use super::{check_paired, distributions::student_t_two_sided_p, mean};
use crate::{Error, Result};

const TEST: &str = "paired t-test";

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TTestResult {
    /// mean(d) / (sd(d) / √n), sd with n − 1 in the denominator.
    pub statistic: f64,
    /// Two-sided p-value.
    pub pvalue: f64,
    /// Degrees of freedom, n − 1.
    pub df: f64,
    /// mean(x − y).
    pub mean_difference: f64,
    pub n: usize,
}

/// Two-sided paired t-test of x − y.
pub fn ttest_rel(x: &[f64], y: &[f64]) -> Result<TTestResult> {
    check_paired(TEST, x, y, 2)?;
    let n = x.len();
    let differences: Vec<f64> = x.iter().zip(y).map(|(a, b)| a - b).collect();
    if differences.iter().all(|&d| d == differences[0]) {
        return Err(Error::ConstantDifferences {
            test: TEST,
            n,
            value: differences[0],
            consequence: "their variance is zero and t is undefined",
        });
    }
    let mean_difference = mean(&differences);
    let variance = differences
        .iter()
        .map(|d| (d - mean_difference).powi(2))
        .sum::<f64>()
        / (n - 1) as f64;
    let statistic = mean_difference / (variance / n as f64).sqrt();
    let df = (n - 1) as f64;
    Ok(TTestResult {
        statistic,
        pvalue: student_t_two_sided_p(statistic, df)?,
        df,
        mean_difference,
        n,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_example() {
        // d = [1, 2, 3]: mean 2, sd 1, t = 2 / (1/√3) = 2√3, df 2.
        let result = ttest_rel(&[2.0, 4.0, 6.0], &[1.0, 2.0, 3.0]).unwrap();
        assert!((result.statistic - 2.0 * 3f64.sqrt()).abs() < 1e-12);
        assert_eq!(result.df, 2.0);
        // Two-sided p for t with 2 df: 1 − t/√(t² + 2) = 1 − √12/√14.
        let expected = 1.0 - (12f64 / 14.0).sqrt();
        assert!(
            (result.pvalue - expected).abs() < 1e-12,
            "{}",
            result.pvalue
        );
    }

    #[test]
    fn degenerate_inputs_are_errors() {
        assert!(matches!(
            ttest_rel(&[1.0], &[0.0]),
            Err(Error::TooFewValues { n: 1, min: 2, .. })
        ));
        let err = ttest_rel(&[1.0, 2.0, 3.0], &[1.0, 2.0, 3.0]).unwrap_err();
        assert!(matches!(err, Error::ConstantDifferences { .. }), "{err}");
        let err = ttest_rel(&[1.5, 2.5], &[1.0, 2.0]).unwrap_err();
        assert!(err.to_string().contains("are 0.5"), "{err}");
    }
}
