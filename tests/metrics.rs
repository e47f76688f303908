//! `pvrkit metrics` on a cache of the tiny recorded archive.

mod common;

use common::{pixels_cache, pvrkit, run_ok, scratch};

fn metrics(extra: &[&str]) -> (String, serde_json::Value) {
    // Tests run in parallel and several ask for the same options: the test's own
    // name keeps their scratch directories apart.
    let test = std::thread::current()
        .name()
        .unwrap_or("metrics")
        .replace("::", "-");
    // In directories that do not exist yet: `--json` makes them, as every output does.
    let json = scratch(&format!("metrics-{test}-{}", extra.join("-"))).join("new/dir/m.json");
    let cache = pixels_cache().display().to_string();
    let json_arg = json.display().to_string();
    let mut args = vec!["metrics", "--cache", &cache, "--json", &json_arg];
    args.extend_from_slice(extra);
    let output = run_ok(pvrkit().args(&args));
    let report = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    (String::from_utf8_lossy(&output.stdout).into_owned(), report)
}

#[test]
fn the_table_and_the_json_hold_the_same_numbers() {
    let (table, report) = metrics(&[]);
    assert_eq!(report["pvr"], "pixels");
    assert_eq!(report["split"], "train");
    assert_eq!(report["augment"], "none");
    assert_eq!(report["episodes"], 4);
    let tasks = report["tasks"].as_array().unwrap();
    assert_eq!(tasks.len(), 2);
    for task in tasks {
        let short = task["short_range"].as_f64().unwrap();
        let long = task["long_range"].as_f64().unwrap();
        assert!((-1.0..=1.0).contains(&short) && (0.0..=1.0).contains(&long));
        // Pixels of one scene are far more alike over an episode than their changes are.
        assert!(long > 0.9, "{long}");
        let name = task["task"].as_str().unwrap();
        let line = table.lines().find(|l| l.contains(name)).unwrap();
        assert!(line.contains(&format!("{long:.4}")), "{line}");
    }
    let overall = report["long_range"].as_f64().unwrap();
    let mean = tasks
        .iter()
        .map(|t| t["long_range"].as_f64().unwrap())
        .sum::<f64>()
        / 2.0;
    assert!(
        (overall - mean).abs() < 1e-12,
        "the overall value averages the tasks"
    );
}

#[test]
fn augmentations_come_out_of_the_same_command() {
    let (_, plain) = metrics(&[]);
    let (_, te) = metrics(&["--augment", "te"]);
    let (_, te_alone) = metrics(&["--augment", "te", "--only-augmentation"]);
    let (_, flare) = metrics(&["--augment", "flare"]);
    assert_eq!(te["dim"], 3072 + 64);
    assert_eq!(te_alone["dim"], 64);
    assert_eq!(flare["dim"], 3 * 3072);
    assert_ne!(plain["short_range"], te["short_range"]);
    // The TE vector alone does not depend on the PVR: only on episode lengths.
    let long = te_alone["long_range"].as_f64().unwrap();
    assert!(long < plain["long_range"].as_f64().unwrap());
}

#[test]
fn flare_alone_leaves_out_its_zero_first_step_and_says_so() {
    let (table, flare_alone) = metrics(&["--augment", "flare", "--only-augmentation"]);
    assert_eq!(flare_alone["dim"], 2 * 3072);
    // Both differences are zero at step 0 of each of the 4 train episodes.
    assert_eq!(flare_alone["undefined_frames"], 4);
    let (_, plain) = metrics(&[]);
    assert_eq!(
        (
            plain["undefined_frames"].as_u64(),
            plain["undefined_pairs"].as_u64()
        ),
        (Some(0), Some(0))
    );
    let long = flare_alone["long_range"].as_f64().unwrap();
    assert!(
        long.is_finite() && long < plain["long_range"].as_f64().unwrap(),
        "{long}"
    );
    assert!(
        table.contains("left out (zero vectors")
            && table.contains("4 frame(s) of the long-range mean"),
        "{table}"
    );
}

#[test]
fn bad_selections_are_clear_errors() {
    let cache = pixels_cache().display().to_string();
    let failing = |args: &[&str]| {
        let output = pvrkit()
            .args(["metrics", "--cache", &cache])
            .args(args)
            .output()
            .unwrap();
        assert!(!output.status.success(), "{args:?} should fail");
        String::from_utf8_lossy(&output.stderr).into_owned()
    };
    let stderr = failing(&["--split", "failed"]);
    assert!(
        stderr.contains("'failed'") && stderr.contains("no episode"),
        "{stderr}"
    );
    let stderr = failing(&["--tasks", "assembly"]);
    assert!(
        stderr.contains("assembly") && stderr.contains("drawer-open"),
        "{stderr}"
    );
    // The test split has one episode per task.
    let stderr = failing(&["--split", "test"]);
    assert!(stderr.contains("at least 2"), "{stderr}");
    let output = pvrkit()
        .args(["metrics", "--cache", "/nonexistent"])
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&output.stderr).contains("not a pvrkit feature cache"));
}
