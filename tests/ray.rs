//! `pvrkit study run --executor ray` on a local Ray (2 CPUs, no dashboard)
//! over the tiny archive: the same outputs as the local executor's, items
//! retried when their worker or their `pvrkit` is killed, a failing item
//! reported while the others finish, an unreachable cluster refused at once.

mod common;

use std::path::{Path, PathBuf};
use std::process::Output;
use std::time::{Duration, Instant};

use common::{files, pvrkit, scratch, tiny_archive};

/// A small study over the tiny archive's drawer-open episodes, in `dir`
/// (its outputs in `dir/out`); `pvrs` are `[[pvr]]` tables, `split` the
/// `[encode]` and `[evaluate]` tables.
fn small_study(
    dir: &Path,
    pvrs: &str,
    augmentations: &str,
    (seeds, steps): (u32, u32),
    split: &str,
) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    common::copy_dir(tiny_archive(), &dir.join("out/archive"));
    let text = format!(
        "[study]\nname = \"ray-test\"\nout = \"out\"\n\n\
         [archive]\ntasks = [\"drawer-open\"]\ntrain_episodes = 2\ntest_episodes = 1\n\
         camera = \"corner\"\nimage_size = 64\nmax_steps = 175\nrender = \"fast\"\n\n\
         {pvrs}\n\
         [train]\naugmentations = [{augmentations}]\nseeds = {seeds}\nsteps = {steps}\nbatch = 32\nlr = 1e-4\n\n\
         [probe]\nseeds = 1\nsteps = 100\n\n{split}\n[inspect]\nepisodes = []\n"
    );
    let file = dir.join("study.toml");
    std::fs::write(&file, text).unwrap();
    file
}

const PIXELS: &str = "[[pvr]]\nid = \"pixels\"\n\n";
/// One item per encode and per run's evaluation.
const WHOLE: &str = "[evaluate]\nepisodes = 1\n";

/// `pvrkit study run study.toml ARGS` in `dir` (the study file named
/// relatively, as a user would).
fn study_run(dir: &Path, args: &[&str]) -> Output {
    pvrkit()
        .current_dir(dir)
        .args(["study", "run", "study.toml"])
        .args(args)
        .output()
        .unwrap()
}

fn ok(output: Output) -> Output {
    assert!(
        output.status.success(),
        "failed ({}):\n{}",
        output.status,
        String::from_utf8_lossy(&output.stderr)
    );
    output
}

const RAY: [&str; 4] = ["--executor", "ray", "--ray-cpus", "2"];

/// The outputs that must not depend on the executor: every file but those
/// that hold wall times or say what ran where.
fn deterministic(file: &Path) -> bool {
    let name = file.to_string_lossy();
    !(name.ends_with("run.json")
        || name.ends_with("timing.json")
        || name.ends_with(".jsonl")
        || name.ends_with("episodes.parquet")
        || name.ends_with("report.html")
        || name.starts_with("logs/")
        || name.starts_with("timing/")
        || name.starts_with(".ray-run")
        || name.contains("/_uses/")
        || name.ends_with("study.json"))
}

/// The evaluated episodes of a study's logs, without their wall times, sorted.
fn evaluated_rows(dir: &Path) -> Vec<String> {
    let logs = dir.join("out/eval");
    let mut rows: Vec<String> = files(&logs)
        .into_iter()
        .filter(|file| file.extension().is_some_and(|e| e == "jsonl"))
        .flat_map(|file| {
            let text = std::fs::read_to_string(logs.join(file)).unwrap();
            text.lines()
                .map(|line| {
                    let mut row: serde_json::Value = serde_json::from_str(line).unwrap();
                    row.as_object_mut().unwrap().remove("seconds");
                    row.to_string()
                })
                .collect::<Vec<_>>()
        })
        .collect();
    rows.sort();
    rows
}

/// Every output of `b`'s study that holds no wall time is `a`'s, byte for byte.
fn same_outputs(a: &Path, b: &Path) {
    let (a_files, b_files) = (files(&a.join("out")), files(&b.join("out")));
    let compared: Vec<&PathBuf> = a_files.iter().filter(|f| deterministic(f)).collect();
    assert_eq!(
        compared,
        b_files
            .iter()
            .filter(|f| deterministic(f))
            .collect::<Vec<_>>(),
        "the same files"
    );
    assert!(compared.len() > 20, "{compared:?}");
    // A text file names its own directory only in the hints beside its
    // relative paths (`stored_path`): those are compared as `<dir>`.
    let read = |dir: &Path, file: &Path| {
        let bytes = std::fs::read(dir.join("out").join(file)).unwrap();
        match String::from_utf8(bytes) {
            Ok(text) => {
                let own = dir.canonicalize().unwrap().display().to_string();
                text.replace(&own, "<dir>").into_bytes()
            }
            Err(binary) => binary.into_bytes(),
        }
    };
    for file in compared {
        assert!(read(a, file) == read(b, file), "{} differs", file.display());
    }
    let rows = evaluated_rows(a);
    assert_eq!(rows.len(), 16, "8 runs x 2 episodes");
    assert_eq!(
        rows,
        evaluated_rows(b),
        "the same episodes (seeds, success, steps)"
    );
}

/// Each PVR's encode in two shard items, each run's evaluation in two
/// one-episode items.
const SPLIT: &str = "[encode]\nshards = 2\n[evaluate]\nepisodes = 2\nepisodes_per_item = 1\n";

#[test]
fn the_ray_executor_writes_what_the_local_one_writes_and_split_items_what_whole_ones_do() {
    let root = scratch("ray-same-outputs");
    let pvrs = format!("{PIXELS}[[pvr]]\nid = \"pixels16\"\n");
    let (local, split, ray) = (root.join("local"), root.join("split"), root.join("ray"));
    let augmentations = "\"none\", \"te\"";
    small_study(
        &local,
        &pvrs,
        augmentations,
        (2, 100),
        "[evaluate]\nepisodes = 2\n",
    );
    small_study(&split, &pvrs, augmentations, (2, 100), SPLIT);
    small_study(&ray, &pvrs, augmentations, (2, 100), SPLIT);
    ok(study_run(&local, &[]));
    ok(study_run(&split, &[]));
    let output = ok(study_run(&ray, &RAY));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("ray: 1 node(s), 2 CPUs"), "{stderr}");
    same_outputs(&local, &split);
    same_outputs(&local, &ray);

    // Under Ray the items ran as they were split: a task per shard and per
    // range, each range's rows in a log of its own.
    for shard in ["shard-1-of-2", "shard-2-of-2"] {
        assert!(ray
            .join(format!("out/logs/ray/encode/pixels/{shard}.log"))
            .is_file());
    }
    let range_log = "out/eval/logs/pixels/drawer-open/te/seed1.from-1.jsonl";
    assert!(ray.join(range_log).is_file(), "{range_log}");
    // The local executor joins a run's ranges into one call, as one item would.
    assert!(!split.join(range_log).exists());
    // Each item's output is kept, and the driver's status says every item is done.
    assert!(ray
        .join("out/logs/ray/train/pixels/drawer-open/te/seed1.log")
        .is_file());
    let status = std::fs::read_to_string(ray.join("out/.ray-run.json")).unwrap();
    assert!(
        !status.contains("\"left\"") && status.contains("\"done\""),
        "{status}"
    );
}

/// (pid, parent pid) of each `pvrkit study run ... --item ID` running.
fn item_processes(id: &str) -> Vec<(u32, u32)> {
    let mut found = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(cmdline) = std::fs::read(entry.path().join("cmdline")) else {
            continue;
        };
        let args: Vec<String> = cmdline
            .split(|&b| b == 0)
            .map(|a| String::from_utf8_lossy(a).into_owned())
            .collect();
        if args.iter().any(|a| a == "--item") && args.iter().any(|a| a == id) {
            let stat = std::fs::read_to_string(entry.path().join("stat")).unwrap_or_default();
            // pid (comm) state ppid ...: the parent is the second field after the ')'.
            if let Some(ppid) = stat
                .rsplit_once(')')
                .and_then(|(_, rest)| rest.split_whitespace().nth(1))
                .and_then(|p| p.parse().ok())
            {
                found.push((pid, ppid));
            }
        }
    }
    found
}

fn wait_for(what: &str, mut done: impl FnMut() -> bool) {
    let started = Instant::now();
    while !done() {
        assert!(
            started.elapsed() < Duration::from_secs(300),
            "waited 5 minutes for {what}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn items_whose_worker_or_pvrkit_is_killed_are_retried_and_finish() {
    let dir = scratch("ray-killed");
    small_study(&dir, PIXELS, "\"none\"", (2, 1500), WHOLE);
    let study = pvrkit()
        .current_dir(&dir)
        .args(["study", "run", "study.toml"])
        .args(RAY)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Seed 0: kill the Ray worker running it (its pvrkit must die with it).
    // Seed 1: kill the item's pvrkit itself.
    let (seed0, seed1) = (
        "train/pixels/drawer-open/none/seed0",
        "train/pixels/drawer-open/none/seed1",
    );
    wait_for("both training items", || {
        item_processes(seed0).len() == 1 && item_processes(seed1).len() == 1
    });
    std::thread::sleep(Duration::from_secs(2));
    let (pvrkit0, worker0) = item_processes(seed0)[0];
    let (pvrkit1, _) = item_processes(seed1)[0];
    let kill = |pid: u32| {
        assert!(std::process::Command::new("kill")
            .args(["-9", &pid.to_string()])
            .status()
            .unwrap()
            .success())
    };
    kill(worker0);
    kill(pvrkit1);
    // The orphaned pvrkit of the killed worker does not live on.
    wait_for("the killed worker's pvrkit to die", || {
        !Path::new(&format!("/proc/{pvrkit0}")).exists()
            || std::fs::read_to_string(format!("/proc/{pvrkit0}/stat"))
                .is_ok_and(|s| s.contains(") Z "))
    });

    let output = study.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "{stderr}");
    for (id, seed) in [(seed0, 0), (seed1, 1)] {
        let run = dir.join(format!("out/runs/pixels/drawer-open/none/seed{seed}"));
        assert!(run.join("weights.safetensors").is_file(), "{id}");
        let log = std::fs::read_to_string(dir.join(format!("out/logs/ray/{id}.log"))).unwrap();
        assert_eq!(
            log.matches("[ray task] ").count(),
            2,
            "{id} ran twice:\n{log}"
        );
    }
    assert!(item_processes(seed0).is_empty() && item_processes(seed1).is_empty());
    let locks: Vec<PathBuf> = files(&dir.join("out"))
        .into_iter()
        .filter(|f| f.to_string_lossy().ends_with(".lock"))
        .collect();
    assert!(locks.is_empty(), "locks left: {locks:?}");

    // The retried seed's policy is the one an uninterrupted training makes.
    let alone = dir.join("alone");
    let cache = std::fs::read_dir(dir.join("out/cache"))
        .unwrap()
        .flatten()
        .find(|e| e.file_name().to_string_lossy().starts_with("pixels-"))
        .unwrap()
        .path();
    common::run_ok(
        pvrkit()
            .args([
                "train",
                "--task",
                "drawer-open",
                "--steps",
                "1500",
                "--batch",
                "32",
            ])
            .args(["--lr", "1e-4", "--seeds", "0", "--cache"])
            .arg(&cache)
            .arg("--out")
            .arg(&alone),
    );
    assert!(
        std::fs::read(alone.join("pixels/drawer-open/none/seed0/weights.safetensors")).unwrap()
            == std::fs::read(
                dir.join("out/runs/pixels/drawer-open/none/seed0/weights.safetensors")
            )
            .unwrap(),
        "the retried run differs from an uninterrupted one"
    );
}

#[test]
fn a_failing_item_is_reported_and_the_others_finish() {
    let dir = scratch("ray-failing-item");
    // MAE's weights file is not a checkpoint: its encode fails, every time.
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("not-a-checkpoint.pth"), b"these are not weights").unwrap();
    let pvrs =
        format!("{PIXELS}[[pvr]]\nid = \"mae-vitb16\"\nweights = \"not-a-checkpoint.pth\"\n");
    small_study(&dir, &pvrs, "\"none\"", (1, 100), WHOLE);
    let output = study_run(&dir, &RAY);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success(), "{stderr}");
    assert!(
        stderr.contains("FAILED: encode/mae-vitb16") && stderr.contains("not-a-checkpoint.pth"),
        "{stderr}"
    );
    assert!(
        stderr.contains(
            "train/mae-vitb16/drawer-open/none/seed0: not run, it needs encode/mae-vitb16"
        ),
        "{stderr}"
    );
    // Everything of pixels finished; the encode ran once (a bad input is not retried).
    for file in [
        "runs/pixels/drawer-open/none/seed0/weights.safetensors",
        "metrics/pixels.json",
        "probe/pixels.json",
    ] {
        assert!(dir.join("out").join(file).is_file(), "{file}");
    }
    assert!(dir
        .join("out/eval/logs/pixels/drawer-open/none/seed0.jsonl")
        .is_file());
    let log = std::fs::read_to_string(dir.join("out/logs/ray/encode/mae-vitb16.log")).unwrap();
    assert_eq!(log.matches("[ray task] ").count(), 1, "{log}");
}

#[test]
fn an_unreachable_cluster_is_a_clear_error_within_seconds() {
    let dir = scratch("ray-unreachable");
    small_study(&dir, PIXELS, "\"none\"", (1, 100), WHOLE);
    let started = Instant::now();
    let output = study_run(&dir, &["--executor", "ray", "--address", "127.0.0.1:9"]);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success());
    assert!(
        stderr.contains("cannot reach the Ray cluster at 127.0.0.1:9"),
        "{stderr}"
    );
    assert!(
        started.elapsed() < Duration::from_secs(60),
        "{:?}",
        started.elapsed()
    );
}
