//! `pvrkit probe` on a cache of the tiny recorded archive.

mod common;

use common::{encode, pixels_cache, pvrkit, run_ok, scratch};

#[test]
fn the_probe_reports_per_task_losses_against_the_constant_predictor() {
    let dir = scratch("probe-pixels");
    let cache = pixels_cache();
    let json = dir.join("probe.json");
    let probe = |json: &std::path::Path| {
        run_ok(pvrkit().args([
            "probe",
            "--cache",
            &cache.display().to_string(),
            "--seeds",
            "2",
            "--steps",
            "400",
            "--hidden",
            "256",
            "--json",
            &json.display().to_string(),
        ]))
    };
    let output = probe(&json);
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(stdout.contains("constant predictor MSE"), "{stdout}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(report["pvr"], "pixels");
    assert_eq!(report["test_split"], "test");
    let tasks = report["tasks"].as_array().unwrap();
    assert_eq!(tasks.len(), 2);
    for task in tasks {
        assert_eq!(task["per_seed"].as_array().unwrap().len(), 2);
        assert_eq!(task["test_episodes"], 1);
        let constant = task["constant"].as_f64().unwrap();
        assert!(
            constant > 0.05 && constant < 0.15,
            "progress over an episode has variance ~1/12: {constant}"
        );
    }
    // Pixels of the robot moving through a scripted task tell progress well.
    let (mean, constant) = (
        report["mean"].as_f64().unwrap(),
        report["constant"].as_f64().unwrap(),
    );
    assert!(mean < constant, "probe {mean} vs constant {constant}");

    // Deterministic for a seed.
    let again = dir.join("again.json");
    probe(&again);
    let second: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&again).unwrap()).unwrap();
    assert_eq!(report["per_seed"], second["per_seed"]);
}

#[test]
fn an_empty_test_split_is_a_clear_error() {
    let cache = scratch("probe-empty").join("cache");
    encode(&cache, "pixels", &["--splits", "train"]);
    let output = pvrkit()
        .args(["probe", "--cache", &cache.display().to_string()])
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("split 'test' holds no episode"), "{stderr}");
}
