//! Percentile bootstrap confidence intervals for the IQM.
//!
//! Resampling scheme, fixed so a seed always gives the same interval:
//!
//! - one `rand_chacha::ChaCha8Rng`, `seed_from_u64(seed)`;
//! - each replicate draws, stratum by stratum in ascending stratum id, as
//!   many indices as the stratum has members, each uniform over the members
//!   (`random_range(0..m)` on u64), with replacement. Without strata the whole
//!   sample is one stratum. Stratifying by task is rliable's stratified
//!   bootstrap: every replicate keeps each task's share of the runs;
//! - paired samples are resampled by pair (the same indices for both sides),
//!   so the interval of IQM(a) − IQM(b) keeps the pairing;
//! - the interval is the α/2 and 1 − α/2 quantiles (α = 1 − confidence) of the
//!   replicate statistics, interpolated linearly between order statistics as
//!   `numpy.percentile` does by default.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::{check_finite, check_paired, iqm::trimmed_mean_in_place};
use crate::{Error, Result};

const TEST: &str = "IQM bootstrap";

#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct BootstrapConfig {
    /// Number of bootstrap replicates.
    pub resamples: usize,
    /// Coverage of the interval, e.g. 0.95.
    pub confidence: f64,
    /// Seed of the ChaCha8 generator.
    pub seed: u64,
}

impl Default for BootstrapConfig {
    fn default() -> Self {
        BootstrapConfig {
            resamples: 10_000,
            confidence: 0.95,
            seed: 0,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Interval {
    pub low: f64,
    pub high: f64,
}

/// Intervals from one set of paired replicates.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct PairedIqmIntervals {
    pub iqm_a: Interval,
    pub iqm_b: Interval,
    /// Of IQM(a) − IQM(b).
    pub iqm_difference: Interval,
}

/// Percentile interval of IQM(x). `strata`, if given, holds one stratum id per value.
pub fn iqm_interval(
    x: &[f64],
    strata: Option<&[usize]>,
    config: &BootstrapConfig,
) -> Result<Interval> {
    check_finite(TEST, "x", x)?;
    let groups = stratum_members(x.len(), strata, config)?;
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let mut replicates = iqm_replicates(x, config.resamples, |indices| {
        draw(&groups, &mut rng, indices)
    });
    Ok(percentile_interval(&mut replicates, config.confidence))
}

/// Scores of one condition laid out as rliable's runs × tasks matrix, here
/// one slice of runs per task (tasks may have different numbers of runs).
///
/// Flattened task by task: task t's runs come after those of tasks 0..t, and
/// the stratum of each value is its task's position. Draws given to
/// [`iqm_interval_from_draws`] index this order.
pub fn flatten_tasks(tasks: &[&[f64]]) -> (Vec<f64>, Vec<usize>) {
    let mut values = Vec::new();
    let mut strata = Vec::new();
    for (t, runs) in tasks.iter().enumerate() {
        values.extend_from_slice(runs);
        strata.extend(std::iter::repeat_n(t, runs.len()));
    }
    (values, strata)
}

/// rliable's `get_interval_estimates(..., method="percentile")` with its
/// `StratifiedBootstrap`: every replicate resamples each task's runs with
/// replacement, independently of the other tasks, and takes the IQM of all
/// resampled scores together; the interval is the percentile interval of
/// those IQMs. Seeded like [`iqm_interval`] (which it is, on [`flatten_tasks`]).
pub fn stratified_iqm_interval(tasks: &[&[f64]], config: &BootstrapConfig) -> Result<Interval> {
    if let Some(t) = tasks.iter().position(|runs| runs.is_empty()) {
        return Err(Error::InvalidArgument(format!(
            "{TEST}: task {t} of the stratified bootstrap has no runs"
        )));
    }
    let (values, strata) = flatten_tasks(tasks);
    iqm_interval(&values, Some(&strata), config)
}

/// The percentile interval of IQM(x) over given resamples: each draw lists
/// the indices into `x` of one replicate. The statistic half of
/// [`iqm_interval`], so other resampling schemes (or another language's draws,
/// as in the SciPy fixtures) can be checked against the same code.
pub fn iqm_interval_from_draws(
    x: &[f64],
    draws: &[Vec<usize>],
    confidence: f64,
) -> Result<Interval> {
    check_finite(TEST, "x", x)?;
    let config = BootstrapConfig {
        resamples: draws.len(),
        confidence,
        seed: 0,
    };
    stratum_members(x.len(), None, &config)?;
    for (r, draw) in draws.iter().enumerate() {
        if draw.is_empty() {
            return Err(Error::InvalidArgument(format!("{TEST}: draw {r} is empty")));
        }
        if let Some(&i) = draw.iter().find(|&&i| i >= x.len()) {
            return Err(Error::InvalidArgument(format!(
                "{TEST}: draw {r} holds index {i}, past the {} values",
                x.len()
            )));
        }
    }
    let mut next = draws.iter();
    let mut replicates = iqm_replicates(x, draws.len(), |indices| {
        indices.clear();
        // `resamples` is draws.len(), so there is always a next draw.
        indices.extend_from_slice(next.next().map_or(&[][..], |d| &d[..]));
    });
    Ok(percentile_interval(&mut replicates, confidence))
}

/// The IQM of each of `resamples` replicates, `fill` giving each one's indices.
fn iqm_replicates(x: &[f64], resamples: usize, mut fill: impl FnMut(&mut Vec<usize>)) -> Vec<f64> {
    let mut indices = Vec::with_capacity(x.len());
    let mut buffer = Vec::with_capacity(x.len());
    let mut replicates = Vec::with_capacity(resamples);
    for _ in 0..resamples {
        fill(&mut indices);
        buffer.clear();
        buffer.extend(indices.iter().map(|&i| x[i]));
        replicates.push(trimmed_mean_in_place(&mut buffer, 0.25));
    }
    replicates
}

/// Percentile intervals of IQM(a), IQM(b) and IQM(a) − IQM(b), resampling pairs.
pub fn paired_iqm_intervals(
    a: &[f64],
    b: &[f64],
    strata: Option<&[usize]>,
    config: &BootstrapConfig,
) -> Result<PairedIqmIntervals> {
    check_paired(TEST, a, b, 1)?;
    let groups = stratum_members(a.len(), strata, config)?;
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let mut indices = Vec::with_capacity(a.len());
    let mut buffer = Vec::with_capacity(a.len());
    let mut iqm_a = Vec::with_capacity(config.resamples);
    let mut iqm_b = Vec::with_capacity(config.resamples);
    let mut difference = Vec::with_capacity(config.resamples);
    for _ in 0..config.resamples {
        draw(&groups, &mut rng, &mut indices);
        buffer.clear();
        buffer.extend(indices.iter().map(|&i| a[i]));
        let resampled_a = trimmed_mean_in_place(&mut buffer, 0.25);
        buffer.clear();
        buffer.extend(indices.iter().map(|&i| b[i]));
        let resampled_b = trimmed_mean_in_place(&mut buffer, 0.25);
        iqm_a.push(resampled_a);
        iqm_b.push(resampled_b);
        difference.push(resampled_a - resampled_b);
    }
    Ok(PairedIqmIntervals {
        iqm_a: percentile_interval(&mut iqm_a, config.confidence),
        iqm_b: percentile_interval(&mut iqm_b, config.confidence),
        iqm_difference: percentile_interval(&mut difference, config.confidence),
    })
}

/// Validates the configuration and groups value indices by stratum id, in
/// ascending id order.
fn stratum_members(
    n: usize,
    strata: Option<&[usize]>,
    config: &BootstrapConfig,
) -> Result<Vec<Vec<usize>>> {
    if n == 0 {
        return Err(Error::TooFewValues {
            test: TEST,
            n,
            min: 1,
        });
    }
    if config.resamples == 0 {
        return Err(Error::InvalidArgument(format!(
            "{TEST}: the number of resamples must be at least 1"
        )));
    }
    if !(config.confidence > 0.0 && config.confidence < 1.0) {
        return Err(Error::InvalidArgument(format!(
            "{TEST}: the confidence level must be strictly between 0 and 1, got {}",
            config.confidence
        )));
    }
    let Some(strata) = strata else {
        return Ok(vec![(0..n).collect()]);
    };
    if strata.len() != n {
        return Err(Error::LengthMismatch {
            test: TEST,
            x_len: n,
            y_len: strata.len(),
        });
    }
    let mut groups = std::collections::BTreeMap::<usize, Vec<usize>>::new();
    for (i, &s) in strata.iter().enumerate() {
        groups.entry(s).or_default().push(i);
    }
    Ok(groups.into_values().collect())
}

/// One replicate's indices: per stratum, as many uniform draws from its members.
fn draw(groups: &[Vec<usize>], rng: &mut ChaCha8Rng, indices: &mut Vec<usize>) {
    indices.clear();
    for members in groups {
        let m = members.len() as u64;
        for _ in 0..m {
            indices.push(members[rng.random_range(0..m) as usize]);
        }
    }
}

/// The central `confidence` interval of `values` (sorted in place).
fn percentile_interval(values: &mut [f64], confidence: f64) -> Interval {
    values.sort_unstable_by(f64::total_cmp);
    let alpha = 1.0 - confidence;
    Interval {
        low: quantile_sorted(values, alpha / 2.0),
        high: quantile_sorted(values, 1.0 - alpha / 2.0),
    }
}

/// `numpy.percentile(values, 100 q)` with the default linear method.
fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    let position = q * (sorted.len() - 1) as f64;
    let below = position.floor() as usize;
    let above = (below + 1).min(sorted.len() - 1);
    let fraction = position - below as f64;
    sorted[below] + fraction * (sorted[above] - sorted[below])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> (Vec<f64>, Vec<f64>) {
        let a: Vec<f64> = (0..20)
            .map(|i| 0.5 + 0.02 * ((i * 7) % 20) as f64)
            .collect();
        let b: Vec<f64> = a
            .iter()
            .enumerate()
            .map(|(i, v)| v - 0.1 + 0.01 * (i % 3) as f64)
            .collect();
        (a, b)
    }

    #[test]
    fn same_seed_same_interval_other_seed_other_interval() {
        let (a, b) = sample();
        let config = BootstrapConfig {
            resamples: 2_000,
            ..Default::default()
        };
        let first = paired_iqm_intervals(&a, &b, None, &config).unwrap();
        let again = paired_iqm_intervals(&a, &b, None, &config).unwrap();
        assert_eq!(first, again);
        let other = BootstrapConfig { seed: 1, ..config };
        assert_ne!(first, paired_iqm_intervals(&a, &b, None, &other).unwrap());
    }

    #[test]
    fn interval_brackets_the_estimate() {
        let (a, b) = sample();
        let config = BootstrapConfig {
            resamples: 2_000,
            ..Default::default()
        };
        let ci = paired_iqm_intervals(&a, &b, None, &config).unwrap();
        let estimate = crate::stats::iqm(&a).unwrap() - crate::stats::iqm(&b).unwrap();
        assert!(
            ci.iqm_difference.low < estimate && estimate < ci.iqm_difference.high,
            "{ci:?}"
        );
        // The differences are all in [0.08, 0.1], so the IQM difference is too.
        assert!(ci.iqm_difference.low >= 0.08 - 1e-12 && ci.iqm_difference.high <= 0.1 + 1e-12);
        let single = iqm_interval(&a, None, &config).unwrap();
        assert_eq!(single, ci.iqm_a, "same seed, same draws");
    }

    #[test]
    fn one_value_gives_a_point_interval() {
        let ci = iqm_interval(&[0.3], None, &BootstrapConfig::default()).unwrap();
        assert_eq!(
            ci,
            Interval {
                low: 0.3,
                high: 0.3
            }
        );
    }

    #[test]
    fn strata_keep_their_members() {
        // Two strata far apart: every replicate keeps half of each, so the IQM
        // of a replicate never leaves the span of the middle values.
        let x = [0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0];
        let strata = [0, 0, 0, 0, 1, 1, 1, 1];
        let config = BootstrapConfig {
            resamples: 500,
            ..Default::default()
        };
        let ci = iqm_interval(&x, Some(&strata), &config).unwrap();
        assert_eq!(
            ci,
            Interval {
                low: 0.5,
                high: 0.5
            }
        );
        let unstratified = iqm_interval(&x, None, &config).unwrap();
        assert!(unstratified.low < 0.5 && unstratified.high > 0.5);
    }

    #[test]
    fn stratified_is_the_strata_bootstrap_on_flattened_tasks() {
        let tasks: [&[f64]; 3] = [&[0.1, 0.2, 0.4], &[0.9, 0.8], &[0.5, 0.55, 0.6, 0.7]];
        let config = BootstrapConfig {
            resamples: 1_000,
            ..Default::default()
        };
        let ci = stratified_iqm_interval(&tasks, &config).unwrap();
        let (values, strata) = flatten_tasks(&tasks);
        assert_eq!(strata, [0, 0, 0, 1, 1, 2, 2, 2, 2]);
        assert_eq!(ci, iqm_interval(&values, Some(&strata), &config).unwrap());
        assert!(stratified_iqm_interval(&[&[0.1], &[]], &config).is_err());
    }

    #[test]
    fn draws_are_checked_and_identity_draws_give_the_iqm() {
        let x = [0.1, 0.4, 0.2, 0.9];
        let identity = vec![vec![0, 1, 2, 3]; 3];
        let ci = iqm_interval_from_draws(&x, &identity, 0.95).unwrap();
        let estimate = crate::stats::iqm(&x).unwrap();
        assert_eq!((ci.low, ci.high), (estimate, estimate));
        assert!(iqm_interval_from_draws(&x, &[vec![4]], 0.95).is_err());
        assert!(iqm_interval_from_draws(&x, &[vec![]], 0.95).is_err());
        assert!(iqm_interval_from_draws(&x, &[], 0.95).is_err());
    }

    #[test]
    fn quantiles_interpolate_like_numpy() {
        let sorted = [1.0, 2.0, 3.0, 4.0];
        assert!((quantile_sorted(&sorted, 0.025) - 1.075).abs() < 1e-15);
        assert_eq!(quantile_sorted(&sorted, 0.5), 2.5);
        assert_eq!(quantile_sorted(&sorted, 1.0), 4.0);
    }

    #[test]
    fn rejects_bad_configuration() {
        let bad = BootstrapConfig {
            confidence: 1.0,
            ..Default::default()
        };
        assert!(iqm_interval(&[1.0, 2.0], None, &bad).is_err());
        let bad = BootstrapConfig {
            resamples: 0,
            ..Default::default()
        };
        assert!(iqm_interval(&[1.0, 2.0], None, &bad).is_err());
        assert!(iqm_interval(&[1.0, 2.0], Some(&[0]), &BootstrapConfig::default()).is_err());
    }
}
