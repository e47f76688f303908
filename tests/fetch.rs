//! The Fetch suite (gymnasium-robotics) through the real binary: a tiny
//! archive of 2 tasks × (1 train + 1 test) episodes at 64×64 recorded with `pvrkit record
//! --suite fetch`, validated, encoded with `pixels`, trained a few steps,
//! evaluated in closed loop for one episode, and reported with Fig. 7.
//! The recorder's own checks (the independent MCAP reader, the experts on
//! fixed seeds, determinism) are tests/python/test_fetch.py.

mod common;

use std::path::Path;

use common::{pvrkit, run_ok, scratch};
use pvrkit::archive::{Archive, EpisodeSummary};

#[test]
fn a_fetch_archive_is_encoded_trained_evaluated_and_reported_with_fig_7() {
    // A results directory as a study lays it out, for the report at the end.
    let results = scratch("fetch-results");
    let archive = results.join("archive");
    run_ok(
        pvrkit()
            .args(["record", "--suite", "fetch", "--tasks", "push,reach"])
            .args([
                "--train-episodes",
                "1",
                "--test-episodes",
                "1",
                "--image-size",
                "64",
                "--workers",
                "2",
                "--out",
                &archive.display().to_string(),
            ]),
    );
    let output = run_ok(pvrkit().args(["archive", "validate", &archive.display().to_string()]));
    assert!(String::from_utf8_lossy(&output.stdout).contains("no problems"));
    // The suite's defaults and its name in every episode's metadata.
    let opened = Archive::open(&archive).unwrap();
    assert_eq!(opened.episodes.len(), 4);
    for episode in &opened.episodes {
        let meta = EpisodeSummary::read(&episode.path).unwrap().meta;
        assert_eq!(meta.all["suite"], "fetch", "{}", episode.path.display());
        assert_eq!(
            (meta.cameras.as_slice(), meta.max_steps),
            (&["overview".to_string()][..], 50)
        );
    }

    let cache = results.join("cache/pixels");
    common::encode_archive(&archive, &cache, "pixels", &[]);
    let runs = results.join("runs");
    for augmentation in ["none", "te"] {
        run_ok(
            pvrkit()
                .args(["train", "--task", "push", "--steps", "50", "--batch", "16"])
                .args([
                    "--augment",
                    augmentation,
                    "--seeds",
                    "0",
                    "--cache",
                    &cache.display().to_string(),
                    "--out",
                    &runs.display().to_string(),
                ]),
        );
    }
    let eval = results.join("eval");
    run_ok(
        pvrkit()
            .args(["evaluate", "--episodes", "1", "--workers", "1"])
            .args([
                "--runs",
                &runs.display().to_string(),
                "--out",
                &eval.display().to_string(),
            ]),
    );
    let log = std::fs::read_to_string(eval.join("episodes.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 2, "{log}");
    for line in log.lines() {
        let row: serde_json::Value = serde_json::from_str(line).unwrap();
        assert_eq!(row["task"], "push");
        assert_eq!(row["episode_seed"], 1_000_000);
        // Fetch's budget, not MetaWorld's 175.
        assert!(row["steps"].as_u64().unwrap() <= 50, "{row}");
    }

    let report = results.join("report");
    run_ok(
        pvrkit()
            .args(["report", &results.display().to_string(), "--out"])
            .arg(&report),
    );
    let markdown = std::fs::read_to_string(report.join("report.md")).unwrap();
    assert!(markdown.contains("The Fetch tasks (Fig. 7)"), "{markdown}");
    assert!(report.join("figures/fetch_success.png").is_file());
}

#[test]
fn tasks_of_another_suite_are_refused_listing_the_suites_tasks() {
    let out = scratch("fetch-bad-tasks");
    for tasks in ["drawer-open", "fly-to-the-moon"] {
        let output = pvrkit()
            .args(["record", "--suite", "fetch", "--tasks", tasks, "--out"])
            .arg(out.join("archive"))
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert_eq!(output.status.code(), Some(2), "{stderr}");
        for listed in [tasks, "push", "pick-and-place", "reach"] {
            assert!(stderr.contains(listed), "{listed:?} not in {stderr}");
        }
    }
    assert!(!Path::new(&out.join("archive/drawer-open")).exists());
}
