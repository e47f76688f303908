//! Writing a feature cache when things go wrong (docs/RELIABILITY.md): two
//! writers at once (one is refused with an error naming the lock and its
//! holder, or finds the other's work done; the cache never holds output of
//! both), and a disk that fills up mid-run (injected at the write layer).

mod common;

use std::path::Path;
use std::process::{Child, Command, Output, Stdio};

use common::{pixels_cache, pvrkit, scratch, tiny_archive};
use pvrkit::atomic::DISK_FULL_AFTER_ENV;
use pvrkit::cache::{read_episode_file, Cache, LOCK_FILE};

fn encode_command(cache: &Path, pvr: &str) -> Command {
    let mut command = pvrkit();
    command
        .arg("encode")
        .arg("--archive")
        .arg(tiny_archive())
        .args(["--pvr", pvr, "--cache"])
        .arg(cache)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    command
}

fn finish(child: Child) -> Output {
    child.wait_with_output().expect("encode runs")
}

fn stderr(output: &Output) -> String {
    String::from_utf8_lossy(&output.stderr).into_owned()
}

/// The names in `dir`, sorted.
fn names(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .expect("cache dir")
        .map(|entry| entry.expect("entry").file_name().to_string_lossy().into())
        .collect();
    names.sort();
    names
}

/// Every episode file of `cache` holds features of the manifest's key.
fn assert_one_key(cache: &Path) {
    let cache = Cache::open(cache).expect("the cache opens");
    let stored = cache.stored().expect("the files list");
    assert!(!stored.is_empty());
    for episode in stored {
        let rows = read_episode_file(&episode.path).expect("the file reads");
        assert_eq!(
            rows.dim,
            cache.manifest.feature_dim,
            "{} holds features of another PVR than {}",
            episode.path.display(),
            cache.manifest.key.pvr
        );
    }
}

#[test]
fn an_encode_into_a_cache_another_process_writes_is_refused_and_writes_nothing() {
    let cache = scratch("writers-locked").join("cache");
    std::fs::create_dir_all(&cache).unwrap();
    // This test process is the live holder.
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap();
    let holder = format!(
        "pid={} host={} started=0\n",
        std::process::id(),
        host.trim()
    );
    std::fs::write(cache.join(LOCK_FILE), &holder).unwrap();

    let output = encode_command(&cache, "pixels").output().unwrap();
    assert!(!output.status.success());
    let error = stderr(&output);
    assert!(
        error.contains(&format!(
            "{}: locked by another writer",
            cache.join(LOCK_FILE).display()
        )) && error.contains(&format!("pid={}", std::process::id())),
        "{error}"
    );
    // Not even the manifest: the holder may be filling the cache with another key.
    assert_eq!(names(&cache), [LOCK_FILE]);
    assert_eq!(
        std::fs::read_to_string(cache.join(LOCK_FILE)).unwrap(),
        holder
    );
}

#[test]
fn two_encodes_of_different_pvrs_at_once_leave_one_pvr_in_the_cache() {
    tiny_archive();
    for round in 0..3 {
        let cache = scratch(&format!("writers-two-pvrs-{round}")).join("cache");
        let first = encode_command(&cache, "pixels").spawn().unwrap();
        let second = encode_command(&cache, "pixels16").spawn().unwrap();
        let outputs = [finish(first), finish(second)];
        let succeeded: Vec<&Output> = outputs.iter().filter(|o| o.status.success()).collect();
        assert_eq!(succeeded.len(), 1, "round {round}: exactly one writes");
        let refused = outputs.iter().find(|o| !o.status.success()).unwrap();
        let error = stderr(refused);
        // Refused while the other held the lock, or after it, for the key.
        assert!(
            error.contains("locked by another writer")
                || error.contains("holds features of another key"),
            "round {round}: {error}"
        );
        assert_one_key(&cache);
        assert!(!cache.join(LOCK_FILE).exists(), "round {round}: lock left");
    }
}

#[test]
fn two_encodes_of_one_pvr_at_once_make_the_cache_one_run_makes() {
    let reference = Cache::open(pixels_cache()).unwrap();
    let cache = scratch("writers-one-pvr").join("cache");
    let first = encode_command(&cache, "pixels").spawn().unwrap();
    let second = encode_command(&cache, "pixels").spawn().unwrap();
    for output in [finish(first), finish(second)] {
        let error = stderr(&output);
        assert!(
            output.status.success() || error.contains("locked by another writer"),
            "{error}"
        );
    }
    let made = Cache::open(&cache).unwrap().stored().unwrap();
    let expected = reference.stored().unwrap();
    assert_eq!(made.len(), expected.len());
    for (made, expected) in made.iter().zip(&expected) {
        assert_eq!(
            read_episode_file(&made.path).unwrap(),
            read_episode_file(&expected.path).unwrap()
        );
    }
    assert!(!cache.join(LOCK_FILE).exists());
}

/// Every path under `dir`.
fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut paths = Vec::new();
    for entry in std::fs::read_dir(dir).expect("dir") {
        let path = entry.expect("entry").path();
        if path.is_dir() {
            paths.extend(walk(&path));
        }
        paths.push(path);
    }
    paths
}

#[test]
fn an_encode_that_fills_the_disk_leaves_no_partial_file_and_a_rerun_completes() {
    let reference = Cache::open(pixels_cache()).unwrap().stored().unwrap();
    let cache = scratch("writers-full-disk").join("cache");
    // Room for the manifest and about two and a half episode files.
    let room = 1024 + reference[0].bytes * 5 / 2;
    let output = encode_command(&cache, "pixels")
        .env(DISK_FULL_AFTER_ENV, room.to_string())
        .output()
        .unwrap();
    assert!(!output.status.success());
    let error = stderr(&output);
    let named = error
        .lines()
        .find(|line| line.contains("No space left on device"))
        .unwrap_or_else(|| panic!("{error}"));
    assert!(
        named.contains(&cache.display().to_string()) && named.contains(".parquet: "),
        "the error names the file: {named}"
    );
    // Under final names only complete files; no temp file left behind.
    let written = Cache::open(&cache).unwrap().stored().unwrap();
    assert!(!written.is_empty() && written.len() < reference.len());
    for episode in &written {
        read_episode_file(&episode.path).expect("a complete file");
    }
    for path in walk(&cache) {
        let name = path.file_name().unwrap().to_string_lossy();
        assert!(!name.starts_with(".tmp-"), "{} left behind", path.display());
    }
    assert!(!cache.join(LOCK_FILE).exists());

    // With the space back, a re-run writes what is missing.
    let output = encode_command(&cache, "pixels").output().unwrap();
    assert!(output.status.success(), "{}", stderr(&output));
    let made = Cache::open(&cache).unwrap().stored().unwrap();
    assert_eq!(made.len(), reference.len());
    for (made, expected) in made.iter().zip(&reference) {
        assert_eq!(
            read_episode_file(&made.path).unwrap(),
            read_episode_file(&expected.path).unwrap()
        );
    }
}
