//! Per-condition summaries of a results table, for `pvrkit stats --wilson`
//! and `--stratify-by`: Wilson intervals for success over episodes, with the
//! episodes a given half-width needs, and rliable's stratified-bootstrap IQM
//! interval over tasks.

use serde::Serialize;

use super::bootstrap::{stratified_iqm_interval, BootstrapConfig, Interval};
use super::iqm::iqm;
use super::table::ResultGroup;
use super::wilson::{episodes_for_half_width, wilson_interval, WilsonInterval};
use crate::{Error, Result};

/// One group's success over all its episodes.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct WilsonSummary {
    pub label: Vec<String>,
    /// Results (rows) pooled.
    pub runs: usize,
    #[serde(flatten)]
    pub wilson: WilsonInterval,
    /// Episodes one policy's evaluation needs for a Wilson interval of the
    /// requested half-width at this group's observed rate.
    pub episodes_needed: u64,
}

/// Pools a group's episodes: k = Σ successes, n = Σ episodes.
pub fn wilson_summary(
    group: &ResultGroup,
    confidence: f64,
    half_width: f64,
) -> Result<WilsonSummary> {
    if group.episodes.is_empty() {
        return Err(Error::InvalidArgument(format!(
            "Wilson interval: group {} has no episode counts",
            group.label.join(" / ")
        )));
    }
    let k = group.successes.iter().sum();
    let n = group.episodes.iter().sum();
    let wilson = wilson_interval(k, n, confidence)?;
    Ok(WilsonSummary {
        label: group.label.clone(),
        runs: group.values.len(),
        episodes_needed: episodes_for_half_width(wilson.rate, half_width, confidence)?,
        wilson,
    })
}

/// One group's IQM over its strata and the stratified-bootstrap interval.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StratifiedSummary {
    pub label: Vec<String>,
    pub runs: usize,
    /// The strata (tasks), in order of first appearance.
    pub strata: Vec<String>,
    pub iqm: f64,
    pub interval: Interval,
}

/// The IQM of all of a group's values and rliable's stratified-bootstrap
/// interval, each stratum's values resampled within it.
pub fn stratified_summary(
    group: &ResultGroup,
    config: &BootstrapConfig,
) -> Result<StratifiedSummary> {
    if group.strata.len() != group.values.len() {
        return Err(Error::InvalidArgument(format!(
            "stratified bootstrap: group {} has {} values but {} stratum labels",
            group.label.join(" / "),
            group.values.len(),
            group.strata.len()
        )));
    }
    let mut strata: Vec<String> = Vec::new();
    let mut by_stratum: Vec<Vec<f64>> = Vec::new();
    for (value, stratum) in group.values.iter().zip(&group.strata) {
        let i = match strata.iter().position(|s| s == stratum) {
            Some(i) => i,
            None => {
                strata.push(stratum.clone());
                by_stratum.push(Vec::new());
                strata.len() - 1
            }
        };
        by_stratum[i].push(*value);
    }
    let slices: Vec<&[f64]> = by_stratum.iter().map(Vec::as_slice).collect();
    Ok(StratifiedSummary {
        label: group.label.clone(),
        runs: group.values.len(),
        strata,
        iqm: iqm(&group.values)?,
        interval: stratified_iqm_interval(&slices, config)?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn group(values: &[f64], strata: &[&str], successes: &[u64], episodes: &[u64]) -> ResultGroup {
        ResultGroup {
            label: vec!["te".into()],
            values: values.to_vec(),
            strata: strata.iter().map(|s| s.to_string()).collect(),
            successes: successes.to_vec(),
            episodes: episodes.to_vec(),
        }
    }

    #[test]
    fn wilson_pools_episodes() {
        let g = group(&[0.5, 0.25], &[], &[10, 5], &[20, 20]);
        let summary = wilson_summary(&g, 0.95, 0.05).unwrap();
        assert_eq!(summary.wilson, wilson_interval(15, 40, 0.95).unwrap());
        assert_eq!(
            summary.episodes_needed,
            episodes_for_half_width(0.375, 0.05, 0.95).unwrap()
        );
        assert!(wilson_summary(&group(&[0.5], &[], &[], &[]), 0.95, 0.05).is_err());
    }

    #[test]
    fn stratified_groups_by_first_appearance() {
        let g = group(&[0.1, 0.9, 0.2, 0.8], &["a", "b", "a", "b"], &[], &[]);
        let config = BootstrapConfig {
            resamples: 200,
            ..Default::default()
        };
        let summary = stratified_summary(&g, &config).unwrap();
        assert_eq!(summary.strata, ["a", "b"]);
        let expected = stratified_iqm_interval(&[&[0.1, 0.2], &[0.9, 0.8]], &config).unwrap();
        assert_eq!(summary.interval, expected);
        assert!(stratified_summary(&group(&[0.1], &[], &[], &[]), &config).is_err());
    }
}
