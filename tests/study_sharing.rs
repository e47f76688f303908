//! Record once, reuse many: studies that share an archive (`[archive] path`)
//! and a cache store (`[cache] root`). The real binary on copies of the tiny
//! archive; only the missing-task case records (one task, three episodes).

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::SystemTime;

use common::{copy_dir, pvrkit, run_ok, scratch, tiny_archive};

/// A small study over the shared archive and store under `dir/shared`.
fn study(dir: &Path, name: &str, tasks: &[&str], pvrs: &[&str], archive_extra: &str) -> PathBuf {
    let tasks: Vec<String> = tasks.iter().map(|t| format!("{t:?}")).collect();
    let pvrs: String = pvrs
        .iter()
        .map(|p| format!("[[pvr]]\nid = {p:?}\n"))
        .collect();
    let text = format!(
        "[study]\nname = {name:?}\n\
         [archive]\npath = \"shared/archive\"\ntasks = [{}]\ntrain_episodes = 2\ntest_episodes = 1\n\
         image_size = 64\nrender = \"fast\"\n{archive_extra}\n\
         [cache]\nroot = \"shared/caches\"\n{pvrs}\
         [train]\naugmentations = [\"none\"]\nseeds = 1\nsteps = 50\n\
         [probe]\nseeds = 1\nsteps = 50\n",
        tasks.join(", ")
    );
    let file = dir.join(format!("{name}.toml"));
    std::fs::write(&file, text).unwrap();
    file
}

/// Every file under `dir` but the use records, with its modification time.
fn files(dir: &Path) -> BTreeMap<PathBuf, SystemTime> {
    let mut found = BTreeMap::new();
    let mut pending = vec![dir.to_path_buf()];
    while let Some(dir) = pending.pop() {
        for entry in std::fs::read_dir(&dir).unwrap().flatten() {
            let path = entry.path();
            if path.ends_with("_uses") {
                continue;
            }
            if path.is_dir() {
                pending.push(path);
            } else {
                found.insert(path, entry.metadata().unwrap().modified().unwrap());
            }
        }
    }
    found
}

fn stderr_of(study: &Path, until: &str) -> String {
    let output = run_ok(pvrkit().args(["study", "run", "--until", until]).arg(study));
    String::from_utf8_lossy(&output.stderr).into_owned()
}

fn status(study: &Path) -> String {
    let output = run_ok(pvrkit().args(["study", "status"]).arg(study));
    String::from_utf8_lossy(&output.stdout).into_owned()
}

fn failure(study: &Path) -> String {
    let output = pvrkit()
        .args(["study", "run", "--until", "record"])
        .arg(study)
        .output()
        .unwrap();
    assert!(!output.status.success(), "{study:?} should fail");
    String::from_utf8_lossy(&output.stderr).into_owned()
}

#[test]
fn a_second_study_reuses_the_archive_and_caches_and_gc_keeps_what_studies_use() {
    let dir = scratch("sharing-reuse");
    copy_dir(tiny_archive(), &dir.join("shared/archive"));
    let tasks = ["drawer-open", "button-press-wall"];
    let first = study(&dir, "first", &tasks, &["pixels", "random-resnet18"], "");
    stderr_of(&first, "train");
    let before = files(&dir.join("shared"));

    // A subset of the tasks, one of the PVRs, another augmentation.
    let second = study(
        &dir,
        "second",
        &["drawer-open"],
        &["pixels"],
        "record = false",
    )
    .to_string_lossy()
    .into_owned();
    let text = std::fs::read_to_string(&second)
        .unwrap()
        .replace("[\"none\"]", "[\"none\", \"te\"]");
    std::fs::write(&second, text).unwrap();
    let second = PathBuf::from(second);
    let stderr = stderr_of(&second, "train");
    for skipped in [
        "record archive: up to date, skipped",
        "encode pixels: up to date, skipped",
    ] {
        assert!(
            stderr.contains(skipped),
            "{skipped:?} missing from\n{stderr}"
        );
    }
    assert_eq!(
        files(&dir.join("shared")),
        before,
        "nothing recorded or encoded again"
    );
    let shown = status(&second);
    let state = |stage: &str, item: &str| {
        shown
            .lines()
            .map(|line| line.split('|').map(str::trim).collect::<Vec<_>>())
            .find(|cells| cells.len() == 6 && cells[1] == stage && cells[2] == item)
            .map(|cells| cells[4].to_string())
    };
    assert_eq!(
        state("record", "archive").as_deref(),
        Some("reused"),
        "{shown}"
    );
    assert_eq!(
        state("encode", "pixels").as_deref(),
        Some("reused"),
        "{shown}"
    );
    assert_eq!(state("train", "pixels").as_deref(), Some("done"), "{shown}");
    assert_eq!(
        state("metrics", "pixels").as_deref(),
        Some("done"),
        "{shown}"
    );
    // Same cache, seed and settings: the same weights, byte for byte.
    let weights = |study: &str| {
        std::fs::read(dir.join(format!(
            "out/{study}/runs/pixels/drawer-open/none/seed0/weights.safetensors"
        )))
        .unwrap()
    };
    assert_eq!(weights("first"), weights("second"));
    assert!(dir
        .join("out/second/runs/pixels/drawer-open/te/seed0/run.json")
        .is_file());

    let caches = dir.join("shared/caches");
    let listing = run_ok(pvrkit().args(["cache", "ls"]).arg(&caches));
    let listing = String::from_utf8_lossy(&listing.stdout);
    assert!(listing.contains("2 cache(s)"), "{listing}");
    let pixels_row = listing.lines().find(|l| l.contains("| pixels-")).unwrap();
    assert!(pixels_row.contains("first, second"), "{listing}");

    // Dry run: lists the random-resnet18 cache, which only `first` uses, and changes nothing.
    let all = files(&caches);
    let dry = run_ok(
        pvrkit()
            .args(["cache", "gc"])
            .arg(&caches)
            .arg("--keep-used-by")
            .arg(&second),
    );
    let dry = String::from_utf8_lossy(&dry.stdout);
    assert!(
        dry.contains("would remove")
            && dry.contains("random-resnet18-")
            && !dry.contains("pixels-"),
        "{dry}"
    );
    assert_eq!(files(&caches), all);
    let keep_both = run_ok(
        pvrkit()
            .args(["cache", "gc"])
            .arg(&caches)
            .arg("--keep-used-by")
            .args([&first, &second])
            .arg("--delete"),
    );
    assert!(String::from_utf8_lossy(&keep_both.stdout).contains("nothing to remove"));
    run_ok(
        pvrkit()
            .args(["cache", "gc"])
            .arg(&caches)
            .arg("--keep-used-by")
            .arg(&second)
            .arg("--delete"),
    );
    let names: Vec<String> = std::fs::read_dir(&caches)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names.len(), 1, "{names:?}");
    assert!(names[0].starts_with("pixels-"), "{names:?}");
}

#[test]
fn an_archive_recorded_otherwise_is_refused_with_every_difference() {
    let dir = scratch("sharing-other-settings");
    copy_dir(tiny_archive(), &dir.join("shared/archive"));
    let file = study(&dir, "bigger", &["drawer-open"], &["pixels"], "");
    let text = std::fs::read_to_string(&file).unwrap().replace(
        "image_size = 64\nrender = \"fast\"",
        "image_size = 128\nrender = \"default\"",
    );
    std::fs::write(&file, text).unwrap();
    let stderr = failure(&file);
    assert!(
        stderr.contains("recorded with other settings")
            && stderr.contains("image size 64x64 (asked: 128x128)")
            && stderr.contains("render fast (asked: default)"),
        "{stderr}"
    );
}

#[test]
fn a_task_the_archive_lacks_is_recorded_into_it_unless_record_is_false() {
    let dir = scratch("sharing-missing-task");
    copy_dir(tiny_archive(), &dir.join("shared/archive"));
    let archive = dir.join("shared/archive");
    let before = files(&archive);
    let tasks = ["drawer-open", "reach"];
    let refused = study(&dir, "refused", &tasks, &["pixels"], "record = false");
    let stderr = failure(&refused);
    assert!(
        stderr.contains("lacks episodes of reach (0 of 3 episodes)")
            && stderr.contains("record = false"),
        "{stderr}"
    );

    let extends = study(&dir, "extends", &tasks, &["pixels"], "");
    stderr_of(&extends, "record");
    let after = files(&archive);
    for (path, modified) in &before {
        assert_eq!(
            after.get(path),
            Some(modified),
            "{} was touched",
            path.display()
        );
    }
    let added: Vec<String> = after
        .keys()
        .filter(|path| !before.contains_key(*path))
        .map(|path| path.strip_prefix(&archive).unwrap().display().to_string())
        .collect();
    assert!(
        added
            .iter()
            .all(|p| p.starts_with("reach/") || p == "_archive.json"),
        "{added:?}"
    );
    let episodes = added.iter().filter(|p| p.ends_with(".mcap")).count();
    assert!(
        episodes >= 3,
        "2 train (failed seeds may add more) + 1 test: {added:?}"
    );
}

#[test]
fn two_studies_encoding_into_one_store_at_once_take_turns() {
    let dir = scratch("sharing-concurrent");
    copy_dir(tiny_archive(), &dir.join("shared/archive"));
    let tasks = ["drawer-open", "button-press-wall"];
    let one = study(&dir, "one", &tasks, &["random-resnet18"], "");
    let two = study(&dir, "two", &tasks, &["random-resnet18"], "");
    let spawn = |file: &Path| {
        pvrkit()
            .args(["study", "run", "--until", "encode"])
            .arg(file)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap()
    };
    let (a, b) = (spawn(&one), spawn(&two));
    let mut encoded = 0;
    for child in [a, b] {
        let output = child.wait_with_output().unwrap();
        let stdout = String::from_utf8_lossy(&output.stdout);
        assert!(
            output.status.success(),
            "{stdout}\n{}",
            String::from_utf8_lossy(&output.stderr)
        );
        encoded += stdout
            .split("encoded ")
            .nth(1)
            .and_then(|rest| rest.split(' ').next())
            .and_then(|n| n.parse::<usize>().ok())
            .unwrap_or(0);
    }
    assert_eq!(encoded, 6, "every episode encoded once, by one of the two");
    let caches: Vec<PathBuf> = std::fs::read_dir(dir.join("shared/caches"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(caches.len(), 1, "{caches:?}");
    let info = run_ok(pvrkit().args(["cache", "info"]).arg(&caches[0]));
    assert!(String::from_utf8_lossy(&info.stdout).contains("| total"));
}
