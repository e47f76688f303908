//! pvrkit against SciPy on the fixtures of `scripts/fixtures/make_stats_fixtures.py`.
//!
//! Each number must agree to 1e-6, absolute and relative: |ours − scipy| ≤
//! 1e-6 · min(1, |scipy|), so tiny p-values are held to six significant digits.

use serde_json::Value;

use super::*;

fn load(name: &str) -> Value {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/stats")
        .join(name);
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| {
        panic!(
            "{}: {e} (run scripts/fixtures/make_stats_fixtures.py)",
            path.display()
        )
    });
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn numbers(value: &Value) -> Vec<f64> {
    value
        .as_array()
        .expect("an array of numbers")
        .iter()
        .map(|v| v.as_f64().expect("a number"))
        .collect()
}

fn number(value: &Value, field: &str) -> f64 {
    value[field]
        .as_f64()
        .unwrap_or_else(|| panic!("{field} is not a number in {value}"))
}

fn assert_close(actual: f64, expected: f64, what: &str) {
    let tolerance = 1e-6 * expected.abs().min(1.0);
    assert!(
        (actual - expected).abs() <= tolerance,
        "{what}: pvrkit {actual:e}, scipy {expected:e} (difference {:e})",
        (actual - expected).abs()
    );
}

fn cases(file: &Value) -> &Vec<Value> {
    file["cases"].as_array().expect("cases")
}

#[test]
fn trim_mean_matches_scipy() {
    let file = load("trim_mean.json");
    assert_eq!(file["proportiontocut"].as_f64(), Some(0.25));
    for case in cases(&file) {
        let name = case["name"].as_str().unwrap_or("?");
        let x = numbers(&case["x"]);
        assert_close(iqm(&x).unwrap(), number(case, "trim_mean"), name);
    }
}

#[test]
fn wilcoxon_matches_scipy() {
    let file = load("paired.json");
    let mut methods_seen = Vec::new();
    for case in cases(&file) {
        let name = case["name"].as_str().unwrap_or("?");
        let (x, y) = (numbers(&case["x"]), numbers(&case["y"]));
        let expected = &case["wilcoxon"];
        if expected.is_null() {
            assert!(
                wilcoxon(&x, &y).is_err(),
                "{name}: scipy has no answer, pvrkit must err"
            );
            continue;
        }
        let result = wilcoxon(&x, &y).unwrap_or_else(|e| panic!("{name}: {e}"));
        let method = match expected["method"].as_str() {
            Some("exact") => WilcoxonMethod::Exact,
            Some("permutation") => WilcoxonMethod::ExactWithTies,
            Some("asymptotic") => WilcoxonMethod::Normal,
            other => panic!("{name}: unknown method {other:?}"),
        };
        assert_eq!(result.method, method, "{name}: method");
        methods_seen.push(method);
        assert_eq!(
            result.n_zero as f64,
            number(expected, "n_zero"),
            "{name}: zeros"
        );
        assert_close(
            result.statistic,
            number(expected, "statistic"),
            &format!("{name}: W"),
        );
        assert_close(
            result.pvalue,
            number(expected, "pvalue"),
            &format!("{name}: p"),
        );
        match result.zstatistic {
            Some(z) => assert_close(z, number(expected, "zstatistic"), &format!("{name}: z")),
            None => assert!(expected["zstatistic"].is_null(), "{name}: z missing"),
        }
    }
    for method in [
        WilcoxonMethod::Exact,
        WilcoxonMethod::ExactWithTies,
        WilcoxonMethod::Normal,
    ] {
        assert!(
            methods_seen.contains(&method),
            "no fixture exercises {method:?}"
        );
    }
}

#[test]
fn ttest_rel_matches_scipy() {
    let file = load("paired.json");
    for case in cases(&file) {
        let name = case["name"].as_str().unwrap_or("?");
        let (x, y) = (numbers(&case["x"]), numbers(&case["y"]));
        let expected = &case["ttest_rel"];
        if expected.is_null() {
            assert!(
                ttest_rel(&x, &y).is_err(),
                "{name}: scipy has no finite answer"
            );
            continue;
        }
        let result = ttest_rel(&x, &y).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_close(
            result.statistic,
            number(expected, "statistic"),
            &format!("{name}: t"),
        );
        assert_close(
            result.pvalue,
            number(expected, "pvalue"),
            &format!("{name}: p"),
        );
        assert_eq!(result.df, number(expected, "df"), "{name}: df");
    }
}

#[test]
fn correlations_match_scipy() {
    for file_name in ["paired.json", "correlation.json"] {
        let file = load(file_name);
        for case in cases(&file) {
            let name = case["name"].as_str().unwrap_or("?");
            let (x, y) = (numbers(&case["x"]), numbers(&case["y"]));
            type Correlation = fn(&[f64], &[f64]) -> crate::Result<CorrelationResult>;
            let tests: [(&str, Correlation); 2] = [("pearsonr", pearson), ("spearmanr", spearman)];
            for (field, test) in tests {
                let expected = &case[field];
                if expected.is_null() {
                    assert!(test(&x, &y).is_err(), "{name} {field}: pvrkit must err");
                    continue;
                }
                let result = test(&x, &y).unwrap_or_else(|e| panic!("{name} {field}: {e}"));
                assert_close(
                    result.statistic,
                    number(expected, "statistic"),
                    &format!("{name} {field}: r"),
                );
                assert_close(
                    result.pvalue,
                    number(expected, "pvalue"),
                    &format!("{name} {field}: p"),
                );
            }
        }
    }
}

#[test]
fn trim_mean_of_paired_samples_matches_scipy() {
    let file = load("paired.json");
    for case in cases(&file) {
        let name = case["name"].as_str().unwrap_or("?");
        assert_close(
            iqm(&numbers(&case["x"])).unwrap(),
            number(case, "trim_mean_x"),
            name,
        );
        assert_close(
            iqm(&numbers(&case["y"])).unwrap(),
            number(case, "trim_mean_y"),
            name,
        );
    }
}

#[test]
fn wilson_matches_scipy_and_statsmodels() {
    let file = load("wilson.json");
    let intervals = file["intervals"].as_array().expect("intervals");
    assert!(intervals.len() >= 10);
    for case in intervals {
        let k = case["k"].as_u64().expect("k");
        let n = case["n"].as_u64().expect("n");
        let confidence = number(case, "confidence");
        let what = format!("Wilson {k}/{n} at {confidence}");
        let ours = wilson_interval(k, n, confidence).unwrap_or_else(|e| panic!("{what}: {e}"));
        assert_close(ours.interval.low, number(case, "low"), &what);
        assert_close(ours.interval.high, number(case, "high"), &what);
        if let Some(statsmodels) = case["statsmodels"].as_array() {
            assert_close(ours.interval.low, statsmodels[0].as_f64().unwrap(), &what);
            assert_close(ours.interval.high, statsmodels[1].as_f64().unwrap(), &what);
        }
    }
    for case in file["episodes_for_half_width"]
        .as_array()
        .expect("episodes")
    {
        let (p, w, c) = (
            number(case, "p"),
            number(case, "half_width"),
            number(case, "confidence"),
        );
        assert_eq!(
            episodes_for_half_width(p, w, c).unwrap(),
            case["episodes"].as_u64().expect("episodes"),
            "episodes for ±{w} at p={p}, confidence {c}"
        );
    }
    for case in file["normal_quantile"].as_array().expect("quantiles") {
        let p = number(case, "p");
        let ours = distributions::normal_quantile(p).unwrap();
        // Relative: the quantile is far from 0 in the tails.
        let expected = number(case, "ppf");
        assert!(
            (ours - expected).abs() <= 1e-12 * expected.abs().max(1e-3),
            "norm.ppf({p}): pvrkit {ours:e}, scipy {expected:e}"
        );
    }
}

#[test]
fn stratified_bootstrap_matches_numpy() {
    let file = load("stratified_bootstrap.json");
    for case in cases(&file) {
        let name = case["name"].as_str().unwrap_or("?");
        let tasks: Vec<Vec<f64>> = case["tasks"]
            .as_array()
            .expect("tasks")
            .iter()
            .map(numbers)
            .collect();
        let slices: Vec<&[f64]> = tasks.iter().map(Vec::as_slice).collect();
        let confidence = number(case, "confidence");
        let (values, strata) = bootstrap::flatten_tasks(&slices);
        assert_close(iqm(&values).unwrap(), number(case, "iqm"), name);

        // The statistic on numpy's own resamples: exactly numpy's interval.
        let draws: Vec<Vec<usize>> = case["draws"]
            .as_array()
            .expect("draws")
            .iter()
            .map(|line| {
                let line = line.as_str().expect("a line of indices");
                line.split(' ')
                    .map(|i| i.parse().expect("an index"))
                    .collect()
            })
            .collect();
        for draw in &draws {
            // numpy drew task by task, within each task's runs.
            for (&i, &stratum) in draw.iter().zip(&strata) {
                assert_eq!(strata[i], stratum, "{name}: draw leaves its task");
            }
        }
        let expected = numbers(&case["interval_of_draws"]);
        let ours = iqm_interval_from_draws(&values, &draws, confidence).unwrap();
        assert_close(ours.low, expected[0], &format!("{name} low"));
        assert_close(ours.high, expected[1], &format!("{name} high"));
        for (draw, replicate) in draws.iter().zip(numbers(&case["replicate_iqms"])) {
            let resampled: Vec<f64> = draw.iter().map(|&i| values[i]).collect();
            assert_close(iqm(&resampled).unwrap(), replicate, name);
        }

        // pvrkit's own seeded draws: Monte Carlo agreement with numpy's 20 000.
        let config = BootstrapConfig {
            resamples: 10_000,
            confidence,
            seed: 0,
        };
        let seeded = stratified_iqm_interval(&slices, &config).unwrap();
        let numpy = numbers(&case["numpy_interval"]);
        assert!(
            (seeded.low - numpy[0]).abs() <= 0.015 && (seeded.high - numpy[1]).abs() <= 0.015,
            "{name}: pvrkit {seeded:?}, numpy {numpy:?}"
        );
    }
}
