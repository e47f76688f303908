//! The causal transformer policy end to end (`pvrkit train --policy ct`, the
//! paper's Table II): a multi-task run on the tiny archive's pixels cache,
//! its run directory and determinism, the refusals, and a closed-loop
//! evaluation on each of its tasks in the real MetaWorld.

mod common;

use std::fs::File;
use std::path::{Path, PathBuf};

use arrow::array::AsArray;
use common::{pixels_cache, pvrkit, run_ok, scratch};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

const TASKS: &str = "drawer-open,button-press-wall";
/// The run directory names the sorted task set.
const TASK_SET: &str = "button-press-wall+drawer-open";

/// `pvrkit train --policy ct` on both tiny tasks with small sizes; `changed`
/// replaces options or adds them (`["--chunk", "400"]`).
fn train(out: &Path, changed: &[&str]) -> std::process::Output {
    let cache = pixels_cache().display().to_string();
    let out = out.display().to_string();
    let options = [
        ("--cache", cache.as_str()),
        ("--policy", "ct"),
        ("--task", TASKS),
        ("--augment", "te"),
        ("--seeds", "0"),
        ("--steps", "120"),
        ("--batch", "16"),
        ("--log-every", "20"),
        ("--width", "32"),
        ("--context", "6"),
        ("--chunk", "4"),
        ("--out", out.as_str()),
    ];
    let mut command = pvrkit();
    command.arg("train");
    for (name, value) in options {
        let value = changed
            .chunks(2)
            .find(|pair| pair[0] == name)
            .map_or(value, |pair| pair[1]);
        command.args([name, value]);
    }
    for pair in changed.chunks(2) {
        if !options.iter().any(|(name, _)| *name == pair[0]) {
            command.args(pair);
        }
    }
    command.output().expect("pvrkit starts")
}

fn run_dir(out: &Path) -> PathBuf {
    out.join("pixels")
        .join(TASK_SET)
        .join("ct-te")
        .join("seed0")
}

fn run_json(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("run.json")).unwrap()).unwrap()
}

#[test]
fn a_multi_task_transformer_trains_into_its_own_run_directory_deterministically() {
    let dir = scratch("ct-train");
    let (a, b) = (dir.join("a"), dir.join("b"));
    for out in [&a, &b] {
        let output = train(out, &[]);
        assert!(output.status.success(), "{output:?}");
    }
    let info = run_json(&run_dir(&a));
    assert_eq!(info["policy"], "ct");
    assert_eq!(info["task"], TASK_SET);
    assert_eq!(
        info["tasks"],
        serde_json::json!(["button-press-wall", "drawer-open"])
    );
    let shape = &info["hyperparameters"]["transformer"];
    assert_eq!(
        (
            shape["width"].as_u64(),
            shape["context"].as_u64(),
            shape["chunk"].as_u64()
        ),
        (Some(32), Some(6), Some(4))
    );
    assert!(
        info.get("engine").is_none(),
        "the fused CPU path: {}",
        info["engine"]
    );
    // 3072 pixels + 4 proprio + 64 TE.
    assert_eq!(info["input"]["input_dim"], 3072 + 4 + 64);
    assert_eq!(
        info["train_episodes"].as_array().unwrap().len(),
        4,
        "both tasks' demos"
    );
    let curve = info["loss_curve"].as_array().unwrap();
    assert_eq!(curve.len(), 6);
    let loss = |point: &serde_json::Value| point["loss"].as_f64().unwrap();
    assert!(loss(&curve[5]) < loss(&curve[0]), "{curve:?}");
    let weights = |out: &Path| std::fs::read(run_dir(out).join("weights.safetensors")).unwrap();
    assert_eq!(weights(&a), weights(&b), "same seed, same weights");
    assert_eq!(
        std::fs::read(run_dir(&a).join("run.json")).unwrap(),
        std::fs::read(run_dir(&b).join("run.json")).unwrap()
    );

    // Trained already: skipped; the MLP of the same task set has a directory of its own.
    let again = train(&a, &[]);
    assert!(String::from_utf8_lossy(&again.stdout).contains("skipped"));
}

#[test]
fn bad_requests_are_clear_errors() {
    let dir = scratch("ct-refusals");
    let stderr = |extra: &[&str]| {
        let output = train(&dir, extra);
        assert!(!output.status.success(), "{extra:?} was accepted");
        String::from_utf8_lossy(&output.stderr).into_owned()
    };
    let unknown = stderr(&["--task", "shelf-place"]);
    assert!(
        unknown.contains("shelf-place") && unknown.contains("drawer-open"),
        "{unknown}"
    );
    let long = stderr(&["--chunk", "400"]);
    assert!(
        long.contains("--chunk 400") && long.contains("longest"),
        "{long}"
    );
    let heads = stderr(&["--heads", "5"]);
    assert!(
        heads.contains("--width 32") && heads.contains("--heads 5"),
        "{heads}"
    );
    let empty = stderr(&["--task", ""]);
    assert!(empty.contains("task"), "{empty}");

    let mlp = pvrkit()
        .args([
            "train",
            "--cache",
            &pixels_cache().display().to_string(),
            "--task",
            "drawer-open",
            "--chunk",
            "4",
            "--out",
            &dir.display().to_string(),
        ])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&mlp.stderr);
    assert!(
        !mlp.status.success() && text.contains("--policy ct"),
        "{text}"
    );
}

#[test]
fn a_multi_task_run_is_evaluated_on_each_task_with_its_chunk_execution() {
    let dir = scratch("ct-evaluate");
    let runs = dir.join("runs");
    let output = train(&runs, &[]);
    assert!(output.status.success(), "{output:?}");
    let out = dir.join("eval");
    let evaluate = |extra: &[&str]| {
        let (runs, out) = (runs.display().to_string(), out.display().to_string());
        let mut args = vec![
            "evaluate",
            "--runs",
            &runs,
            "--episodes",
            "1",
            "--workers",
            "2",
        ];
        args.extend_from_slice(extra);
        args.extend(["--out", &out]);
        run_ok(pvrkit().args(&args));
    };
    evaluate(&["--chunk-execution", "temporal-ensemble"]);
    let file = File::open(out.join("episodes.parquet")).unwrap();
    let batch = ParquetRecordBatchReaderBuilder::try_new(file)
        .unwrap()
        .build()
        .unwrap()
        .next()
        .unwrap()
        .unwrap();
    assert_eq!(batch.num_rows(), 2, "one episode on each task");
    let text = |name: &str, row: usize| {
        let column = batch.column_by_name(name).unwrap().as_string::<i32>();
        column.value(row).to_string()
    };
    let mut tasks = vec![text("task", 0), text("task", 1)];
    tasks.sort();
    assert_eq!(tasks, ["button-press-wall", "drawer-open"]);
    for row in 0..2 {
        assert_eq!(text("policy", row), "ct");
        assert_eq!(text("chunk_execution", row), "temporal-ensemble");
        assert_eq!(
            text("run", row),
            pvrkit::evaluate::episodes::run_id(&run_dir(&runs), &out)
        );
    }
    let summary = std::fs::read_to_string(out.join("summary.md")).unwrap();
    assert!(
        summary.contains("ct (temporal-ensemble)") && summary.contains("averaged over tasks"),
        "{summary}"
    );

    // Another chunk execution is another evaluation of the same run; the first is kept.
    evaluate(&[]);
    let log = std::fs::read_to_string(out.join("episodes.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 4, "{log}");
    let modes: Vec<String> = log
        .lines()
        .map(|line| serde_json::from_str::<serde_json::Value>(line).unwrap())
        .map(|row| row["chunk_execution"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(
        modes.iter().filter(|m| *m == "receding").count(),
        2,
        "{modes:?}"
    );
}
