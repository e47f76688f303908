//! A mutational fuzzer for every file reader of pvrkit, on stable Rust, run as
//! an ordinary test (docs/RELIABILITY.md).
//!
//! Each target (`targets.rs`) first replays its committed seeds and
//! regression inputs (`tests/fixtures/fuzz/<target>/`), then reads mutations
//! of them (`mutate.rs`) for a time budget. Every input must end in `Ok` or an
//! error whose message names the file. A finding is an input that instead
//!
//! - panics (each input runs under `catch_unwind`),
//! - makes a single allocation request above a bound far over what its size
//!   could need (`guard.rs`; a reader must cap a length field by the bytes that
//!   are there before allocating),
//! - runs longer than the per-input limit (a watchdog saves it and aborts), or
//! - fails with an error that does not name the file.
//!
//! Findings are saved under `target/tmp/fuzz-findings/<target>/`; once fixed,
//! the input goes into the seed folder, where every run replays it. (A target
//! that wraps its input into a file, `checkpoint_pickle`, saves the input; its
//! hangs and refused allocations are saved as the file read, a `.pth`.)
//!
//! Settings (environment): `PVRKIT_FUZZ_SECONDS` per target (default: the CI
//! smoke campaign), `PVRKIT_FUZZ_ITERATIONS` (a cap), `PVRKIT_FUZZ_SEED`,
//! `PVRKIT_FUZZ_TIMEOUT` (seconds per input). `scripts/fuzz.sh` runs long ones.

mod guard;
mod mutate;
mod targets;

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use mutate::Mutator;
use targets::Target;

#[global_allocator]
static ALLOCATOR: guard::GuardedAllocator = guard::GuardedAllocator;

/// The CI smoke campaign: nine targets on two test threads, about a minute.
const SMOKE_SECONDS: f64 = 12.0;
/// Generous: the CI machine is shared; real inputs take milliseconds.
const DEFAULT_TIMEOUT_SECONDS: f64 = 20.0;
/// Seeds are small so that a campaign runs many inputs.
const MAX_SEED_BYTES: usize = 100 * 1024;
/// Inputs kept for mutation: the seeds plus inputs that met a new error.
const MAX_CORPUS: usize = 256;
/// The readers run on a thread with the main thread's stack, as in the binary.
const STACK_BYTES: usize = 8 << 20;

/// The bound on any single allocation request while reading `len` bytes:
/// far above the few megabytes these inputs decode to, far below what an
/// unchecked length field asks for.
fn allocation_bound(len: usize) -> usize {
    (64 << 20) + 512 * len
}

struct Settings {
    seconds: f64,
    iterations: u64,
    seed: u64,
    timeout: Duration,
}

impl Settings {
    fn from_env() -> Self {
        let number = |name: &str| -> Option<f64> {
            let text = std::env::var(name).ok()?;
            Some(
                text.parse()
                    .unwrap_or_else(|_| panic!("{name}={text:?} is not a number")),
            )
        };
        Settings {
            seconds: number("PVRKIT_FUZZ_SECONDS").unwrap_or(SMOKE_SECONDS),
            iterations: number("PVRKIT_FUZZ_ITERATIONS").map_or(u64::MAX, |n| n as u64),
            seed: number("PVRKIT_FUZZ_SEED").map_or(0, |n| n as u64),
            timeout: Duration::from_secs_f64(
                number("PVRKIT_FUZZ_TIMEOUT").unwrap_or(DEFAULT_TIMEOUT_SECONDS),
            ),
        }
    }
}

#[derive(Debug)]
struct Finding {
    kind: &'static str,
    detail: String,
    saved: PathBuf,
}

#[derive(Default)]
struct Report {
    executions: u64,
    ok: u64,
    /// Error messages with numbers and the path blanked out: the kinds of
    /// damage the readers told apart.
    error_kinds: HashSet<String>,
    corpus: usize,
    slowest: Duration,
    largest_allocation: usize,
    findings: Vec<Finding>,
}

/// What one input did.
enum Verdict {
    Ok,
    Error(String),
    Finding(&'static str, String),
}

thread_local! {
    /// The panic message and place of the input being read, set by the hook.
    static PANIC: std::cell::RefCell<Option<String>> = const { std::cell::RefCell::new(None) };
    static CAPTURING: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Panics of fuzz inputs are findings, not noise on stderr: the hook keeps
/// their message and place; other panics print as usual.
fn install_panic_hook() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let default = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if CAPTURING.get() {
                let payload = info
                    .payload()
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| info.payload().downcast_ref::<String>().cloned())
                    .unwrap_or_default();
                let place = info
                    .location()
                    .map_or("?".into(), |l| format!("{}:{}", l.file(), l.line()));
                PANIC.replace(Some(format!("{payload} at {place}")));
            } else {
                default(info)
            }
        }));
    });
}

/// Reads the input at `path` under the guards.
fn judge(target: &Target, path: &Path, len: usize) -> (Verdict, usize) {
    CAPTURING.set(true);
    let bound = allocation_bound(len);
    let save_as = findings_dir(target).join(format!("allocation-refused.{}", extension(target)));
    guard::watch(bound, path.to_path_buf(), save_as);
    let outcome = std::panic::catch_unwind(|| (target.read)(path));
    let largest = guard::unwatch();
    CAPTURING.set(false);
    let verdict = match outcome {
        Err(_) => Verdict::Finding("panic", PANIC.take().unwrap_or_else(|| "a panic".into())),
        Ok(_) if largest > bound => Verdict::Finding(
            "allocation",
            format!("a single request of {largest} bytes for a {len}-byte file"),
        ),
        Ok(Ok(())) => Verdict::Ok,
        Ok(Err(message)) if !message.contains(&path.display().to_string()) => {
            Verdict::Finding("unnamed-error", message)
        }
        Ok(Err(message)) => Verdict::Error(message),
    };
    (verdict, largest)
}

/// An error message as a kind: the path and every number blanked out.
fn error_kind(message: &str, path: &Path) -> String {
    let text = message.replace(&path.display().to_string(), "FILE");
    let mut kind = String::new();
    for c in text.chars() {
        if c.is_ascii_digit() {
            if !kind.ends_with('#') {
                kind.push('#');
            }
        } else {
            kind.push(c);
        }
    }
    kind.chars().take(160).collect()
}

fn short_hash(bytes: &[u8]) -> String {
    use sha2::Digest;
    hex::encode(&sha2::Sha256::digest(bytes)[..8])
}

fn findings_dir(target: &Target) -> PathBuf {
    Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join("fuzz-findings")
        .join(target.name)
}

/// The input's extension, kept by saved findings (some readers need it).
fn extension(target: &Target) -> &str {
    Path::new(target.input_path)
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("bin")
}

fn save_finding(target: &Target, kind: &str, input: &[u8]) -> PathBuf {
    let dir = findings_dir(target);
    std::fs::create_dir_all(&dir).expect("findings dir");
    let path = dir.join(format!(
        "{kind}-{}.{}",
        short_hash(input),
        extension(target)
    ));
    std::fs::write(&path, input).expect("save finding");
    path
}

/// Aborts the process, naming and saving the input, when one input runs
/// past the limit: a hung reader cannot be stopped from inside.
struct Watchdog {
    /// Milliseconds since `epoch` at which the current input started; 0: idle.
    started: Arc<AtomicU64>,
    stop: Arc<AtomicBool>,
    epoch: Instant,
}

impl Watchdog {
    fn start(target: &'static Target, input: PathBuf, timeout: Duration) -> Self {
        let started = Arc::new(AtomicU64::new(0));
        let stop = Arc::new(AtomicBool::new(false));
        let epoch = Instant::now();
        let (watched, stopped) = (started.clone(), stop.clone());
        std::thread::spawn(move || {
            while !stopped.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(50));
                let since = watched.load(Ordering::Relaxed);
                let now = epoch.elapsed().as_millis() as u64;
                if since != 0 && now.saturating_sub(since) > timeout.as_millis() as u64 {
                    let bytes = std::fs::read(&input).unwrap_or_default();
                    let saved = save_finding(target, "hang", &bytes);
                    eprintln!(
                        "fuzz {}: an input ran for more than {timeout:?}; saved as {}",
                        target.name,
                        saved.display()
                    );
                    std::process::abort();
                }
            }
        });
        Watchdog {
            started,
            stop,
            epoch,
        }
    }

    fn begin(&self) {
        let now = (self.epoch.elapsed().as_millis() as u64).max(1);
        self.started.store(now, Ordering::Relaxed);
    }

    fn end(&self) {
        self.started.store(0, Ordering::Relaxed);
    }
}

impl Drop for Watchdog {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

/// Replays the seeds of `target`, then fuzzes it for the settings' budget.
fn campaign(target: &'static Target, settings: &Settings) -> Report {
    install_panic_hook();
    let scratch = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join("fuzz")
        .join(target.name);
    let _ = std::fs::remove_dir_all(&scratch);
    let input_path = scratch.join(target.input_path);
    std::fs::create_dir_all(input_path.parent().expect("input dir")).expect("scratch dir");
    let watchdog = Watchdog::start(target, input_path.clone(), settings.timeout);

    let mut report = Report::default();
    let mut seen_findings = HashSet::new();
    let mut run = |input: &[u8], report: &mut Report| -> bool {
        match target.wrap {
            Some(wrap) => std::fs::write(&input_path, wrap(input)),
            None => std::fs::write(&input_path, input),
        }
        .expect("write input");
        watchdog.begin();
        let clock = Instant::now();
        let (verdict, largest) = judge(target, &input_path, input.len());
        report.slowest = report.slowest.max(clock.elapsed());
        watchdog.end();
        report.executions += 1;
        report.largest_allocation = report.largest_allocation.max(largest);
        match verdict {
            Verdict::Ok => {
                report.ok += 1;
                report.error_kinds.insert("ok".into())
            }
            Verdict::Error(message) => report.error_kinds.insert(error_kind(&message, &input_path)),
            Verdict::Finding(kind, detail) => {
                let place = format!("{kind}: {}", error_kind(&detail, &input_path));
                if seen_findings.insert(place) {
                    let saved = save_finding(target, kind, input);
                    report.findings.push(Finding {
                        kind,
                        detail,
                        saved,
                    });
                }
                false
            }
        }
    };

    let seeds = targets::seeds(target);
    let mut corpus: Vec<Vec<u8>> = Vec::new();
    for (path, bytes) in &seeds {
        assert!(
            bytes.len() <= MAX_SEED_BYTES,
            "{}: seeds must be small ({} bytes)",
            path.display(),
            bytes.len()
        );
        run(bytes, &mut report);
        corpus.push(bytes.clone());
    }

    let mut mutator = Mutator::new(settings.seed ^ short_seed(target.name));
    let budget = Duration::from_secs_f64(settings.seconds);
    let clock = Instant::now();
    let mut iterations = 0;
    while clock.elapsed() < budget && iterations < settings.iterations {
        iterations += 1;
        let parent = &corpus[mutator.pick(corpus.len())];
        let other = &corpus[mutator.pick(corpus.len())];
        let input = mutator.mutate(parent, other);
        if run(&input, &mut report) {
            // A new kind of error: its input is a parent of deeper damage.
            if corpus.len() < MAX_CORPUS {
                corpus.push(input);
            } else {
                let replaced = seeds.len() + mutator.pick(MAX_CORPUS - seeds.len());
                corpus[replaced] = input;
            }
        }
    }
    report.corpus = corpus.len();
    report
}

/// A per-target part of the seed, so targets do not mutate in lockstep.
fn short_seed(name: &str) -> u64 {
    name.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
    })
}

/// Runs the campaign of `target` on its own thread and fails on any finding.
fn fuzz(target: &'static Target) {
    let settings = Settings::from_env();
    let report = std::thread::Builder::new()
        .name(format!("fuzz-{}", target.name))
        .stack_size(STACK_BYTES)
        .spawn(move || campaign(target, &settings))
        .expect("fuzz thread")
        .join()
        .expect("the campaign itself does not panic");
    let mut findings_by_kind: BTreeMap<&str, usize> = BTreeMap::new();
    for finding in &report.findings {
        *findings_by_kind.entry(finding.kind).or_default() += 1;
    }
    // One line per target: the figures docs/RELIABILITY.md records.
    println!(
        "fuzz {}: {} executions, {} ok, {} error kinds, corpus {}, slowest {:.1} ms, \
         largest allocation {} KiB, findings {:?}",
        target.name,
        report.executions,
        report.ok,
        report.error_kinds.len(),
        report.corpus,
        report.slowest.as_secs_f64() * 1000.0,
        report.largest_allocation / 1024,
        findings_by_kind
    );
    let listed: Vec<String> = report
        .findings
        .iter()
        .map(|f| format!("{} ({}): {}", f.kind, f.saved.display(), f.detail))
        .collect();
    assert!(
        listed.is_empty(),
        "fuzz {}: {} finding(s); fix them, then move each input into \
         tests/fixtures/fuzz/{}/ so that every run replays it:\n{}",
        target.name,
        listed.len(),
        target.name,
        listed.join("\n")
    );
}

#[test]
fn mcap_episode() {
    fuzz(&targets::MCAP_EPISODE);
}

#[test]
fn cache_episode() {
    fuzz(&targets::CACHE_EPISODE);
}

#[test]
fn cache_manifest() {
    fuzz(&targets::CACHE_MANIFEST);
}

#[test]
fn checkpoint_torch() {
    fuzz(&targets::CHECKPOINT_TORCH);
}

#[test]
fn checkpoint_safetensors() {
    fuzz(&targets::CHECKPOINT_SAFETENSORS);
}

#[test]
fn checkpoint_pickle() {
    fuzz(&targets::CHECKPOINT_PICKLE);
}

#[test]
fn study_toml() {
    fuzz(&targets::STUDY_TOML);
}

#[test]
fn stats_csv() {
    fuzz(&targets::STATS_CSV);
}

#[test]
fn stats_parquet() {
    fuzz(&targets::STATS_PARQUET);
}

/// Every seed folder is fuzzed by a test above.
#[test]
fn every_seed_folder_has_a_target() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/fuzz");
    let names: HashSet<String> = targets::all().iter().map(|t| t.name.to_string()).collect();
    for entry in std::fs::read_dir(&dir).expect("fuzz fixtures") {
        let name = entry
            .expect("entry")
            .file_name()
            .into_string()
            .expect("utf-8");
        assert!(
            names.contains(&name),
            "tests/fixtures/fuzz/{name} has no target"
        );
    }
}
