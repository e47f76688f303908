//! The interquartile mean (IQM), the paper's aggregate over seeds.
//!
//! pvrkit's IQM is exactly rliable's: `rliable.metrics.aggregate_iqm` is
//! `scipy.stats.trim_mean(scores, proportiontocut=0.25, axis=None)`, and
//! `trim_mean` cuts `int(0.25 * n)` whole values from each end of the sorted
//! sample and averages the rest. Nothing is trimmed fractionally: for n = 5
//! one value goes from each end (the mean of the middle three), for n < 4
//! nothing is trimmed (the plain mean). A weighted IQM that keeps a fraction
//! of the boundary values would give other numbers than the published
//! rliable tables for n not divisible by 4, so pvrkit does not use one.

use super::check_finite;
use crate::{Error, Result};

/// The IQM: the 25% trimmed mean, as `scipy.stats.trim_mean(x, 0.25)`.
pub fn iqm(x: &[f64]) -> Result<f64> {
    trimmed_mean(x, 0.25)
}

/// `scipy.stats.trim_mean(x, proportion)`: sort, drop `int(proportion * n)`
/// values from each end, average what is left.
pub fn trimmed_mean(x: &[f64], proportion: f64) -> Result<f64> {
    const TEST: &str = "trimmed mean";
    if x.is_empty() {
        return Err(Error::TooFewValues {
            test: TEST,
            n: 0,
            min: 1,
        });
    }
    if !(0.0..0.5).contains(&proportion) {
        return Err(Error::InvalidArgument(format!(
            "{TEST}: the proportion to cut from each end must be in [0, 0.5), got {proportion}"
        )));
    }
    check_finite(TEST, "x", x)?;
    let mut sorted = x.to_vec();
    Ok(trimmed_mean_in_place(&mut sorted, proportion))
}

/// The trimmed mean of finite values, sorting `values` in place (the
/// bootstrap reuses one buffer).
pub(crate) fn trimmed_mean_in_place(values: &mut [f64], proportion: f64) -> f64 {
    let n = values.len();
    // Python's int() truncates the same product the same way.
    let cut = (proportion * n as f64) as usize;
    values.sort_unstable_by(f64::total_cmp);
    let kept = &values[cut..n - cut];
    kept.iter().sum::<f64>() / kept.len() as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trims_whole_values_like_scipy() {
        // n = 4: int(1.0) = 1 from each end.
        assert_eq!(iqm(&[4.0, 1.0, 3.0, 2.0]).unwrap(), 2.5);
        // n = 5: int(1.25) = 1 from each end, mean of the middle three.
        assert_eq!(iqm(&[10.0, 1.0, 2.0, 3.0, 4.0]).unwrap(), 3.0);
        // n = 3: int(0.75) = 0, the plain mean.
        assert_eq!(iqm(&[1.0, 2.0, 6.0]).unwrap(), 3.0);
        // n = 8: two from each end.
        assert_eq!(iqm(&[0.0, 0.0, 1.0, 2.0, 3.0, 4.0, 9.0, 9.0]).unwrap(), 2.5);
        assert_eq!(iqm(&[7.0]).unwrap(), 7.0);
    }

    #[test]
    fn rejects_empty_and_non_finite() {
        assert!(matches!(iqm(&[]), Err(Error::TooFewValues { n: 0, .. })));
        let err = iqm(&[1.0, f64::NAN]).unwrap_err();
        assert!(
            matches!(err, Error::NonFiniteValue { index: 1, .. }),
            "{err}"
        );
        assert!(trimmed_mean(&[1.0], 0.5).is_err());
    }
}
