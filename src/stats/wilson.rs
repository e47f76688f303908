//! Wilson score intervals for a success rate over episodes, and how many
//! episodes an interval of a given half-width needs.
//!
//! For k successes in n episodes, p̂ = k/n and z = Φ⁻¹(1 − α/2):
//!
//! ```text
//! centre    = (p̂ + z²/2n) / (1 + z²/n)
//! halfwidth = z / (1 + z²/n) · √(p̂(1 − p̂)/n + z²/4n²)
//! ```
//!
//! as `statsmodels.stats.proportion.proportion_confint(method="wilson")` and
//! `scipy.stats.binomtest(k, n).proportion_ci(method="wilson")`. Unlike the
//! normal (Wald) interval it keeps inside [0, 1] and does not collapse to a
//! point at 0 or n successes, which matters for success rates near 0 or 1.

use serde::Serialize;

use super::bootstrap::Interval;
use super::distributions::normal_quantile;
use crate::{Error, Result};

const TEST: &str = "Wilson interval";

/// A success rate over episodes and its Wilson interval.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct WilsonInterval {
    pub successes: u64,
    pub episodes: u64,
    /// k / n.
    pub rate: f64,
    pub interval: Interval,
}

/// The Wilson score interval for `successes` of `episodes` at `confidence` (e.g. 0.95).
pub fn wilson_interval(successes: u64, episodes: u64, confidence: f64) -> Result<WilsonInterval> {
    if episodes == 0 {
        return Err(Error::TooFewValues {
            test: TEST,
            n: 0,
            min: 1,
        });
    }
    if successes > episodes {
        return Err(Error::InvalidArgument(format!(
            "{TEST}: {successes} successes in {episodes} episodes"
        )));
    }
    let z = z_for(confidence)?;
    let n = episodes as f64;
    let rate = successes as f64 / n;
    let (centre, half) = centre_and_half_width(rate, n, z);
    Ok(WilsonInterval {
        successes,
        episodes,
        rate,
        // Mathematically the interval is inside [0, 1] and touches 0 at k = 0
        // and 1 at k = n; say so exactly instead of up to rounding.
        interval: Interval {
            low: if successes == 0 {
                0.0
            } else {
                (centre - half).max(0.0)
            },
            high: if successes == episodes {
                1.0
            } else {
                (centre + half).min(1.0)
            },
        },
    })
}

/// The smallest number of episodes n whose Wilson interval at the observed
/// rate `p` has half-width ≤ `half_width` (e.g. 0.05 for ±5 points) at
/// `confidence`.
///
/// `p` is treated as the rate that n episodes would show (k = p·n need not be
/// a whole number), so this is a planning figure. The half-width falls
/// strictly as n grows for every p in [0, 1], so the answer is found by
/// bisection. At p = 0 or 1 there is no special case: the Wilson interval
/// is then [0, z²/(n+z²)] (or its mirror), of half-width z²/(2(n+z²)), which
/// still shrinks with n (35 episodes for ±5 points at 95%); this is the
/// number of failure-free (or success-free) episodes needed to bound the rate
/// within 10 points.
pub fn episodes_for_half_width(p: f64, half_width: f64, confidence: f64) -> Result<u64> {
    if !(0.0..=1.0).contains(&p) {
        return Err(Error::InvalidArgument(format!(
            "{TEST}: the observed rate must be in [0, 1], got {p}"
        )));
    }
    if !(half_width > 0.0 && half_width.is_finite()) {
        return Err(Error::InvalidArgument(format!(
            "{TEST}: the half-width must be positive, got {half_width}"
        )));
    }
    let z = z_for(confidence)?;
    let fits = |n: u64| centre_and_half_width(p, n as f64, z).1 <= half_width;
    // Beyond 2^53 episodes n is no longer exact as f64; no plan needs that.
    const MAX: u64 = 1 << 53;
    if !fits(MAX) {
        return Err(Error::InvalidArgument(format!(
            "{TEST}: a half-width of {half_width} needs more than 2^53 episodes"
        )));
    }
    if fits(1) {
        return Ok(1);
    }
    let (mut low, mut high) = (1u64, MAX); // invariant: !fits(low), fits(high)
    while high - low > 1 {
        let mid = low + (high - low) / 2;
        if fits(mid) {
            high = mid;
        } else {
            low = mid;
        }
    }
    Ok(high)
}

fn z_for(confidence: f64) -> Result<f64> {
    if !(confidence > 0.0 && confidence < 1.0) {
        return Err(Error::InvalidArgument(format!(
            "{TEST}: the confidence level must be strictly between 0 and 1, got {confidence}"
        )));
    }
    normal_quantile(0.5 + 0.5 * confidence)
}

/// Centre and half-width of the Wilson interval at rate `p` over `n` episodes.
fn centre_and_half_width(p: f64, n: f64, z: f64) -> (f64, f64) {
    let z2 = z * z;
    let denominator = 1.0 + z2 / n;
    let centre = (p + z2 / (2.0 * n)) / denominator;
    let half = z / denominator * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    (centre, half)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn known_interval() {
        // statsmodels proportion_confint(7, 20, method="wilson")
        let w = wilson_interval(7, 20, 0.95).unwrap();
        assert!(
            (w.interval.low - 0.18119182410108203).abs() < 1e-12,
            "{w:?}"
        );
        assert!(
            (w.interval.high - 0.5671457233147638).abs() < 1e-12,
            "{w:?}"
        );
        assert_eq!(w.rate, 0.35);
    }

    #[test]
    fn all_or_nothing_keeps_a_width() {
        let none = wilson_interval(0, 50, 0.95).unwrap();
        assert_eq!(none.interval.low, 0.0);
        assert!(none.interval.high > 0.05);
        let all = wilson_interval(50, 50, 0.95).unwrap();
        assert_eq!(all.interval.high, 1.0);
        assert!((all.interval.low - (1.0 - none.interval.high)).abs() < 1e-12);
    }

    #[test]
    fn episodes_needed_is_the_smallest_that_fits() {
        let z = normal_quantile(0.975).unwrap();
        for p in [0.0, 0.03, 0.2, 0.5, 0.77, 1.0] {
            let n = episodes_for_half_width(p, 0.05, 0.95).unwrap();
            assert!(centre_and_half_width(p, n as f64, z).1 <= 0.05, "p={p}");
            assert!(
                centre_and_half_width(p, (n - 1) as f64, z).1 > 0.05,
                "p={p}"
            );
        }
        // z²/(2(n+z²)) ≤ 0.05 ⇔ n ≥ 10z² − z² = 34.57…
        assert_eq!(episodes_for_half_width(0.0, 0.05, 0.95).unwrap(), 35);
        assert_eq!(episodes_for_half_width(1.0, 0.05, 0.95).unwrap(), 35);
        assert_eq!(episodes_for_half_width(0.5, 0.6, 0.95).unwrap(), 1);
    }

    #[test]
    fn rejects_bad_input() {
        assert!(wilson_interval(3, 0, 0.95).is_err());
        assert!(wilson_interval(3, 2, 0.95).is_err());
        assert!(wilson_interval(1, 2, 1.0).is_err());
        assert!(episodes_for_half_width(1.5, 0.05, 0.95).is_err());
        assert!(episodes_for_half_width(0.5, 0.0, 0.95).is_err());
        assert!(episodes_for_half_width(0.5, 0.05, 0.0).is_err());
    }
}
