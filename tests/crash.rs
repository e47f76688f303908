//! Crash injection (docs/RELIABILITY.md): `record`, `encode`, `train`,
//! `evaluate` and `study run` on the tiny real data, each killed with SIGKILL
//! at seeded points and then run again to completion. For each command:
//!
//! 1. one uninterrupted run, timed, with every atomic write of its Rust side
//!    and every write of its Python writers counted (`PVRKIT_FAULT_KILL_AT_WRITE`
//!    and `PVRKIT_FAULT_PY_KILL_AT_WRITE` set beyond the last one trace them);
//! 2. per kill point, a fresh output directory, the command killed there, by
//!    the command's cycle of kinds ([`Scenario::kills`]): at a random moment in
//!    [0, the uninterrupted wall time] (the whole process group, so the Python
//!    children die too, as in a crash of the machine), at a random one of the
//!    Rust writes (the process kills itself), or at a random Python write (the
//!    writer kills the whole group), each during the write, before or after its
//!    rename (random moments rarely fall into those windows);
//! 3. before the resume: every file under a final name is complete for its
//!    format's reader (temp and partial files are never under one);
//! 4. the same command again: it must finish, without being refused or held
//!    by the dead run's lock, and leave no lock;
//! 5. its output must equal the uninterrupted run's, file for file (what is
//!    left out or normalised, and why, is in [`compared`]).
//!
//! `PVRKIT_CRASH_POINTS` sets the kill points per command (CI: 2),
//! `PVRKIT_CRASH_SEED` the seed (0). `scripts/crash.sh` runs the full count
//! and prints the table of what each command's points found.

mod common;

use std::collections::BTreeMap;
use std::fs::File;
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use common::{files, pixels_cache, pvrkit, run_ok, scratch, tiny_archive};
use pvrkit::atomic::{KillPhase, KILL_AT_WRITE_ENV};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The kill points per command: `PVRKIT_CRASH_POINTS`, else CI's.
fn points() -> usize {
    std::env::var("PVRKIT_CRASH_POINTS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2)
}

fn seed() -> u64 {
    std::env::var("PVRKIT_CRASH_SEED")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0)
}

/// One command under test.
struct Scenario {
    name: &'static str,
    /// Puts the inputs the command changes into a fresh `root`.
    prepare: fn(&Path),
    /// The command, writing under `root`.
    command: fn(&Path) -> Command,
    /// Where under `root` its output lies: what is checked and compared.
    output: &'static str,
    /// The kinds of kill point, in turn: point i is of kind `kills[i % len]`.
    kills: &'static [KillKind],
}

/// Set (with `K:PHASE`) in a Python writer's environment: it kills the
/// command at its K-th write (python/collect/pvrkit_collect/writing.py).
const PY_KILL_AT_WRITE_ENV: &str = "PVRKIT_FAULT_PY_KILL_AT_WRITE";

/// The trace lines of the two write layers.
const RUST_WRITE_TRACE: &str = "fault injection: write ";
const PY_WRITE_TRACE: &str = "fault injection: python write ";

/// What a kill point of a command aims at.
#[derive(Clone, Copy, Debug)]
enum KillKind {
    /// A random moment.
    Moment,
    /// A random atomic write of the Rust side.
    RustWrite,
    /// A random write of the Python writers (recorder, evaluation log, figures).
    PythonWrite,
}

/// Where a point kills the command.
#[derive(Clone, Copy, Debug)]
enum Kill {
    /// Seconds after the start.
    At(f64),
    /// At its atomic write number k, in a phase.
    Write(u64, KillPhase),
    /// At the k-th write of a Python process, in a phase.
    PythonWrite(u64, KillPhase),
}

impl Kill {
    fn describe(self) -> String {
        match self {
            Kill::At(seconds) => format!("at {seconds:.2} s"),
            Kill::Write(k, phase) => format!("at write {k} {}", phase.name()),
            Kill::PythonWrite(k, phase) => {
                format!("at a Python process's write {k} {}", phase.name())
            }
        }
    }

    fn at_a_write(self) -> bool {
        !matches!(self, Kill::At(_))
    }
}

/// What the points of one command found.
#[derive(Default)]
struct Tally {
    points: usize,
    by_time: usize,
    by_write: usize,
    by_python_write: usize,
    /// Points whose command was dead (killed) before the resume; the rest
    /// had finished already.
    killed: usize,
    resumed_equal: usize,
    locks_taken_over: usize,
    temp_files_left: usize,
    failures: Vec<String>,
}

fn name_of(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// A writer's file that is not yet (or never will be) under its final name:
/// Rust's `.tmp-*`, the recorder's `<seed>.mcap.partial`, the figures' and
/// rerun recordings' `.<name>.partial-<pid>`.
fn is_temp(path: &Path) -> bool {
    let name = name_of(path);
    pvrkit::atomic::is_temp_name(name.as_ref())
        || name.ends_with(".partial")
        || (name.starts_with('.') && name.contains(".partial-"))
}

fn is_lock(path: &Path) -> bool {
    pvrkit::cache::is_lock_name(name_of(path).as_ref())
}

/// Checks that every file of `dir` under a final name is complete: each
/// format through the reader pvrkit (or any reader) uses. Returns the problems.
fn check_complete(dir: &Path) -> Vec<String> {
    let mut problems = Vec::new();
    for relative in files(dir) {
        let path = dir.join(&relative);
        if is_temp(&path) || is_lock(&path) {
            continue;
        }
        let name = name_of(&path);
        let extension = path.extension().and_then(|e| e.to_str()).unwrap_or("");
        let result: Result<(), String> = match extension {
            "json" => std::fs::read(&path)
                .map_err(|e| e.to_string())
                .and_then(|b| {
                    serde_json::from_slice::<serde_json::Value>(&b)
                        .map(|_| ())
                        .map_err(|e| e.to_string())
                }),
            "jsonl" => pvrkit::evaluate::episodes::read_log(&path)
                .map(|_| ())
                .map_err(|e| e.to_string()),
            "parquet" if name == "episodes.parquet" => {
                pvrkit::evaluate::episodes::read_episodes(&path)
                    .map(|_| ())
                    .map_err(|e| e.to_string())
            }
            "parquet" => read_parquet(&path),
            "safetensors" => std::fs::read(&path)
                .map_err(|e| e.to_string())
                .and_then(|b| {
                    safetensors::SafeTensors::deserialize(&b)
                        .map(|_| ())
                        .map_err(|e| e.to_string())
                }),
            "mcap" => complete_episode(&path),
            "png" => std::fs::read(&path)
                .map_err(|e| e.to_string())
                .and_then(|b| {
                    (pvrkit::report::figures::png_size(&b).is_some()
                        && b.len() >= 12
                        && &b[b.len() - 8..b.len() - 4] == b"IEND")
                        .then_some(())
                        .ok_or_else(|| "not a whole PNG".to_string())
                }),
            "html" => std::fs::read_to_string(&path)
                .map_err(|e| e.to_string())
                .and_then(|t| {
                    t.trim_end()
                        .ends_with("</html>")
                        .then_some(())
                        .ok_or_else(|| "no </html> at its end".to_string())
                }),
            // Markdown has no end to check; rerun recordings are written
            // under a partial name and renamed (inspect_rrd.py), not read here.
            _ => Ok(()),
        };
        if let Err(error) = result {
            problems.push(format!("{}: {error}", relative.display()));
        }
    }
    problems
}

fn read_parquet(path: &Path) -> Result<(), String> {
    let file = File::open(path).map_err(|e| e.to_string())?;
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
        .and_then(|b| b.build())
        .map_err(|e| e.to_string())?;
    for batch in reader {
        batch.map_err(|e| e.to_string())?;
    }
    Ok(())
}

/// An episode file is complete when it has its outcome and nothing is cut off.
fn complete_episode(path: &Path) -> Result<(), String> {
    let summary = pvrkit::archive::EpisodeSummary::read(path).map_err(|e| e.to_string())?;
    if summary.outcome.is_none() {
        return Err("no outcome record".into());
    }
    let episode = pvrkit::archive::Episode::read(path).map_err(|e| e.to_string())?;
    match episode.truncation {
        Some(truncation) => Err(format!("cut off at byte {}", truncation.offset)),
        None => Ok(()),
    }
}

/// The output's content as compared with the uninterrupted run's: relative
/// path → bytes, with
/// - temp files and locks left out (checked apart: a kill may leave a temp
///   file, and no lock may be left after the resume);
/// - left out, as they hold wall times or a fresh id: `timing.json` (training
///   time), a study's `timing/` (its encode runs' inference time),
///   `_archive.json` (an archive's id is made from the place and the
///   moment), `_uses/` (when a study used a cache);
/// - the `seconds` of evaluation rows (wall time per concern) dropped from
///   `*.jsonl` and `episodes.parquet`, whose rows are then compared as sets
///   (a resumed evaluation appends in another order);
/// - the output root's path replaced by `<root>` in text files (run.json
///   names its cache, the study record its directories).
fn compared(root: &Path, output: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut content = BTreeMap::new();
    let root_text = root.display().to_string();
    for relative in files(output) {
        let path = output.join(&relative);
        let key = relative.display().to_string();
        if is_temp(&path)
            || is_lock(&path)
            || key.contains("_uses/")
            || key.starts_with("timing/")
            || matches!(name_of(&path).as_str(), "timing.json" | "_archive.json")
        {
            continue;
        }
        let bytes = std::fs::read(&path).unwrap_or_default();
        let name = name_of(&path);
        let value = if name.ends_with(".jsonl") {
            let rows = pvrkit::evaluate::episodes::read_log(&path).unwrap_or_default();
            rows_without_seconds(rows)
        } else if name == "episodes.parquet" {
            rows_without_seconds(
                pvrkit::evaluate::episodes::read_episodes(&path).unwrap_or_default(),
            )
        } else if let Ok(text) = String::from_utf8(bytes.clone()) {
            text.replace(&root_text, "<root>").into_bytes()
        } else {
            bytes
        };
        content.insert(key, value);
    }
    content
}

fn rows_without_seconds(rows: Vec<pvrkit::evaluate::episodes::EpisodeRow>) -> Vec<u8> {
    let mut lines: Vec<String> = rows
        .into_iter()
        .map(|mut row| {
            row.seconds.clear();
            serde_json::to_string(&row).unwrap()
        })
        .collect();
    lines.sort();
    lines.join("\n").into_bytes()
}

/// Sends SIGKILL to the process group `group` (ESRCH: none left).
fn kill_group(group: u32) {
    // SAFETY: kill takes plain integers.
    unsafe {
        libc::kill(-(group as i32), libc::SIGKILL);
    }
}

/// Waits until no live process is left in process group `group` (zombies
/// aside, which hold no file or lock).
fn wait_group_gone(group: u32) -> Result<(), String> {
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let alive: Vec<String> = std::fs::read_dir("/proc")
            .into_iter()
            .flatten()
            .flatten()
            .filter_map(|entry| std::fs::read_to_string(entry.path().join("stat")).ok())
            .filter(|stat| {
                // Fields after the command name (in parentheses): state, ppid, pgrp.
                let Some((_, rest)) = stat.rsplit_once(')') else {
                    return false;
                };
                let fields: Vec<&str> = rest.split_whitespace().collect();
                fields.len() > 2 && fields[0] != "Z" && fields[2] == group.to_string()
            })
            .collect();
        if alive.is_empty() {
            return Ok(());
        }
        if Instant::now() > deadline {
            return Err(format!("processes of the killed group live on: {alive:?}"));
        }
        kill_group(group);
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Starts `command` as the leader of its own process group, output to `log`.
fn spawn(mut command: Command, log: &Path) -> Child {
    let out = File::create(log).expect("create log");
    command
        .process_group(0)
        .stdin(Stdio::null())
        .stdout(out.try_clone().unwrap())
        .stderr(out)
        .spawn()
        .expect("command starts")
}

/// Waits for `child` up to `limit`; kills its group past it (`None`).
fn wait_at_most(child: &mut Child, limit: Duration) -> Option<ExitStatus> {
    let started = Instant::now();
    loop {
        if let Some(status) = child.try_wait().expect("wait") {
            return Some(status);
        }
        if started.elapsed() > limit {
            kill_group(child.id());
            child.wait().expect("wait");
            return None;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// The uninterrupted run: its wall time, its atomic writes (traced), its
/// Python writes and how many processes made them, its content.
struct Reference {
    seconds: f64,
    writes: u64,
    python_writes: u64,
    python_writers: u64,
    content: BTreeMap<String, Vec<u8>>,
}

impl Reference {
    /// The highest Python write number a run is sure to reach: writes are
    /// counted per process, and of N processes writing T files some process
    /// writes ceil(T / N) however the jobs fall.
    fn python_write_reached(&self) -> u64 {
        self.python_writes.div_ceil(self.python_writers.max(1))
    }
}

fn reference(scenario: &Scenario) -> Reference {
    let root = scratch(&format!("crash-{}-reference", scenario.name));
    (scenario.prepare)(&root);
    let mut command = (scenario.command)(&root);
    // Counting starts with the variable set; a kill point past every write traces them all.
    command.env(KILL_AT_WRITE_ENV, u64::MAX.to_string());
    command.env(PY_KILL_AT_WRITE_ENV, u64::MAX.to_string());
    let started = Instant::now();
    let output = run_ok(&mut command);
    let seconds = started.elapsed().as_secs_f64();
    let stderr = String::from_utf8_lossy(&output.stderr);
    let writes = stderr
        .lines()
        .filter(|line| line.starts_with(RUST_WRITE_TRACE))
        .count() as u64;
    // `fault injection: python write K (pid P): PATH`
    let python_traces: Vec<&str> = stderr
        .lines()
        .filter(|line| line.starts_with(PY_WRITE_TRACE))
        .collect();
    let python_writers = python_traces
        .iter()
        .filter_map(|line| line.split_once("(pid ")?.1.split_once(')'))
        .map(|(pid, _)| pid)
        .collect::<std::collections::BTreeSet<_>>()
        .len() as u64;
    let content = compared(&root, &root.join(scenario.output));
    assert!(!content.is_empty(), "{}: no output", scenario.name);
    Reference {
        seconds,
        writes,
        python_writes: python_traces.len() as u64,
        python_writers,
        content,
    }
}

/// The last write a killed run's log traced, for the failure messages.
fn last_write(log: &str) -> String {
    log.lines()
        .rev()
        .find(|line| line.starts_with(RUST_WRITE_TRACE) || line.starts_with(PY_WRITE_TRACE))
        .unwrap_or("no write traced")
        .to_string()
}

/// One kill point: kill, check, resume, compare. `Err` says what failed.
fn point(
    scenario: &Scenario,
    reference: &Reference,
    index: usize,
    kill: Kill,
    tally: &mut Tally,
) -> Result<(), String> {
    let root = scratch(&format!("crash-{}-{index}", scenario.name));
    (scenario.prepare)(&root);
    let output = root.join(scenario.output);
    let mut command = (scenario.command)(&root);
    match kill {
        Kill::Write(k, phase) => {
            command.env(KILL_AT_WRITE_ENV, format!("{k}:{}", phase.name()));
        }
        Kill::PythonWrite(k, phase) => {
            command.env(PY_KILL_AT_WRITE_ENV, format!("{k}:{}", phase.name()));
        }
        Kill::At(_) => {}
    }
    let log = root.join("killed.log");
    let mut child = spawn(command, &log);
    let group = child.id();
    let status = match kill {
        Kill::At(seconds) => {
            let at = Duration::from_secs_f64(seconds);
            wait_at_most(&mut child, at)
        }
        Kill::Write(..) | Kill::PythonWrite(..) => {
            wait_at_most(&mut child, Duration::from_secs(600))
        }
    };
    // The process is dead (killed or finished); so must be every child it left.
    kill_group(group);
    wait_group_gone(group)?;
    let killed = match (kill, status) {
        (Kill::At(_), None) => true,
        (_, Some(status)) => status.signal() == Some(libc::SIGKILL),
        (_, None) => return Err("ran for 10 minutes".into()),
    };
    let killed_log = std::fs::read_to_string(&log).unwrap_or_default();
    if kill.at_a_write() && !killed {
        return Err(format!(
            "not killed at its write ({status:?}); its last: {}",
            last_write(&killed_log)
        ));
    }
    tally.killed += killed as usize;

    // Before the resume: what is under a final name is complete.
    let problems = check_complete(&output);
    if !problems.is_empty() {
        return Err(format!(
            "after the kill ({}), files under final names are not complete: {problems:?}",
            last_write(&killed_log)
        ));
    }
    let locks_left = files(&output).iter().filter(|p| is_lock(p)).count();

    // The resume: not blocked by the dead run's lock (a wait would hang it).
    let mut resume = spawn((scenario.command)(&root), &root.join("resumed.log"));
    let limit = Duration::from_secs_f64(reference.seconds * 5.0 + 120.0);
    let resumed = wait_at_most(&mut resume, limit);
    let resumed_log = std::fs::read_to_string(root.join("resumed.log")).unwrap_or_default();
    match resumed {
        Some(status) if status.success() => {}
        Some(status) => {
            return Err(format!(
                "the resume failed ({status}):\n{}",
                tail(&resumed_log)
            ))
        }
        None => {
            return Err(format!(
                "the resume did not finish in {limit:?} (held by a lock?):\n{}",
                tail(&resumed_log)
            ))
        }
    }
    if resumed_log.contains("locked by another writer") {
        return Err(format!(
            "the resume was refused a lock:\n{}",
            tail(&resumed_log)
        ));
    }
    tally.locks_taken_over += resumed_log.matches("taking it over").count();
    if locks_left > 0 && !resumed_log.contains("taking it over") {
        return Err(format!(
            "{locks_left} lock(s) left by the kill, none taken over:\n{}",
            tail(&resumed_log)
        ));
    }
    let after = files(&output);
    if let Some(lock) = after.iter().find(|p| is_lock(p)) {
        return Err(format!("{} left after the resume", lock.display()));
    }
    tally.temp_files_left += after.iter().filter(|p| is_temp(p)).count();
    // A study run clears the temp files of the writers it finds dead.
    let rust_temp = |p: &&PathBuf| pvrkit::atomic::is_temp_name(p.file_name().unwrap_or_default());
    if let (Some(temp), "study") = (after.iter().find(rust_temp), scenario.name) {
        return Err(format!("{} left after the resume", temp.display()));
    }

    let content = compared(&root, &output);
    if content != reference.content {
        let differing: Vec<&String> = reference
            .content
            .keys()
            .chain(content.keys())
            .filter(|key| reference.content.get(*key) != content.get(*key))
            .collect();
        return Err(format!(
            "the resumed output differs from the uninterrupted run's in {differing:?}"
        ));
    }
    tally.resumed_equal += 1;
    Ok(())
}

fn tail(log: &str) -> String {
    let lines: Vec<&str> = log.lines().collect();
    lines[lines.len().saturating_sub(15)..].join("\n")
}

/// Runs a command's kill points; panics with every failure at the end.
fn crash_points(scenario: Scenario) {
    let started = Instant::now();
    let reference = reference(&scenario);
    let mut rng = ChaCha8Rng::seed_from_u64(
        seed()
            ^ scenario
                .name
                .bytes()
                .fold(0u64, |h, b| h.wrapping_mul(31) ^ b as u64),
    );
    let mut tally = Tally::default();
    for index in 0..points() {
        let mut phase = || KillPhase::ALL[rng.random_range(0..KillPhase::ALL.len())];
        let kill = match scenario.kills[index % scenario.kills.len()] {
            KillKind::RustWrite if reference.writes > 0 => {
                let phase = phase();
                Kill::Write(rng.random_range(1..=reference.writes), phase)
            }
            KillKind::PythonWrite if reference.python_writes > 0 => {
                let phase = phase();
                Kill::PythonWrite(
                    rng.random_range(1..=reference.python_write_reached()),
                    phase,
                )
            }
            _ => Kill::At(rng.random_range(0.0..reference.seconds)),
        };
        match kill {
            Kill::At(_) => tally.by_time += 1,
            Kill::Write(..) => tally.by_write += 1,
            Kill::PythonWrite(..) => tally.by_python_write += 1,
        }
        tally.points += 1;
        if let Err(failure) = point(&scenario, &reference, index, kill, &mut tally) {
            tally.failures.push(format!(
                "{} point {index} (killed {}): {failure}",
                scenario.name,
                kill.describe()
            ));
        }
    }
    report(
        &scenario,
        &reference,
        &tally,
        started.elapsed().as_secs_f64(),
    );
    assert!(
        tally.failures.is_empty(),
        "{} of {} points failed:\n{}",
        tally.failures.len(),
        tally.points,
        tally.failures.join("\n\n")
    );
}

/// Prints the command's line of the table and saves it for scripts/crash.sh.
fn report(scenario: &Scenario, reference: &Reference, tally: &Tally, seconds: f64) {
    let line = serde_json::json!({
        "command": scenario.name,
        "seed": seed(),
        "points": tally.points,
        "by_time": tally.by_time,
        "by_write": tally.by_write,
        "by_python_write": tally.by_python_write,
        "killed": tally.killed,
        "resumed_equal": tally.resumed_equal,
        "locks_taken_over": tally.locks_taken_over,
        "temp_files_left": tally.temp_files_left,
        "failures": tally.failures.len(),
        "reference_seconds": (reference.seconds * 10.0).round() / 10.0,
        "writes": reference.writes,
        "python_writes": reference.python_writes,
        "seconds": seconds.round(),
    });
    eprintln!("crash {line}");
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("crash-results");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(
        dir.join(format!("{}.json", scenario.name)),
        line.to_string(),
    )
    .unwrap();
}

fn record_command(root: &Path) -> Command {
    let mut command = pvrkit();
    command
        .args(["record", "--out"])
        .arg(root.join("archive"))
        .args([
            "--tasks",
            "drawer-open",
            "--train-episodes",
            "2",
            "--test-episodes",
            "1",
            "--image-size",
            "64",
            "--workers",
            "2",
            "--render",
            "fast",
        ]);
    command
}

#[test]
fn a_killed_record_resumes_to_the_same_archive() {
    crash_points(Scenario {
        name: "record",
        prepare: |_| {},
        command: record_command,
        output: "archive",
        kills: &[KillKind::Moment, KillKind::PythonWrite],
    });
}

fn encode_command(root: &Path) -> Command {
    let mut command = pvrkit();
    command
        .arg("encode")
        .arg("--archive")
        .arg(tiny_archive())
        .args(["--pvr", "random-resnet18", "--batch", "16", "--cache"])
        .arg(root.join("cache"));
    command
}

#[test]
fn a_killed_encode_resumes_to_the_same_cache() {
    tiny_archive();
    crash_points(Scenario {
        name: "encode",
        prepare: |_| {},
        command: encode_command,
        output: "cache",
        kills: &[KillKind::Moment, KillKind::RustWrite],
    });
}

fn train_command(root: &Path) -> Command {
    let mut command = pvrkit();
    command
        .arg("train")
        .arg("--cache")
        .arg(pixels_cache())
        .args([
            "--task",
            "drawer-open",
            "--augment",
            "te",
            "--seeds",
            "0..3",
            "--steps",
            "300",
            "--batch",
            "32",
            "--out",
        ])
        .arg(root.join("runs"));
    command
}

#[test]
fn a_killed_train_resumes_to_the_same_runs() {
    pixels_cache();
    crash_points(Scenario {
        name: "train",
        prepare: |_| {},
        command: train_command,
        output: "runs",
        kills: &[KillKind::Moment, KillKind::RustWrite],
    });
}

/// One short training run of the pixels cache, shared by the evaluate points.
fn evaluated_runs() -> &'static Path {
    static RUNS: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    RUNS.get_or_init(|| {
        let runs = scratch("crash-evaluate-runs").join("runs");
        run_ok(
            pvrkit()
                .arg("train")
                .arg("--cache")
                .arg(pixels_cache())
                .args([
                    "--task",
                    "drawer-open",
                    "--seeds",
                    "0",
                    "--steps",
                    "200",
                    "--out",
                ])
                .arg(&runs),
        );
        runs
    })
}

fn evaluate_command(root: &Path) -> Command {
    let mut command = pvrkit();
    command
        .arg("evaluate")
        .arg("--runs")
        .arg(evaluated_runs())
        .args(["--episodes", "3", "--workers", "2", "--out"])
        .arg(root.join("eval"));
    command
}

#[test]
fn a_killed_evaluate_resumes_to_the_same_rows_and_tables() {
    evaluated_runs();
    crash_points(Scenario {
        name: "evaluate",
        prepare: |_| {},
        command: evaluate_command,
        output: "eval",
        kills: &[KillKind::PythonWrite, KillKind::RustWrite, KillKind::Moment],
    });
}

/// A small study over the tiny archive (a copy in `root/out/archive`, so the
/// record stage finds it complete): pixels, one augmentation, one seed.
fn prepare_study(root: &Path) {
    common::copy_dir(tiny_archive(), &root.join("out/archive"));
    let text = "[study]\nname = \"crash-test\"\nout = \"out\"\n\n\
         [archive]\ntasks = [\"drawer-open\"]\ntrain_episodes = 2\ntest_episodes = 1\n\
         camera = \"corner\"\nimage_size = 64\nmax_steps = 175\nrender = \"fast\"\n\n\
         [[pvr]]\nid = \"pixels\"\n\n\
         [train]\naugmentations = [\"none\"]\nseeds = 1\nsteps = 100\nbatch = 32\nlr = 1e-4\n\n\
         [probe]\nseeds = 1\nsteps = 100\n\n[evaluate]\nepisodes = 1\n\n[inspect]\nepisodes = []\n";
    std::fs::write(root.join("study.toml"), text).unwrap();
}

fn study_command(root: &Path) -> Command {
    let mut command = pvrkit();
    command
        .current_dir(root)
        .args(["study", "run", "study.toml", "--workers", "2"]);
    command
}

#[test]
fn a_killed_study_run_resumes_to_the_same_outputs() {
    tiny_archive();
    crash_points(Scenario {
        name: "study",
        prepare: prepare_study,
        command: study_command,
        output: "out",
        kills: &[KillKind::Moment, KillKind::RustWrite, KillKind::PythonWrite],
    });
}
