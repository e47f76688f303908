//! `pvrkit study` end to end on the demo study at its smallest setting
//! (studies/demo.toml with the tiny archive's sizes and a few training
//! steps): interrupted in the middle of training, resumed, finished, with
//! nothing that was finished done again.

mod common;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime};

use common::{pvrkit, run_ok, scratch, tiny_archive};

/// studies/demo.toml, shrunk: the tiny archive's 64×64 frames and episode
/// counts (so the already-recorded tiny archive is complete for it), a
/// hundred training steps, one evaluation episode per run.
fn smallest_demo(out: &Path) -> PathBuf {
    let mut text =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("studies/demo.toml"))
            .expect("studies/demo.toml");
    for (from, to) in [
        (
            // Beside the file, by a relative path: the directory moves as one.
            "out = \"../out/demo\"",
            format!(
                "out = {:?}",
                out.file_name().unwrap().to_string_lossy().into_owned()
            ),
        ),
        ("train_episodes = 3", "train_episodes = 2".into()),
        ("test_episodes = 2", "test_episodes = 1".into()),
        ("image_size = 128", "image_size = 64".into()),
        ("steps = 1000             #", "steps = 100 #".into()),
        ("steps = 1000\n", "steps = 100\n".into()),
        ("steps = 300              #", "steps = 50 #".into()),
        ("episodes = 2 ", "episodes = 1 ".into()),
    ] {
        assert!(
            text.contains(from),
            "studies/demo.toml no longer has `{from}`"
        );
        text = text.replace(from, &to);
    }
    let file = out.with_extension("toml");
    std::fs::write(&file, text).unwrap();
    file
}

/// Every run.json under `runs`, with its modification time, sorted.
fn finished_runs(runs: &Path) -> Vec<(PathBuf, SystemTime)> {
    common::files(runs)
        .into_iter()
        .filter(|path| path.file_name().is_some_and(|n| n == "run.json"))
        .map(|path| {
            let path = runs.join(path);
            let modified = std::fs::metadata(&path).unwrap().modified().unwrap();
            (path, modified)
        })
        .collect()
}

/// The progress and state columns of a `study status` row.
fn row(status: &str, stage: &str, item: &str) -> (String, String) {
    status
        .lines()
        .filter_map(|line| {
            let cells: Vec<&str> = line.split('|').map(str::trim).collect();
            (cells.len() == 6 && cells[1] == stage && cells[2] == item)
                .then(|| (cells[3].to_string(), cells[4].to_string()))
        })
        .next()
        .unwrap_or_else(|| panic!("no {stage} {item} row in\n{status}"))
}

fn status(study: &Path) -> String {
    let output = run_ok(pvrkit().args(["study", "status"]).arg(study));
    String::from_utf8_lossy(&output.stdout).into_owned()
}

#[test]
fn an_interrupted_study_resumes_and_finishes_without_redoing_finished_cells() {
    let dir = scratch("study-demo-smallest");
    let out = dir.join("demo");
    let study = smallest_demo(&out);
    common::copy_dir(tiny_archive(), &out.join("archive"));

    // Start the study and kill it once training has finished some cells.
    let mut child = pvrkit()
        .args(["study", "run", "--workers", "2"])
        .arg(&study)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let started = Instant::now();
    while finished_runs(&out.join("runs")).is_empty() {
        assert!(
            child.try_wait().unwrap().is_none(),
            "the study ended before training"
        );
        assert!(
            started.elapsed() < Duration::from_secs(600),
            "no run finished in 10 minutes"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let before = finished_runs(&out.join("runs"));
    assert!(
        !before.is_empty() && before.len() < 40,
        "{} runs",
        before.len()
    );

    let midway = status(&study);
    assert!(midway.contains("not running"), "{midway}");
    let pixels_runs = before
        .iter()
        .filter(|(path, _)| path.to_string_lossy().contains("/runs/pixels/"))
        .count();
    assert_eq!(
        row(&midway, "train", "pixels"),
        (format!("{pixels_runs}/12 runs"), "left".into())
    );
    assert_eq!(
        row(&midway, "record", "archive"),
        ("6/6 episodes".into(), "done".into())
    );
    assert_eq!(
        row(&midway, "evaluate", "pixels"),
        ("0/12 episodes".into(), "left".into())
    );

    // The same command resumes (taking over the dead run's lock) and finishes.
    let output = run_ok(
        pvrkit()
            .args(["study", "run", "--workers", "2"])
            .arg(&study),
    );
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("taking it over"),
        "the stale lock is reported:\n{stderr}"
    );
    let after = finished_runs(&out.join("runs"));
    assert_eq!(
        after.len(),
        3 * 2 * 3 * 2 + 2 + 2,
        "every (PVR, task, augmentation, seed) of the MLP, the two multi-task transformers and \
         the two chunked MLPs"
    );
    for (path, modified) in &before {
        let now = after
            .iter()
            .find(|(p, _)| p == path)
            .expect("still there")
            .1;
        assert_eq!(&now, modified, "{} was trained again", path.display());
    }

    let done = status(&study);
    assert!(done.trim_end().ends_with("finished"), "{done}");
    assert!(!done.contains("| left"), "{done}");
    for file in [
        "metrics/pixels.json",
        "probe/random-resnet18.json",
        "eval/episodes.parquet",
        "eval/summary.md",
        "report/report.md",
        "report/report.html",
        "inspect/drawer-open-test-1000000.rrd",
        "study.json",
    ] {
        assert!(out.join(file).is_file(), "{file} missing");
    }
    // One log per run (eval/logs/<pvr>/<task>/<augmentation>/seed<k>.jsonl), none shared.
    assert!(!out.join("eval/episodes.jsonl").exists());
    let log: String = pvrkit::evaluate::episodes::log_files(&out.join("eval"))
        .iter()
        .map(|log| std::fs::read_to_string(log).unwrap())
        .collect();
    assert_eq!(
        log.lines().count(),
        36 + 2 * 2 + 2 * 2,
        "one episode per run, a multi-task one's (CT, chunked MLP) on each of its two tasks"
    );
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(stdout.contains("report/report.html"), "{stdout}");

    // A lock that a run killed between an output's last write and its unlock left:
    // no item takes it over (each is skipped), so the next run removes it.
    let leftover =
        pvrkit::evaluate::episodes::log_files(&out.join("eval"))[0].with_extension("jsonl.lock");
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap();
    std::fs::write(
        &leftover,
        format!("pid=4000000000 host={} started=0\n", host.trim()),
    )
    .unwrap();

    // Run once more: everything is up to date, nothing is trained or rolled out.
    let output = run_ok(pvrkit().args(["study", "run"]).arg(&study));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        !leftover.exists() && stderr.contains(&format!("note: removed {}", leftover.display())),
        "the dead run's lock on a finished log:\n{stderr}"
    );
    for skipped in [
        "record archive: 2 items up to date, skipped",
        "train pixels: 12 items up to date, skipped",
        "evaluate random-resnet18: 16 items up to date, skipped",
        "evaluate tables: up to date, skipped",
        "report report.md: up to date, skipped",
    ] {
        assert!(
            stderr.contains(skipped),
            "{skipped:?} missing from\n{stderr}"
        );
    }
    assert!(stderr.contains("0 item(s) ran"), "{stderr}");
    assert!(
        stderr.contains("metrics pixels: 3 items up to date, skipped")
            && stderr.contains("metrics te-alone: up to date, skipped"),
        "the features, with FLARE and with TE; TE alone once:\n{stderr}"
    );
    let report = std::fs::read_to_string(out.join("report/report.md")).unwrap();
    assert!(
        report.contains("Entanglement with the augmentations (§V-B)")
            && report.contains("| PVR+FLARE | pixels"),
        "{report}"
    );
    // Table II's cells, with the padding of its columns squeezed out.
    let squeezed: String = report
        .split(' ')
        .filter(|word| !word.is_empty())
        .collect::<Vec<_>>()
        .join(" ");
    assert!(
        report.contains("## Causal transformer (Table II)")
            && squeezed.contains("| random-resnet18 | CT + TE (receding) |")
            && squeezed.contains("| random-resnet18 | Chunked MLP + TE (receding) |")
            && report.contains("the runs of 2 policy types"),
        "{report}"
    );
    assert_eq!(finished_runs(&out.join("runs")), after);

    relocated_study_works_at_its_new_path(&dir, &study);
}

/// `cp -a` (or `rsync -a`): the files and their modification times, which the
/// done-checks compare.
fn copy_keeping_times(from: &Path, to: &Path) {
    common::copy_dir(from, to);
    for file in common::files(from) {
        let modified = std::fs::metadata(from.join(&file))
            .unwrap()
            .modified()
            .unwrap();
        std::fs::File::options()
            .write(true)
            .open(to.join(&file))
            .unwrap()
            .set_modified(modified)
            .unwrap();
    }
}

/// The finished study's directory (file, archive, caches, runs, evaluations)
/// copied to another path, the original gone: status, a run with nothing to
/// do, one more evaluation and the report work there; then its caches are
/// mounted at another root through `[cache] root`, and an evaluation log lost
/// is made again from there.
fn relocated_study_works_at_its_new_path(dir: &Path, study: &Path) {
    let text =
        std::fs::read_to_string(dir.join("demo/runs/pixels/drawer-open/none/seed0/run.json"))
            .unwrap();
    assert!(
        text.contains("\"dir\": \"../../../../../cache/pixels-"),
        "run.json names its cache relative to itself:\n{text}"
    );
    let moved = scratch("study-demo-smallest-moved").join("elsewhere");
    copy_keeping_times(dir, &moved);
    std::fs::remove_dir_all(dir).unwrap();
    let study = moved.join(study.file_name().unwrap());
    let out = moved.join("demo");

    assert!(status(&study).trim_end().ends_with("finished"));
    let output = run_ok(pvrkit().args(["study", "run"]).arg(&study));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("0 item(s) ran"), "nothing to do:\n{stderr}");
    let run = out.join("runs/pixels/drawer-open/none/seed0");
    let more = out.join("eval-more");
    run_ok(
        pvrkit()
            .args(["evaluate", "--episodes", "2", "--workers", "1", "--runs"])
            .arg(&run)
            .arg("--out")
            .arg(&more),
    );
    let rows = pvrkit::evaluate::episodes::read_logs(&more).unwrap();
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[0].run, "../runs/pixels/drawer-open/none/seed0");
    run_ok(
        pvrkit()
            .arg("report")
            .arg(&out)
            .arg("--out")
            .arg(out.join("report-moved")),
    );
    let report = std::fs::read_to_string(out.join("report-moved/report.md")).unwrap();
    assert!(report.contains("| PVR+FLARE | pixels"), "{report}");

    // The caches mounted elsewhere: run.json's relative path and its hint
    // both miss them; the study's [cache] root finds them.
    let store = moved.join("store");
    std::fs::rename(out.join("cache"), &store).unwrap();
    let text = std::fs::read_to_string(&study).unwrap().replacen(
        "[[pvr]]",
        "[cache]\nroot = \"store\"\n\n[[pvr]]",
        1,
    );
    std::fs::write(&study, text).unwrap();
    let log = out.join("eval/logs/pixels/drawer-open/none/seed0.jsonl");
    std::fs::remove_file(&log).unwrap();
    let output = run_ok(
        pvrkit()
            .args(["study", "run", "--until", "evaluate"])
            .arg(&study),
    );
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("encode pixels: up to date, skipped")
            && stderr.contains("train pixels: 12 items up to date, skipped"),
        "the caches found at their new root:\n{stderr}"
    );
    let rows = pvrkit::evaluate::episodes::read_log(&log).unwrap();
    assert_eq!(
        rows.len(),
        1,
        "the lost log made again from the mounted cache"
    );
}

#[test]
fn a_study_with_five_mistakes_lists_all_five_and_records_nothing() {
    let dir = scratch("study-five-mistakes");
    std::fs::write(dir.join("a-file"), "").unwrap();
    let file = dir.join("five.toml");
    std::fs::write(
        &file,
        r#"
[study]
name = "five"
out = "a-file/out"
[archive]
tasks = ["drawer-open", "drawer-opn"]
[[pvr]]
id = "pixels"
[[pvr]]
id = "r3m-resnet5"
[[pvr]]
id = "r3m-resnet50"
weights = "weights/missing.pth"
[train]
augmentations = ["none"]
[evaluate]
episodes = 2000000
"#,
    )
    .unwrap();
    let mistakes = [
        "[archive] tasks: unknown task drawer-opn in suite metaworld; valid tasks: assembly,",
        "[[pvr]] r3m-resnet5: unknown PVR id \"r3m-resnet5\"",
        "[[pvr]] r3m-resnet50: ",
        "[evaluate] episodes = 2000000: at most 1000000",
        "[study] out ",
    ];
    let check = pvrkit()
        .args(["study", "check"])
        .arg(&file)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&check.stdout);
    assert_eq!(check.status.code(), Some(3), "{stdout}");
    assert!(stdout.contains("5 problem(s)"), "{stdout}");
    for mistake in mistakes {
        assert!(
            stdout
                .lines()
                .any(|line| line.starts_with(&format!("  - {mistake}"))),
            "{mistake:?} missing from\n{stdout}"
        );
    }
    assert!(stdout.contains("weights/missing.pth"), "{stdout}");
    assert!(stdout.contains("a-file is not a directory"), "{stdout}");

    let run = pvrkit().args(["study", "run"]).arg(&file).output().unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("five.toml: 5 problems:") && stderr.contains("nothing was run"),
        "{stderr}"
    );
    for mistake in mistakes {
        assert!(
            stderr.contains(mistake),
            "{mistake:?} missing from\n{stderr}"
        );
    }
    let mut left: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|entry| entry.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    left.sort();
    assert_eq!(left, ["a-file", "five.toml"], "nothing recorded or made");
}

#[test]
fn a_study_file_with_a_mistake_is_refused_naming_it() {
    let dir = scratch("study-bad");
    let file = dir.join("bad.toml");
    std::fs::write(
        &file,
        "[study]\nname = \"bad\"\n[archive]\ntasks = []\n[[pvr]]\nid = \"pixels\"\n",
    )
    .unwrap();
    let output = pvrkit().args(["study", "run"]).arg(&file).output().unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("bad.toml") && stderr.contains("tasks is empty"),
        "{stderr}"
    );
}

/// The README's paragraph on the demo quotes studies/demo.toml's numbers.
#[test]
fn the_readme_describes_the_demo_study_as_it_is() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let study: toml::Table = std::fs::read_to_string(root.join("studies/demo.toml"))
        .unwrap()
        .parse()
        .unwrap();
    let readme = std::fs::read_to_string(root.join("README.md")).unwrap();
    let number = |table: &str, key: &str| study[table][key].as_integer().unwrap();
    let archive = &study["archive"];
    let tasks = archive["tasks"].as_array().unwrap().len();
    let size = number("archive", "image_size");
    let pvrs = study["pvr"].as_array().unwrap().len();
    // The [[policy]] entries: the paper's MLP, one per task; then multi-task
    // policies, one per PVR, augmentation and seed.
    let entries = study["policy"].as_array().unwrap();
    let mlp = &entries[0];
    assert_eq!(mlp["kind"].as_str(), Some("mlp"));
    let entry_number = |key: &str| mlp[key].as_integer().unwrap();
    let augmentations = mlp["augmentations"].as_array().unwrap().len();
    let multi_task_runs: usize = entries[1..]
        .iter()
        .map(|entry| {
            assert_eq!(entry["multi_task"].as_bool(), Some(true));
            entry["pvrs"].as_array().unwrap().len()
                * entry["augmentations"].as_array().unwrap().len()
                * entry["seeds"].as_integer().unwrap() as usize
        })
        .sum();
    let runs = pvrs * augmentations * entry_number("seeds") as usize * tasks + multi_task_runs;
    for quoted in [
        format!(
            "{tasks}\ntasks, {} train + {} test episodes, {size}×{size}",
            number("archive", "train_episodes"),
            number("archive", "test_episodes")
        ),
        format!(
            "({} seeds × {} steps)",
            entry_number("seeds"),
            entry_number("steps")
        ),
        format!("evaluates all {runs} policies"),
    ] {
        assert!(
            readme.contains(&quoted),
            "README.md no longer says {quoted:?} of studies/demo.toml"
        );
    }
}

/// `study status --items` on the paper's main study, before any checkpoint is
/// in place: the training items of Table I's 14 PVRs × 3 augmentations, no
/// video PVR, and one note on the missing checkpoints.
#[test]
fn the_paper_study_lists_its_design_before_its_checkpoints_are_in_place() {
    let study = Path::new(env!("CARGO_MANIFEST_DIR")).join("studies/paper.toml");
    let output = run_ok(
        pvrkit()
            .env_remove("PVRKIT_WEIGHTS")
            .args(["study", "status", "--items"])
            .arg(&study),
    );
    let stdout = String::from_utf8_lossy(&output.stdout);
    let trains: Vec<Vec<&str>> = stdout
        .lines()
        .filter_map(|line| line.strip_prefix("| train/"))
        .map(|id| id.split(' ').next().unwrap().split('/').collect())
        .collect();
    assert_eq!(trains.len(), 14 * 10 * 3 * 5, "{stdout}");
    let count = |column: usize, value: &str| trains.iter().filter(|t| t[column] == value).count();
    for augmentation in ["none", "flare", "te"] {
        assert_eq!(count(2, augmentation), 14 * 10 * 5);
    }
    for video in ["timesformer-k400", "videomae-k400", "vivit-k400"] {
        assert!(!stdout.contains(video), "{video} in\n{stdout}");
    }
    assert!(
        stdout.contains("note: no checkpoint found for clip-vitb16, densecl-resnet50,"),
        "{stdout}"
    );
}
