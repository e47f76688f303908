//! `pvrkit evaluate` end to end: a policy trained on the tiny archive's
//! pixels cache rolled out in the real MetaWorld (the Rust policy through the
//! pyo3 module), its rows as Parquet, the summary, the rollouts recorded as
//! an archive, resumption, and refusals.

mod common;

use std::fs::File;
use std::path::Path;

use arrow::array::{Array, AsArray};
use arrow::datatypes::{UInt32Type, UInt64Type};
use common::{pixels_cache, pvrkit, run_ok, scratch};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

const TASK: &str = "drawer-open";

/// A short training run of the pixels cache into `runs`; returns its directory.
fn trained_run(runs: &Path) -> std::path::PathBuf {
    run_ok(pvrkit().args([
        "train",
        "--cache",
        &pixels_cache().display().to_string(),
        "--task",
        TASK,
        "--augment",
        "flare",
        "--seeds",
        "0",
        "--steps",
        "200",
        "--out",
        &runs.display().to_string(),
    ]));
    runs.join("pixels").join(TASK).join("flare").join("seed0")
}

fn evaluate(runs: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    run_ok(
        pvrkit()
            .args([
                "evaluate",
                "--runs",
                &runs.display().to_string(),
                "--episodes",
                "2",
                "--workers",
                "2",
                "--out",
                &out.display().to_string(),
            ])
            .args(extra),
    )
}

#[test]
fn a_closed_loop_evaluation_writes_its_rows_and_resumes() {
    let dir = scratch("evaluate-closed-loop");
    let run = trained_run(&dir.join("runs"));
    let out = dir.join("eval");
    let record = dir.join("rollouts").display().to_string();
    evaluate(&dir.join("runs"), &out, &["--record", &record]);

    let file = File::open(out.join("episodes.parquet")).expect("episodes.parquet written");
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .unwrap()
        .build()
        .unwrap();
    let batches: Vec<_> = reader.map(|b| b.unwrap()).collect();
    assert_eq!(batches.len(), 1);
    let batch = &batches[0];
    assert_eq!(batch.num_rows(), 2, "one row per episode");
    let column = |name: &str| {
        batch
            .column_by_name(name)
            .unwrap_or_else(|| panic!("column {name}"))
    };
    let runs = column("run").as_string::<i32>();
    // Named relative to the evaluation directory, so the log moves with it.
    let run_id = pvrkit::evaluate::episodes::run_id(&run, &out);
    assert!(run_id.starts_with("../runs/pixels/"), "{run_id}");
    assert!((0..2).all(|i| runs.value(i) == run_id));
    assert_eq!(column("pvr").as_string::<i32>().value(0), "pixels");
    assert_eq!(column("task").as_string::<i32>().value(0), TASK);
    assert_eq!(column("augmentation").as_string::<i32>().value(0), "flare");
    let seeds = column("episode_seed").as_primitive::<UInt64Type>();
    assert_eq!(
        (seeds.value(0), seeds.value(1)),
        (1_000_000, 1_000_001),
        "the test seeds"
    );
    let steps = column("steps").as_primitive::<UInt32Type>();
    let first_success = column("first_success_step").as_primitive::<UInt32Type>();
    let success = column("success").as_boolean();
    for i in 0..2 {
        assert!(
            (1..=175).contains(&steps.value(i)),
            "steps {}",
            steps.value(i)
        );
        // Success means the episode stopped at its first success.
        assert_eq!(success.value(i), first_success.is_valid(i));
        if success.value(i) {
            assert_eq!(first_success.value(i) + 1, steps.value(i));
        } else {
            assert_eq!(
                steps.value(i),
                175,
                "a failed episode uses the whole budget"
            );
        }
    }

    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    let condition = &summary["conditions"][0];
    assert_eq!(condition["seeds"], 1);
    let successes = (0..2).filter(|&i| success.value(i)).count() as f64;
    assert_eq!(condition["iqm_success"].as_f64().unwrap(), successes / 2.0);

    // The rollouts were recorded as an archive of the run, read back by pvrkit.
    let rollouts = dir.join("rollouts/pixels/drawer-open/flare/seed0");
    let validated = run_ok(pvrkit().args(["archive", "validate"]).arg(&rollouts));
    assert!(
        String::from_utf8_lossy(&validated.stdout).contains("2 episode(s), no problems"),
        "{}",
        String::from_utf8_lossy(&validated.stdout)
    );
    let archive = pvrkit::archive::Archive::open(&rollouts).unwrap();
    let ids: Vec<String> = archive.episodes.iter().map(|e| e.id()).collect();
    assert_eq!(
        ids,
        ["drawer-open/test/1000000", "drawer-open/test/1000001"]
    );
    for (i, file) in archive.episodes.iter().enumerate() {
        let episode = pvrkit::archive::Episode::read(&file.path).unwrap();
        assert_eq!(
            episode.steps.len() as u32,
            steps.value(i),
            "{}",
            file.path.display()
        );
        assert_eq!(episode.meta.all["expert_policy"], "pvrkit.Policy");
        assert_eq!(episode.meta.all["policy_run"], run_id);
    }

    // A second run finds every episode done and rolls nothing out again.
    let log = std::fs::read_to_string(out.join("episodes.jsonl")).unwrap();
    let again = evaluate(&dir.join("runs"), &out, &[]);
    let stderr = String::from_utf8_lossy(&again.stderr);
    assert!(stderr.contains("2 episodes already evaluated"), "{stderr}");
    assert_eq!(
        std::fs::read_to_string(out.join("episodes.jsonl")).unwrap(),
        log
    );
}

#[test]
fn runs_whose_cache_changed_or_that_do_not_exist_or_a_missing_gpu_are_refused() {
    let dir = scratch("evaluate-refused");
    let run = trained_run(&dir.join("runs"));

    // `pvrkit evaluate --runs RUNS ARGS --out DIR/eval`, refused before any rollout: its stderr.
    let refused = |runs: &Path, args: &[&str]| -> String {
        let output = pvrkit()
            .args(["evaluate", "--runs", &runs.display().to_string()])
            .args(args)
            .arg("--out")
            .arg(dir.join("eval"))
            .output()
            .unwrap();
        assert!(!output.status.success(), "{args:?} was not refused");
        assert!(!dir.join("eval").join("episodes.jsonl").exists());
        String::from_utf8_lossy(&output.stderr).into_owned()
    };

    // A GPU asked for in a build without CUDA.
    if !cfg!(feature = "cuda") {
        let stderr = refused(&run, &["--device", "cuda"]);
        assert!(
            stderr.contains("--device cuda: this pvrkit was built without CUDA"),
            "{stderr}"
        );
    }

    // run.json names a cache key the cache no longer holds.
    let path = run.join("run.json");
    let mut info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    info["cache"]["key_hash"] = "0000000000000000".into();
    std::fs::write(&path, info.to_string()).unwrap();
    let stderr = refused(&run, &[]);
    assert!(
        stderr.contains(&run.display().to_string()) && stderr.contains("0000000000000000"),
        "{stderr}"
    );

    assert!(refused(&dir.join("nowhere"), &[]).contains("nowhere"));
}
