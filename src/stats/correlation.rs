//! Pearson's and Spearman's correlation with two-sided p-values, as
//! `scipy.stats.pearsonr` and `scipy.stats.spearmanr` compute them.
//!
//! - Pearson: r of the centred samples; under the null r follows a beta
//!   distribution on (−1, 1) with a = b = n/2 − 1, so p = 2·I_{(1−|r|)/2}(a, a).
//! - Spearman: Pearson's r of the average ranks; p from Student's t with
//!   n − 2 degrees of freedom, t = r·√((n − 2)/((1 + r)(1 − r))).
//!
//! Fewer than 3 pairs is an error (with two points r is ±1 whatever the data;
//! SciPy returns r = ±1, p = 1 for Pearson and NaN for Spearman). A constant
//! sample is an error naming it ([`Error::ConstantInput`]); SciPy returns NaN.

use serde::Serialize;

use super::{check_paired, distributions, mean, rank::average_ranks};
use crate::{Error, Result};

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CorrelationResult {
    /// The correlation coefficient, in [−1, 1].
    pub statistic: f64,
    /// Two-sided p-value for "no correlation".
    pub pvalue: f64,
    pub n: usize,
}

/// Pearson's product-moment correlation.
pub fn pearson(x: &[f64], y: &[f64]) -> Result<CorrelationResult> {
    const TEST: &str = "Pearson correlation";
    check_correlation_input(TEST, x, y)?;
    let n = x.len();
    let r = pearson_r(x, y);
    // 2 · beta(a, a, loc=−1, scale=2).sf(|r|), a = n/2 − 1.
    let a = n as f64 / 2.0 - 1.0;
    let tail = distributions::reg_inc_beta(a, a, (1.0 - r.abs()) / 2.0, (1.0 + r.abs()) / 2.0)?;
    Ok(CorrelationResult {
        statistic: r,
        pvalue: (2.0 * tail).min(1.0),
        n,
    })
}

/// Spearman's rank correlation (average ranks for ties).
pub fn spearman(x: &[f64], y: &[f64]) -> Result<CorrelationResult> {
    const TEST: &str = "Spearman correlation";
    check_correlation_input(TEST, x, y)?;
    let n = x.len();
    let (rank_x, _) = average_ranks(x);
    let (rank_y, _) = average_ranks(y);
    let r = corrcoef(&rank_x, &rank_y);
    let df = (n - 2) as f64;
    let t = r * (df / ((r + 1.0) * (1.0 - r))).max(0.0).sqrt();
    Ok(CorrelationResult {
        statistic: r,
        pvalue: distributions::student_t_two_sided_p(t, df)?,
        n,
    })
}

fn check_correlation_input(test: &'static str, x: &[f64], y: &[f64]) -> Result<()> {
    check_paired(test, x, y, 3)?;
    for (sample, values) in [("x", x), ("y", y)] {
        if values.iter().all(|&v| v == values[0]) {
            return Err(Error::ConstantInput {
                test,
                sample,
                value: values[0],
            });
        }
    }
    Ok(())
}

/// r of non-constant finite samples, computed as SciPy does: centre, scale
/// each by its largest magnitude before taking the norm (no overflow), clip.
fn pearson_r(x: &[f64], y: &[f64]) -> f64 {
    let centred = |v: &[f64]| {
        let m = mean(v);
        let c: Vec<f64> = v.iter().map(|a| a - m).collect();
        let largest = c.iter().fold(0.0f64, |acc, a| acc.max(a.abs()));
        let norm = largest * c.iter().map(|a| (a / largest).powi(2)).sum::<f64>().sqrt();
        c.into_iter().map(|a| a / norm).collect::<Vec<f64>>()
    };
    let (cx, cy) = (centred(x), centred(y));
    let r: f64 = cx.iter().zip(&cy).map(|(a, b)| a * b).sum();
    r.clamp(-1.0, 1.0)
}

/// r as `numpy.corrcoef` computes it (SciPy's `spearmanr` uses it):
/// cov / σx / σy with n − 1 normalisation. Identical ranks give exactly 1.
fn corrcoef(x: &[f64], y: &[f64]) -> f64 {
    let (mx, my) = (mean(x), mean(y));
    let factor = 1.0 / (x.len() - 1) as f64;
    let dot = |u: &dyn Fn(usize) -> f64, v: &dyn Fn(usize) -> f64| {
        (0..x.len()).map(|i| u(i) * v(i)).sum::<f64>() * factor
    };
    let cx = |i: usize| x[i] - mx;
    let cy = |i: usize| y[i] - my;
    let r = dot(&cx, &cy) / dot(&cx, &cx).sqrt() / dot(&cy, &cy).sqrt();
    r.clamp(-1.0, 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn perfect_correlations() {
        let x = [1.0, 2.0, 3.0, 4.0];
        let up = pearson(&x, &[2.0, 4.0, 6.0, 8.0]).unwrap();
        assert!((up.statistic - 1.0).abs() < 1e-15);
        assert!(up.pvalue < 1e-12);
        let down = spearman(&x, &[10.0, 5.0, 1.0, 0.5]).unwrap();
        assert_eq!(down.statistic, -1.0);
        assert_eq!(down.pvalue, 0.0);
    }

    #[test]
    fn three_points_hand_computed() {
        // r = 0.5 for (1,2,3) vs (1,3,2); with n = 3 the null of r is the
        // arcsine law on (−1, 1), so p = 1 − 2·asin(|r|)/π = 2/3.
        let result = pearson(&[1.0, 2.0, 3.0], &[1.0, 3.0, 2.0]).unwrap();
        assert!((result.statistic - 0.5).abs() < 1e-15);
        assert!(
            (result.pvalue - 2.0 / 3.0).abs() < 1e-13,
            "{}",
            result.pvalue
        );
    }

    #[test]
    fn degenerate_inputs_are_errors() {
        let err = pearson(&[1.0, 2.0], &[3.0, 4.0]).unwrap_err();
        assert!(
            matches!(err, Error::TooFewValues { n: 2, min: 3, .. }),
            "{err}"
        );
        let err = spearman(&[1.0, 2.0, 3.0], &[4.0, 4.0, 4.0]).unwrap_err();
        assert!(
            matches!(err, Error::ConstantInput { sample: "y", .. }),
            "{err}"
        );
        assert!(err.to_string().contains("y is constant"), "{err}");
    }
}
