//! Shared by the integration tests: the real binary, and a tiny archive
//! recorded in the real MetaWorld once per test run (shared by every test
//! binary and process, see [`shared_fixture`]).

#![allow(dead_code)]

use std::fs::File;
use std::hash::{DefaultHasher, Hash, Hasher};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

/// The `pvrkit` binary under test.
pub fn pvrkit() -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_pvrkit"));
    command.env(
        "MUJOCO_GL",
        std::env::var("MUJOCO_GL").unwrap_or("egl".into()),
    );
    command
}

/// The project's Python (the venv that scripts/setup.sh makes).
pub fn python() -> PathBuf {
    std::env::var_os("PVRKIT_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python"))
}

/// A scratch directory under target/ that survives the test for inspection.
pub fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("create scratch dir");
    dir
}

/// Runs a command, panicking with its output if it fails.
pub fn run_ok(command: &mut Command) -> std::process::Output {
    let output = command.output().expect("command starts");
    assert!(
        output.status.success(),
        "{command:?} failed with {}\nstdout:\n{}\nstderr:\n{}",
        output.status,
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    output
}

pub const TINY_TASKS: &str = "drawer-open,button-press-wall";
pub const TINY_SIZE: u32 = 64;

/// A directory that every test binary of a run shares, made by the first one
/// that asks for it: `cargo test` runs the binaries one after another and
/// nextest runs each test as its own process, so a per-process `OnceLock`
/// alone would record the same archive once per binary. A file lock makes the
/// others wait; a stamp of what made it (the pvrkit binary and the recorder's
/// sources) makes a later build make it again, and a half-made directory (a
/// killed run) has no stamp, so it is made again too. Callers must only read it.
pub fn shared_fixture(name: &str, make: impl FnOnce(&Path)) -> PathBuf {
    let root = Path::new(env!("CARGO_TARGET_TMPDIR")).join("shared");
    std::fs::create_dir_all(&root).expect("create target/tmp/shared");
    let lock = File::create(root.join(format!("{name}.lock"))).expect("create fixture lock");
    lock.lock().expect("lock fixture");
    let dir = root.join(name);
    let stamp_path = root.join(format!("{name}.stamp"));
    let stamp = fixture_stamp();
    if dir.is_dir() && std::fs::read_to_string(&stamp_path).ok().as_deref() == Some(&stamp) {
        return dir;
    }
    let _ = std::fs::remove_file(&stamp_path);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("create fixture dir");
    make(&dir);
    std::fs::write(&stamp_path, &stamp).expect("write fixture stamp");
    dir
}

/// What a shared fixture depends on: the binary under test (size and mtime)
/// and the content of the Python recorder's sources.
fn fixture_stamp() -> String {
    let binary = Path::new(env!("CARGO_BIN_EXE_pvrkit"));
    let meta = std::fs::metadata(binary).expect("pvrkit binary");
    let mut hasher = DefaultHasher::new();
    meta.len().hash(&mut hasher);
    meta.modified().expect("mtime").hash(&mut hasher);
    let sources = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/collect/pvrkit_collect");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&sources)
        .expect("recorder sources")
        .filter_map(|entry| entry.ok().map(|entry| entry.path()))
        .filter(|path| path.extension().is_some_and(|ext| ext == "py"))
        .collect();
    files.sort();
    for file in files {
        file.hash(&mut hasher);
        std::fs::read(&file).expect("read source").hash(&mut hasher);
    }
    format!("{:016x}", hasher.finish())
}

/// The tiny archive of the issue: 2 tasks × (2 train + 1 test) episodes,
/// 64×64, 2 workers, recorded once per test run.
pub fn tiny_archive() -> &'static Path {
    static ARCHIVE: OnceLock<PathBuf> = OnceLock::new();
    ARCHIVE.get_or_init(|| {
        shared_fixture("tiny-archive", |dir| {
            record(&dir.join("archive"), TINY_TASKS, 2, 1)
        })
        .join("archive")
    })
}

/// One drawer-open train episode at the paper's 224×224, so that it spans
/// several MCAP chunks; recorded once per test run.
pub fn full_size_archive() -> &'static Path {
    static ARCHIVE: OnceLock<PathBuf> = OnceLock::new();
    ARCHIVE.get_or_init(|| {
        shared_fixture("full-size-archive", |dir| {
            record_sized(&dir.join("archive"), "drawer-open", 1, 0, 224)
        })
        .join("archive")
    })
}

/// Every file under `dir` (not directories), as paths relative to it, sorted;
/// a directory that vanishes or cannot be read while walking is passed over.
pub fn files(dir: &Path) -> Vec<PathBuf> {
    let mut found = Vec::new();
    let mut pending = vec![dir.to_path_buf()];
    while let Some(at) = pending.pop() {
        let Ok(entries) = std::fs::read_dir(&at) else {
            continue;
        };
        for entry in entries.flatten() {
            let path = entry.path();
            if path.is_dir() {
                pending.push(path);
            } else {
                found.push(path.strip_prefix(dir).unwrap().to_path_buf());
            }
        }
    }
    found.sort();
    found
}

/// Copies a directory tree (a shared fixture, before a test changes it).
pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).expect("create copy");
    for entry in std::fs::read_dir(from).expect("read dir") {
        let entry = entry.expect("dir entry");
        let target = to.join(entry.file_name());
        if entry.file_type().expect("file type").is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), &target).expect("copy file");
        }
    }
}

/// Records an archive with the tiny settings.
pub fn record(out: &Path, tasks: &str, train: u32, test: u32) {
    record_sized(out, tasks, train, test, TINY_SIZE);
}

/// Records an archive with the tiny settings but frames of `size`×`size`.
pub fn record_sized(out: &Path, tasks: &str, train: u32, test: u32, size: u32) {
    run_ok(pvrkit().args([
        "record",
        "--out",
        &out.display().to_string(),
        "--tasks",
        tasks,
        "--train-episodes",
        &train.to_string(),
        "--test-episodes",
        &test.to_string(),
        "--image-size",
        &size.to_string(),
        "--workers",
        "2",
        // Shadows and MSAA cost most of the render time and matter to no test.
        "--render",
        "fast",
    ]));
}

/// Runs `pvrkit encode` of the tiny archive into `cache`; returns stdout.
pub fn encode(cache: &Path, pvr: &str, extra: &[&str]) -> String {
    encode_archive(tiny_archive(), cache, pvr, extra)
}

/// Runs `pvrkit encode` of `archive` into `cache`; returns stdout.
pub fn encode_archive(archive: &Path, cache: &Path, pvr: &str, extra: &[&str]) -> String {
    let archive = archive.display().to_string();
    let cache = cache.display().to_string();
    let mut args = vec![
        "encode",
        "--archive",
        &archive,
        "--pvr",
        pvr,
        "--cache",
        &cache,
    ];
    args.extend_from_slice(extra);
    let output = run_ok(pvrkit().args(&args));
    String::from_utf8_lossy(&output.stdout).into_owned()
}

/// The tiny archive encoded with `pixels`, once per test run.
pub fn pixels_cache() -> &'static Path {
    static CACHE: OnceLock<PathBuf> = OnceLock::new();
    CACHE.get_or_init(|| {
        let archive = tiny_archive();
        shared_fixture("pixels-cache", |dir| {
            encode_archive(archive, &dir.join("cache"), "pixels", &[]);
        })
        .join("cache")
    })
}

/// The tiny archive's test split through random-resnet18 (batch 16), once per test run.
pub fn resnet_test_cache() -> &'static Path {
    static CACHE: OnceLock<PathBuf> = OnceLock::new();
    CACHE.get_or_init(|| {
        let archive = tiny_archive();
        shared_fixture("resnet-test-cache", |dir| {
            encode_archive(
                archive,
                &dir.join("cache"),
                "random-resnet18",
                &["--splits", "test", "--batch", "16"],
            );
        })
        .join("cache")
    })
}
