//! Shared by the integration tests: the real binary, and a tiny archive
//! recorded once per test binary in the real MetaWorld.

#![allow(dead_code)]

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

/// The tiny archive of the issue: 2 tasks × (2 train + 1 test) episodes,
/// 64×64, 2 workers, recorded once.
pub fn tiny_archive() -> &'static Path {
    static ARCHIVE: OnceLock<PathBuf> = OnceLock::new();
    ARCHIVE.get_or_init(|| {
        let dir = scratch("tiny-archive").join("archive");
        record(&dir, TINY_TASKS, 2, 1);
        dir
    })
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
    let archive = tiny_archive().display().to_string();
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

/// The tiny archive encoded with `pixels`, once per test binary.
pub fn pixels_cache() -> &'static Path {
    static CACHE: OnceLock<PathBuf> = OnceLock::new();
    CACHE.get_or_init(|| {
        let dir = scratch("pixels-cache").join("cache");
        encode(&dir, "pixels", &[]);
        dir
    })
}
