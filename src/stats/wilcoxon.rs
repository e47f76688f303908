//! The Wilcoxon signed-rank test on paired samples, two-sided, as
//! `scipy.stats.wilcoxon(x, y)` computes it with its defaults
//! (`zero_method='wilcox'`, `correction=False`, `method='auto'`) in SciPy 1.17.
//!
//! With d = x − y, zero differences are dropped (Wilcoxon's own rule) and the
//! rest are ranked by |d|, ties getting their mean rank. R+ and R− are the rank
//! sums of the positive and negative differences; the reported statistic is
//! min(R+, R−), as SciPy reports it for the two-sided test.
//!
//! SciPy's `method='auto'` picks the null distribution of R+ by these rules,
//! where n counts every pair, zeros included:
//!
//! 1. n > 50: normal approximation.
//! 2. no zero differences and no ties in |d|: the exact distribution of R+
//!    (every sign pattern of the ranks 1..n equally likely).
//! 3. otherwise, n ≤ 13: a permutation test over all 2^n sign flips, which is
//!    exact for the tied ranks at hand (the conditional null distribution).
//! 4. otherwise: normal approximation.
//!
//! Exact cases (2 and 3) are one computation here: the null distribution of
//! the sum of a random subset of the actual (possibly tied) ranks, counted by
//! dynamic programming over doubled ranks, which are integers. The two-sided
//! p-value is 2·min(P(R+ ≤ r), P(R+ ≥ r)), capped at 1. The normal
//! approximation uses mean n'(n'+1)/4 and variance
//! (n'(n'+1)(2n'+1) − Σ(t³ − t)/2)/24 over the n' non-zero differences and
//! their tie groups t, without continuity correction.
//!
//! Small samples: with n' non-zero differences the exact p-value is never
//! below 2/2^n', so n' < 6 cannot reach p < 0.05. All differences zero is an
//! error ([`Error::ConstantDifferences`]), not p = 1 or NaN.

use serde::Serialize;

use super::{check_paired, distributions::normal_two_sided_p, rank::average_ranks};
use crate::{Error, Result};

const TEST: &str = "Wilcoxon signed-rank test";

/// Which null distribution gave the p-value.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum WilcoxonMethod {
    /// Exact distribution of R+, no ties or zeros (SciPy's `method='exact'`).
    Exact,
    /// Exact sign-flip distribution of the tied ranks (SciPy's permutation test
    /// over all 2^n sign patterns).
    ExactWithTies,
    /// Normal approximation with tie correction.
    Normal,
}

impl WilcoxonMethod {
    pub fn describe(self) -> &'static str {
        match self {
            WilcoxonMethod::Exact => "exact",
            WilcoxonMethod::ExactWithTies => "exact, ties",
            WilcoxonMethod::Normal => "normal approx.",
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct WilcoxonResult {
    /// min(R+, R−), SciPy's two-sided `statistic`.
    pub statistic: f64,
    /// Two-sided p-value.
    pub pvalue: f64,
    pub method: WilcoxonMethod,
    /// Rank sum of the positive differences x − y.
    pub r_plus: f64,
    /// Rank sum of the negative differences.
    pub r_minus: f64,
    /// Pairs given.
    pub n: usize,
    /// Pairs with x = y, left out of the ranking.
    pub n_zero: usize,
    /// −|z| for the normal approximation (SciPy's `zstatistic`), else `None`.
    pub zstatistic: Option<f64>,
}

/// Two-sided Wilcoxon signed-rank test of x − y.
pub fn wilcoxon(x: &[f64], y: &[f64]) -> Result<WilcoxonResult> {
    check_paired(TEST, x, y, 1)?;
    let n = x.len();
    let differences: Vec<f64> = x.iter().zip(y).map(|(a, b)| a - b).collect();
    let nonzero: Vec<f64> = differences.iter().copied().filter(|&d| d != 0.0).collect();
    let n_zero = n - nonzero.len();
    if nonzero.is_empty() {
        return Err(Error::ConstantDifferences {
            test: TEST,
            n,
            value: 0.0,
            consequence: "zero_method='wilcox' drops every pair and nothing is left to rank",
        });
    }

    let magnitudes: Vec<f64> = nonzero.iter().map(|d| d.abs()).collect();
    let (ranks, tie_groups) = average_ranks(&magnitudes);
    let has_ties = tie_groups.iter().any(|&t| t > 1);
    let (mut r_plus, mut r_minus) = (0.0, 0.0);
    for (d, r) in nonzero.iter().zip(&ranks) {
        if *d > 0.0 {
            r_plus += r;
        } else {
            r_minus += r;
        }
    }

    let method = if n > 50 {
        WilcoxonMethod::Normal
    } else if !has_ties && n_zero == 0 {
        WilcoxonMethod::Exact
    } else if n <= 13 {
        WilcoxonMethod::ExactWithTies
    } else {
        WilcoxonMethod::Normal
    };

    let (pvalue, zstatistic) = match method {
        WilcoxonMethod::Exact | WilcoxonMethod::ExactWithTies => {
            (exact_two_sided_p(&nonzero, &ranks), None)
        }
        WilcoxonMethod::Normal => {
            let count = nonzero.len() as f64;
            let mean = count * (count + 1.0) / 4.0;
            let tie_term: f64 = tie_groups
                .iter()
                .map(|&t| {
                    let t = t as f64;
                    t * t * t - t
                })
                .sum();
            let variance = (count * (count + 1.0) * (2.0 * count + 1.0) - tie_term / 2.0) / 24.0;
            let z = (r_plus - mean) / variance.sqrt();
            (normal_two_sided_p(z)?, Some(-z.abs()))
        }
    };

    Ok(WilcoxonResult {
        statistic: r_plus.min(r_minus),
        pvalue,
        method,
        r_plus,
        r_minus,
        n,
        n_zero,
        zstatistic,
    })
}

/// 2·min(P(R+ ≤ r), P(R+ ≥ r)) under random signs of the given ranks.
fn exact_two_sided_p(differences: &[f64], ranks: &[f64]) -> f64 {
    // Ranks are multiples of 1/2, so doubled ranks are exact integers.
    let doubled: Vec<usize> = ranks.iter().map(|r| (2.0 * r).round() as usize).collect();
    let observed: usize = differences
        .iter()
        .zip(&doubled)
        .filter(|(d, _)| **d > 0.0)
        .map(|(_, r)| r)
        .sum();
    let total: usize = doubled.iter().sum();
    // counts[s] = number of sign patterns whose positive ranks sum to s/2.
    // With at most 50 ranks the counts stay below 2^50: u64 and f64 are exact.
    let mut counts = vec![0u64; total + 1];
    counts[0] = 1;
    let mut reach = 0;
    for &r in &doubled {
        for s in (0..=reach).rev() {
            if counts[s] > 0 {
                counts[s + r] += counts[s];
            }
        }
        reach += r;
    }
    let patterns = 2f64.powi(doubled.len() as i32);
    let at_most: u64 = counts[..=observed].iter().sum();
    let at_least: u64 = counts[observed..].iter().sum();
    let p = 2.0 * (at_most.min(at_least) as f64) / patterns;
    p.min(1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn all_positive_small_sample_has_the_smallest_exact_p() {
        let x = [1.0, 2.0, 3.0, 4.0, 5.0];
        let y = [0.0; 5];
        let result = wilcoxon(&x, &y).unwrap();
        assert_eq!(result.method, WilcoxonMethod::Exact);
        assert_eq!(result.statistic, 0.0);
        assert_eq!(result.r_plus, 15.0);
        assert_eq!(result.pvalue, 2.0 / 32.0);
    }

    #[test]
    fn one_pair_gives_p_one() {
        let result = wilcoxon(&[2.0], &[1.0]).unwrap();
        assert_eq!(result.pvalue, 1.0);
        assert_eq!(result.statistic, 0.0);
    }

    #[test]
    fn all_zero_differences_are_an_error() {
        let err = wilcoxon(&[0.5, 0.7, 0.1], &[0.5, 0.7, 0.1]).unwrap_err();
        assert!(
            matches!(err, Error::ConstantDifferences { n: 3, .. }),
            "{err}"
        );
        assert!(
            err.to_string().contains("all 3 paired differences are 0"),
            "{err}"
        );
    }

    #[test]
    fn zeros_are_dropped_and_counted() {
        let result = wilcoxon(&[1.0, 2.0, 3.0, 5.0], &[1.0, 1.0, 1.0, 1.0]).unwrap();
        assert_eq!(result.n_zero, 1);
        assert_eq!(result.method, WilcoxonMethod::ExactWithTies);
        // Three positive differences: the 1 of 8 patterns at each extreme.
        assert_eq!(result.pvalue, 0.25);
    }

    #[test]
    fn rejects_bad_input() {
        assert!(matches!(
            wilcoxon(&[1.0, 2.0], &[1.0]),
            Err(Error::LengthMismatch { .. })
        ));
        assert!(matches!(
            wilcoxon(&[], &[]),
            Err(Error::TooFewValues { .. })
        ));
        assert!(matches!(
            wilcoxon(&[1.0, f64::INFINITY], &[0.0, 0.0]),
            Err(Error::NonFiniteValue { index: 1, .. })
        ));
    }
}
