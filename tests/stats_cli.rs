//! `pvrkit stats` end to end: the real binary on the results fixtures of
//! `scripts/fixtures/make_stats_fixtures.py`, its numbers against SciPy's.

mod common;

use std::path::{Path, PathBuf};
use std::sync::Arc;

use assert_cmd::Command;
use predicates::prelude::*;
use serde_json::Value;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/stats")
        .join(name)
}

fn pvrkit() -> Command {
    Command::cargo_bin("pvrkit").expect("the pvrkit binary")
}

const LONG: [&str; 10] = [
    "--condition",
    "augment",
    "--value",
    "success",
    "--pair",
    "te,flare",
    "--key",
    "pvr,task,seed",
    "--by",
    "task",
];

/// Runs `pvrkit stats` with `args` plus `--json`, returns (stdout, JSON).
fn run_stats(input: &Path, args: &[&str]) -> (String, Value) {
    let dir = tempfile::tempdir().expect("temp dir");
    let json_path = dir.path().join("stats.json");
    let output = pvrkit()
        .arg("stats")
        .arg("--input")
        .arg(input)
        .args(args)
        .arg("--json")
        .arg(&json_path)
        .output()
        .expect("running pvrkit");
    assert!(
        output.status.success(),
        "pvrkit stats failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    let json = std::fs::read_to_string(&json_path).expect("the JSON report");
    (
        String::from_utf8(output.stdout).expect("UTF-8 output"),
        serde_json::from_str(&json).expect("valid JSON"),
    )
}

fn group<'a>(report: &'a Value, label: &str) -> &'a Value {
    report["groups"]
        .as_array()
        .expect("groups")
        .iter()
        .find(|g| g["label"] == label)
        .unwrap_or_else(|| panic!("no group {label} in {report}"))
}

fn assert_close(actual: &Value, expected: &Value, what: &str) {
    let (a, e) = (actual.as_f64(), expected.as_f64());
    let (Some(a), Some(e)) = (a, e) else {
        panic!("{what}: {actual} vs {expected}");
    };
    assert!(
        (a - e).abs() <= 1e-6 * e.abs().min(1.0),
        "{what}: pvrkit {a}, scipy {e}"
    );
}

#[test]
fn long_layout_matches_scipy_per_group_and_pooled() {
    let (stdout, report) = run_stats(&fixture("results_long.csv"), &LONG);
    let expected: Value = serde_json::from_str(
        &std::fs::read_to_string(fixture("results_long_expected.json")).expect("expected numbers"),
    )
    .expect("valid JSON");

    let expected_groups = expected["groups"].as_object().expect("groups");
    assert_eq!(
        report["groups"].as_array().map(Vec::len),
        Some(expected_groups.len())
    );
    for (label, want) in expected_groups {
        let got = group(&report, label);
        assert_eq!(got["n"], want["n"], "{label}: n");
        for field in ["mean_a", "mean_b", "mean_difference", "iqm_a", "iqm_b"] {
            assert_close(&got[field], &want[field], &format!("{label} {field}"));
        }
        for test in ["wilcoxon", "ttest_rel"] {
            if want[test].is_null() {
                let error = got[test]["error"].as_str().unwrap_or_default();
                assert!(
                    error.contains("all 8 paired differences are 0"),
                    "{label} {test}: {error}"
                );
                continue;
            }
            for field in ["statistic", "pvalue"] {
                assert_close(
                    &got[test][field],
                    &want[test][field],
                    &format!("{label} {test} {field}"),
                );
            }
        }
    }

    // The Markdown table shows the same numbers.
    assert!(
        stdout.contains("| task | n | mean te | mean flare | mean diff |"),
        "{stdout}"
    );
    let assembly = stdout
        .lines()
        .find(|l| l.starts_with("| assembly |"))
        .expect("an assembly row");
    // SciPy: W = 0, p = 0.03125 (exact, ties); t = 3.8711, p = 0.006123.
    assert!(assembly.contains("| 8 |"), "{assembly}");
    assert!(
        assembly.contains("| 0 | 0.0312 (exact, ties) | 3.871 | 0.0061 |"),
        "{assembly}"
    );
    assert!(assembly.contains("| 0.6750 ["), "{assembly}");
    let pooled = stdout
        .lines()
        .find(|l| l.starts_with("| all |"))
        .expect("a pooled row");
    assert!(
        pooled.contains("| 24 |")
            && pooled.contains("| 14 | 0.0156 (normal approx.) | 2.764 | 0.0110 |"),
        "{pooled}"
    );
    let box_close = stdout
        .lines()
        .find(|l| l.starts_with("| box-close |"))
        .expect("box-close");
    assert!(
        box_close.ends_with("| n/a | n/a | n/a | n/a |"),
        "{box_close}"
    );
    assert!(
        stdout.contains("- box-close: paired t-test: all 8 paired differences are 0"),
        "{stdout}"
    );
}

#[test]
fn bootstrap_intervals_are_seeded_and_bracket_the_estimate() {
    let (_, first) = run_stats(&fixture("results_long.csv"), &LONG);
    let (_, again) = run_stats(&fixture("results_long.csv"), &LONG);
    assert_eq!(first, again, "same seed, same report");
    let mut other_seed = LONG.to_vec();
    other_seed.extend(["--seed", "7"]);
    let (_, other) = run_stats(&fixture("results_long.csv"), &other_seed);
    assert_ne!(
        group(&first, "all")["bootstrap_intervals"],
        group(&other, "all")["bootstrap_intervals"]
    );
    for g in first["groups"].as_array().expect("groups") {
        for (estimate, interval) in [
            ("iqm_a", "iqm_a"),
            ("iqm_b", "iqm_b"),
            ("iqm_difference", "iqm_difference"),
        ] {
            let value = g[estimate].as_f64().expect("estimate");
            let low = g["bootstrap_intervals"][interval]["low"]
                .as_f64()
                .expect("low");
            let high = g["bootstrap_intervals"][interval]["high"]
                .as_f64()
                .expect("high");
            assert!(
                low <= value + 1e-12 && value <= high + 1e-12,
                "{}: {estimate} {value} not in [{low}, {high}]",
                g["label"]
            );
        }
    }
}

#[test]
fn wide_csv_and_parquet_give_the_long_layout_numbers() {
    let (_, long) = run_stats(&fixture("results_long.csv"), &LONG);
    let (_, wide) = run_stats(
        &fixture("results_wide.csv"),
        &["--pair", "te,flare", "--by", "task"],
    );

    // The same pairs as Parquet, numbers typed (Int64 seed, Float64 results).
    let dir = tempfile::tempdir().expect("temp dir");
    let parquet_path = dir.path().join("results.parquet");
    write_parquet(&fixture("results_wide.csv"), &parquet_path);
    let (_, parquet) = run_stats(&parquet_path, &["--pair", "te,flare", "--by", "task"]);

    for label in ["all", "assembly", "drawer-open", "box-close"] {
        let want = group(&long, label);
        for report in [&wide, &parquet] {
            let got = group(report, label);
            for field in ["n", "mean_a", "mean_b", "iqm_a", "iqm_b", "iqm_difference"] {
                assert_close(&got[field], &want[field], &format!("{label} {field}"));
            }
            if want["wilcoxon"]["pvalue"].is_f64() {
                assert_close(
                    &got["wilcoxon"]["pvalue"],
                    &want["wilcoxon"]["pvalue"],
                    label,
                );
                assert_close(
                    &got["ttest_rel"]["pvalue"],
                    &want["ttest_rel"]["pvalue"],
                    label,
                );
            }
        }
    }
}

/// Copies the wide CSV fixture (task,seed,te,flare) into a typed Parquet file.
fn write_parquet(csv: &Path, out: &Path) {
    use arrow::array::{ArrayRef, Float64Array, Int64Array, StringArray};
    use arrow::record_batch::RecordBatch;
    let text = std::fs::read_to_string(csv).expect("wide CSV");
    let (mut task, mut seed, mut te, mut flare) = (vec![], vec![], vec![], vec![]);
    for line in text.lines().skip(1) {
        let cells: Vec<&str> = line.split(',').collect();
        task.push(cells[0].to_string());
        seed.push(cells[1].parse::<i64>().expect("seed"));
        te.push(cells[2].parse::<f64>().expect("te"));
        flare.push(cells[3].parse::<f64>().expect("flare"));
    }
    let columns: Vec<(&str, ArrayRef)> = vec![
        ("task", Arc::new(StringArray::from(task))),
        ("seed", Arc::new(Int64Array::from(seed))),
        ("te", Arc::new(Float64Array::from(te))),
        ("flare", Arc::new(Float64Array::from(flare))),
    ];
    let batch = RecordBatch::try_from_iter(columns).expect("batch");
    let file = std::fs::File::create(out).expect("parquet file");
    let mut writer =
        parquet::arrow::ArrowWriter::try_new(file, batch.schema(), None).expect("writer");
    writer.write(&batch).expect("write");
    writer.close().expect("close");
}

/// Runs `pvrkit stats --input <csv with `content`> args`, expecting failure.
fn stats_error(content: &str, args: &[&str]) -> String {
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("bad.csv");
    std::fs::write(&path, content).expect("writing the CSV");
    let output = pvrkit()
        .arg("stats")
        .arg("--input")
        .arg(&path)
        .args(args)
        .output()
        .expect("running pvrkit");
    assert!(
        !output.status.success(),
        "expected a failure for {content:?}"
    );
    String::from_utf8_lossy(&output.stderr).into_owned()
}

#[test]
fn bad_input_names_file_row_and_column() {
    let wide = ["--pair", "te,flare"];
    let error = stats_error("task,te,flare\na,0.5,0.4\nb,0.6,oops\n", &wide);
    assert!(
        error.contains("bad.csv: row 2, column \"flare\": \"oops\" is not a number"),
        "{error}"
    );

    let error = stats_error("task,te,flare\na,0.5,0.4\nb,,0.3\n", &wide);
    assert!(
        error.contains("row 2, column \"te\": empty cell"),
        "{error}"
    );

    let error = stats_error("task,te,flare\na,0.5,0.4\n", &["--pair", "te,film"]);
    assert!(
        error.contains("column \"film\": no such column (the file has: task, te, flare)"),
        "{error}"
    );

    let long = [
        "--condition",
        "augment",
        "--value",
        "success",
        "--pair",
        "te,flare",
        "--key",
        "seed",
    ];
    let error = stats_error(
        "augment,seed,success\nte,0,0.5\nflare,0,0.4\nte,1,0.7\n",
        &long,
    );
    assert!(
        error.contains("row 3 (augment=te, seed=1) has no augment=flare partner"),
        "{error}"
    );

    let error = stats_error(
        "augment,seed,success\nte,0,0.5\nflare,0,0.4\nte,0,0.7\n",
        &long,
    );
    assert!(
        error.contains("rows 1 and 3 both hold augment=te for seed=0"),
        "{error}"
    );

    let error = stats_error("augment,seed,success\nte,0,0.5\nnone,0,0.4\n", &long);
    assert!(
        error.contains("no row has the condition \"flare\" (values present: te, none)"),
        "{error}"
    );

    let error = stats_error("task,te,flare\na,0.5,0.4\n", &["--pair", "te,flare,none"]);
    assert!(error.contains("--pair takes two conditions"), "{error}");
}

#[test]
fn wilson_and_stratified_summaries_match_scipy() {
    let input = fixture("results_long.csv");
    let expected: Value = serde_json::from_str(
        &std::fs::read_to_string(fixture("results_long_expected.json")).expect("expected"),
    )
    .expect("valid JSON");
    let summary = [
        "--condition",
        "augment",
        "--value",
        "success",
        "--wilson",
        "--episodes",
        "20",
        "--by",
        "task",
        "--stratify-by",
        "task",
        "--bootstrap",
        "2000",
    ];
    let (stdout, report) = run_stats(&input, &summary);
    assert!(
        stdout.contains("| augment / task | runs | successes / episodes"),
        "{stdout}"
    );
    assert!(stdout.contains("episodes for ±5 points"), "{stdout}");
    assert!(stdout.contains("stratified by task"), "{stdout}");
    let wilson = report["summaries"]["wilson"]["groups"]
        .as_array()
        .expect("Wilson groups");
    let by_task = expected["wilson_by_augment_task"]
        .as_object()
        .expect("by task");
    assert_eq!(wilson.len(), by_task.len());
    for group in wilson {
        let label = group["label"]
            .as_array()
            .expect("label")
            .iter()
            .map(|v| v.as_str().expect("text"))
            .collect::<Vec<_>>()
            .join(" / ");
        let scipy = &by_task[&label];
        for field in ["successes", "episodes", "episodes_needed"] {
            assert_eq!(group[field], scipy[field], "{label} {field}");
        }
        assert_close(&group["interval"]["low"], &scipy["low"], &label);
        assert_close(&group["interval"]["high"], &scipy["high"], &label);
    }

    // Stratified: grouped by augment only (task is the stratum), the IQM is
    // scipy's and the interval is the library's stratified bootstrap.
    let stratified = report["summaries"]["stratified_iqm"]["groups"]
        .as_array()
        .expect("stratified groups");
    assert_eq!(stratified.len(), 3);
    let text = std::fs::read_to_string(&input).expect("the CSV");
    for group in stratified {
        let augment = group["label"][0].as_str().expect("augment");
        assert_close(&group["iqm"], &expected["iqm_by_augment"][augment], augment);
        let mut tasks: Vec<(String, Vec<f64>)> = Vec::new();
        for line in text.lines().skip(1) {
            let cells: Vec<&str> = line.split(',').collect();
            if cells[1] != augment {
                continue;
            }
            let value: f64 = cells[4].parse().expect("a number");
            match tasks.iter_mut().find(|(t, _)| t == cells[2]) {
                Some((_, values)) => values.push(value),
                None => tasks.push((cells[2].to_string(), vec![value])),
            }
        }
        let slices: Vec<&[f64]> = tasks.iter().map(|(_, v)| v.as_slice()).collect();
        let config = pvrkit::stats::BootstrapConfig {
            resamples: 2000,
            confidence: 0.95,
            seed: 0,
        };
        let interval = pvrkit::stats::stratified_iqm_interval(&slices, &config).expect("interval");
        assert_eq!(
            group["interval"]["low"].as_f64(),
            Some(interval.low),
            "{augment}"
        );
        assert_eq!(
            group["interval"]["high"].as_f64(),
            Some(interval.high),
            "{augment}"
        );
        assert_eq!(group["strata"].as_array().map(Vec::len), Some(3));
    }

    // Without --by: one Wilson row per condition, pooled over tasks.
    let (_, report) = run_stats(
        &input,
        &[
            "--condition",
            "augment",
            "--value",
            "success",
            "--wilson",
            "--episodes",
            "20",
        ],
    );
    let wilson = report["summaries"]["wilson"]["groups"]
        .as_array()
        .expect("Wilson groups");
    assert_eq!(wilson.len(), 3);
    for group in wilson {
        let augment = group["label"][0].as_str().expect("augment");
        let scipy = &expected["wilson_by_augment"][augment];
        assert_eq!(
            group["episodes_needed"], scipy["episodes_needed"],
            "{augment}"
        );
        assert_close(&group["interval"]["low"], &scipy["low"], augment);
        assert_close(&group["interval"]["high"], &scipy["high"], augment);
    }
}

#[test]
fn summaries_leave_the_paired_table_alone() {
    let input = fixture("results_long.csv");
    let (plain, plain_json) = run_stats(&input, &LONG);
    let mut args = LONG.to_vec();
    args.extend(["--wilson", "--episodes", "20"]);
    let (with, with_json) = run_stats(&input, &args);
    assert!(
        with.starts_with(&plain),
        "the paired table comes first, unchanged"
    );
    assert!(with.len() > plain.len());
    assert_eq!(plain_json["groups"], with_json["groups"]);
    assert!(plain_json.get("summaries").is_none());
}

#[test]
fn bad_summary_input_is_named() {
    let summary = ["--condition", "augment", "--value", "success", "--wilson"];
    let content = "augment,seed,success\nte,0,0.5\nte,1,0.33\n";
    let error = stats_error(content, &summary);
    assert!(
        error.contains("--episodes N or --episodes-column"),
        "{error}"
    );

    let mut with_episodes = summary.to_vec();
    with_episodes.extend(["--episodes", "20"]);
    let error = stats_error(content, &with_episodes);
    assert!(
        error.contains("row 2, column \"success\": 0.33 is not a success rate over 20 episodes"),
        "{error}"
    );

    let content = "augment,seed,success,n\nte,0,0.5,10\nte,1,0.25,0\n";
    let mut with_column = summary.to_vec();
    with_column.extend(["--episodes-column", "n"]);
    let error = stats_error(content, &with_column);
    assert!(
        error.contains("row 2, column \"n\": 0 is not a positive whole number of episodes"),
        "{error}"
    );

    // Neither a pair nor a summary: clap says what is missing.
    let error = stats_error(content, &["--condition", "augment", "--value", "success"]);
    assert!(error.contains("--pair"), "{error}");
}

#[test]
fn help_documents_both_layouts() {
    pvrkit()
        .args(["stats", "--help"])
        .assert()
        .success()
        .stdout(predicate::str::contains(
            "--condition augment --value success",
        ))
        .stdout(predicate::str::contains("wide  one row per pair"))
        .stdout(predicate::str::contains("--wilson --episodes 50"))
        .stdout(predicate::str::contains("stratified bootstrap"));
}

/// The subcommand paths of `pvrkit` (`archive info`, …), read from its help.
fn subcommands(bin: &Path, parent: &[String]) -> Vec<Vec<String>> {
    let help = std::process::Command::new(bin)
        .args(parent)
        .arg("--help")
        .output()
        .unwrap();
    let help = String::from_utf8_lossy(&help.stdout).into_owned();
    let Some(listed) = help.split("Commands:\n").nth(1) else {
        return Vec::new();
    };
    let mut found = Vec::new();
    for line in listed.lines().take_while(|line| !line.is_empty()) {
        // "  name   what it does"; continuation lines are indented further.
        let Some(name) = line.strip_prefix("  ").filter(|l| !l.starts_with(' ')) else {
            continue;
        };
        let name = name
            .split_whitespace()
            .next()
            .unwrap_or_default()
            .to_string();
        if name == "help" {
            continue;
        }
        let path: Vec<String> = parent.iter().cloned().chain([name]).collect();
        found.extend(subcommands(bin, &path));
        found.push(path);
    }
    found
}

/// Output into a reader that stops reading (`pvrkit … | head -1`): every
/// subcommand's help and the commands that print tables end quietly (SIGPIPE,
/// 141 in a shell, or success), never with a panic on EPIPE — with stdout
/// closed, and with stderr closed too.
#[test]
fn every_subcommand_into_a_closed_pipe_ends_quietly() {
    use std::os::unix::process::ExitStatusExt;
    let bin = assert_cmd::cargo::cargo_bin("pvrkit");
    let commands = subcommands(&bin, &[]);
    assert!(commands.len() >= 25, "{commands:?}");
    let mut runs: Vec<Vec<String>> = commands
        .iter()
        .map(|path| path.iter().cloned().chain(["--help".to_string()]).collect())
        .collect();
    let owned = |args: &[&str]| args.iter().map(|a| a.to_string()).collect::<Vec<_>>();
    let csv = fixture("results_long.csv").display().to_string();
    let mut stats = owned(&["stats", "--input", &csv]);
    stats.extend(owned(&LONG));
    let archive = common::tiny_archive().display().to_string();
    let cache = common::pixels_cache().display().to_string();
    runs.extend([
        owned(&["--help"]),
        owned(&["pvr", "list"]),
        owned(&["archive", "info", &archive]),
        owned(&["archive", "validate", &archive]),
        owned(&["cache", "info", &cache]),
        stats,
    ]);
    for args in &runs {
        for close_stderr in [false, true] {
            let mut child = std::process::Command::new(&bin)
                .args(args)
                .stdout(std::process::Stdio::piped())
                .stderr(std::process::Stdio::piped())
                .spawn()
                .unwrap();
            // Closed before the first byte is read: the first write hits EPIPE.
            drop(child.stdout.take());
            if close_stderr {
                drop(child.stderr.take());
            }
            let output = child.wait_with_output().unwrap();
            let stderr = String::from_utf8_lossy(&output.stderr);
            assert!(!stderr.contains("panicked"), "pvrkit {args:?}: {stderr}");
            assert!(
                output.status.success() || output.status.signal() == Some(libc::SIGPIPE),
                "pvrkit {args:?}: {:?}, {stderr}",
                output.status
            );
        }
    }
}
