//! Writing outputs when things go wrong (docs/RELIABILITY.md): two writers at
//! once on one feature cache, run directory or evaluation log (one is refused
//! with an error naming the lock and its holder, or finds the other's work
//! done; the output never holds output of both), a disk that fills up mid-run
//! (injected at the write layer), output directories that cannot be written
//! (read-only, or a file in the way) and an episode deleted mid-encode: errors
//! naming the file.

mod common;

use std::path::Path;
use std::process::{Child, Command, Output, Stdio};

use common::{pixels_cache, pvrkit, run_ok, scratch, tiny_archive};
use pvrkit::atomic::DISK_FULL_AFTER_ENV;
use pvrkit::cache::{read_episode_file, Cache, LOCK_FILE};

fn encode_command(cache: &Path, pvr: &str) -> Command {
    encode_archive_command(tiny_archive(), cache, pvr)
}

fn encode_archive_command(archive: &Path, cache: &Path, pvr: &str) -> Command {
    let mut command = pvrkit();
    command
        .arg("encode")
        .arg("--archive")
        .arg(archive)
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

/// The holder text of a live lock: this test process.
fn live_holder_text() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap();
    format!(
        "pid={} host={} started=0\n",
        std::process::id(),
        host.trim()
    )
}

const TASK: &str = "drawer-open";

/// Trains seeds 0 and 1 of the pixels cache into `runs`.
fn train_command(runs: &Path, steps: &str) -> Command {
    train_seeds_command(runs, "0..2", steps)
}

fn train_seeds_command(runs: &Path, seeds: &str, steps: &str) -> Command {
    let mut command = pvrkit();
    command
        .arg("train")
        .arg("--cache")
        .arg(pixels_cache())
        .args(["--task", TASK, "--seeds", seeds, "--steps", steps, "--out"])
        .arg(runs)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    command
}

fn run_dir(runs: &Path, seed: u32) -> std::path::PathBuf {
    runs.join(format!("pixels/{TASK}/none/seed{seed}"))
}

/// The run directory's weights and run.json (the files that must agree).
fn run_files(runs: &Path, seed: u32) -> (Vec<u8>, String) {
    let dir = run_dir(runs, seed);
    (
        std::fs::read(dir.join("weights.safetensors")).expect("weights"),
        std::fs::read_to_string(dir.join("run.json")).expect("run.json"),
    )
}

#[test]
fn a_train_into_a_run_directory_another_process_trains_is_refused_and_writes_nothing() {
    let runs = scratch("writers-train-locked").join("runs");
    let dir = run_dir(&runs, 0);
    std::fs::create_dir_all(&dir).unwrap();
    let lock = dir.join(pvrkit::policy::train::RUN_LOCK_FILE);
    std::fs::write(&lock, live_holder_text()).unwrap();
    let output = train_command(&runs, "100").output().unwrap();
    assert!(!output.status.success());
    let error = stderr(&output);
    assert!(
        error.contains(&format!("{}: locked by another writer", lock.display()))
            && error.contains(&format!("pid={}", std::process::id())),
        "{error}"
    );
    // Seed 1's lock comes after seed 0's: neither seed trains.
    assert_eq!(names(&dir), [pvrkit::policy::train::RUN_LOCK_FILE]);
    assert!(!run_dir(&runs, 1).join("run.json").exists());
}

#[test]
fn two_trains_of_one_run_at_once_make_what_one_train_makes() {
    let reference = scratch("writers-train-reference").join("runs");
    let output = train_command(&reference, "300").output().unwrap();
    assert!(output.status.success(), "{}", stderr(&output));
    for round in 0..2 {
        let runs = scratch(&format!("writers-train-twice-{round}")).join("runs");
        let first = train_command(&runs, "300").spawn().unwrap();
        let second = train_command(&runs, "300").spawn().unwrap();
        let outputs = [finish(first), finish(second)];
        for output in &outputs {
            assert!(
                output.status.success() || stderr(output).contains("locked by another writer"),
                "round {round}: {}",
                stderr(output)
            );
        }
        assert!(outputs.iter().any(|o| o.status.success()), "round {round}");
        for seed in 0..2 {
            assert!(
                run_files(&runs, seed) == run_files(&reference, seed),
                "round {round}: seed {seed} differs from one train's"
            );
            let left = names(&run_dir(&runs, seed));
            assert!(
                left.iter()
                    .all(|n| !n.ends_with(".lock") && !n.starts_with(".tmp-")),
                "round {round}: {left:?}"
            );
        }
    }
}

#[test]
fn two_trains_of_one_run_with_other_settings_leave_one_consistent_run() {
    let short = scratch("writers-train-short").join("runs");
    let long = scratch("writers-train-long").join("runs");
    for (runs, steps) in [(&short, "200"), (&long, "400")] {
        let output = train_command(runs, steps).output().unwrap();
        assert!(output.status.success(), "{}", stderr(&output));
    }
    let runs = scratch("writers-train-both").join("runs");
    let first = train_command(&runs, "200").spawn().unwrap();
    let second = train_command(&runs, "400").spawn().unwrap();
    let outputs = [finish(first), finish(second)];
    let succeeded = outputs.iter().filter(|o| o.status.success()).count();
    assert_eq!(succeeded, 1, "exactly one trains");
    let refused = outputs.iter().find(|o| !o.status.success()).unwrap();
    let error = stderr(refused);
    // Refused while the other held the lock, or after it, for its run.
    assert!(
        error.contains("locked by another writer") || error.contains("with other settings"),
        "{error}"
    );
    // Both seeds of one of them: weights and run.json of the same training.
    let made = [run_files(&runs, 0), run_files(&runs, 1)];
    let of = |runs: &Path| [run_files(runs, 0), run_files(runs, 1)];
    assert!(
        made == of(&short) || made == of(&long),
        "the run directories mix the two trainings"
    );
}

fn evaluate_command(runs: &Path, out: &Path) -> Command {
    let mut command = pvrkit();
    command
        .arg("evaluate")
        .arg("--runs")
        .arg(runs)
        .args(["--episodes", "2", "--workers", "1", "--out"])
        .arg(out)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    command
}

/// One short training run to evaluate.
fn trained_runs(name: &str) -> std::path::PathBuf {
    let runs = scratch(name).join("runs");
    let output = train_seeds_command(&runs, "0", "100").output().unwrap();
    assert!(output.status.success(), "{}", stderr(&output));
    runs
}

#[test]
fn an_evaluation_into_a_log_another_process_writes_is_refused_and_writes_nothing() {
    let runs = trained_runs("writers-evaluate-locked");
    let out = runs.parent().unwrap().join("eval");
    std::fs::create_dir_all(&out).unwrap();
    let lock = out.join("episodes.jsonl.lock");
    std::fs::write(&lock, live_holder_text()).unwrap();
    let output = evaluate_command(&runs, &out).output().unwrap();
    assert!(!output.status.success());
    let error = stderr(&output);
    assert!(
        error.contains(&format!("{}: locked by another writer", lock.display())),
        "{error}"
    );
    assert_eq!(names(&out), ["episodes.jsonl.lock"]);
}

#[test]
fn two_evaluations_into_one_log_at_once_leave_each_episode_once() {
    let runs = trained_runs("writers-evaluate-twice");
    let out = runs.parent().unwrap().join("eval");
    let first = evaluate_command(&runs, &out).spawn().unwrap();
    let second = evaluate_command(&runs, &out).spawn().unwrap();
    let outputs = [finish(first), finish(second)];
    for output in &outputs {
        assert!(
            output.status.success() || stderr(output).contains("locked by another writer"),
            "{}",
            stderr(output)
        );
    }
    assert!(outputs.iter().any(|o| o.status.success()));
    // Whole lines, one per episode seed: neither doubled nor interleaved.
    let log = std::fs::read_to_string(out.join("episodes.jsonl")).unwrap();
    assert!(log.ends_with('\n'));
    let rows = pvrkit::evaluate::episodes::read_log(&out.join("episodes.jsonl")).unwrap();
    let mut seeds: Vec<u64> = rows.iter().map(|r| r.episode_seed).collect();
    seeds.sort();
    assert_eq!(seeds, [1_000_000, 1_000_001], "{log}");
    assert_eq!(
        pvrkit::evaluate::episodes::read_episodes(&out.join("episodes.parquet"))
            .unwrap()
            .len(),
        2
    );
    assert!(!out.join("episodes.jsonl.lock").exists());
}

/// Permission bits do not stop root (CAP_DAC_OVERRIDE), which the tests run
/// as on the CI machines: there the command keeps root's uid (so that it still
/// reaches a checkout under a private directory) but runs without the
/// capabilities that ignore permission bits, which then stop it as any owner.
fn as_unprivileged(command: &mut Command) -> &mut Command {
    use std::os::unix::process::CommandExt;
    // capability.h: CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH.
    const IGNORE_PERMISSION_BITS: [libc::c_ulong; 2] = [1, 2];
    // SAFETY: geteuid takes nothing and cannot fail.
    if unsafe { libc::geteuid() } == 0 {
        // SAFETY: prctl is async-signal-safe; it only shrinks the capability
        // bounding set that the exec'd program's capabilities come from.
        unsafe {
            command.pre_exec(|| {
                for capability in IGNORE_PERMISSION_BITS {
                    if libc::prctl(libc::PR_CAPBSET_DROP, capability, 0, 0, 0) != 0 {
                        return Err(std::io::Error::last_os_error());
                    }
                }
                Ok(())
            });
        }
    }
    command
}

/// A directory nobody but its owner (root, or this user) may write.
fn read_only_dir(path: &Path) {
    use std::os::unix::fs::PermissionsExt;
    std::fs::create_dir_all(path).unwrap();
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o555)).unwrap();
}

/// A command's error line.
fn error_line(output: &Output) -> String {
    assert!(!output.status.success(), "it succeeded");
    let error = stderr(output);
    error
        .lines()
        .find(|line| line.starts_with("error: "))
        .unwrap_or_else(|| panic!("no error line in\n{error}"))
        .to_string()
}

#[test]
fn read_only_output_directories_are_errors_naming_them() {
    let dir = scratch("writers-read-only");
    let runs = trained_runs("writers-read-only-runs");
    let cache = dir.join("cache");
    let train_out = dir.join("runs");
    let eval_out = dir.join("eval");
    let archive = dir.join("archive");
    for output in [&cache, &train_out, &eval_out, &archive] {
        read_only_dir(output);
    }
    let mut encode = encode_command(&cache, "pixels");
    let mut train = train_command(&train_out, "100");
    let mut evaluate = evaluate_command(&runs, &eval_out);
    let mut record = pvrkit();
    record
        .args([
            "record",
            "--tasks",
            TASK,
            "--train-episodes",
            "1",
            "--test-episodes",
            "0",
        ])
        .arg("--out")
        .arg(&archive);
    for (command, output, named) in [
        (&mut encode, &cache, cache.clone()),
        (&mut train, &train_out, run_dir(&train_out, 0)),
        (&mut evaluate, &eval_out, eval_out.clone()),
        (&mut record, &archive, archive.clone()),
    ] {
        let line = error_line(&as_unprivileged(command).output().unwrap());
        assert!(
            line.contains(&format!("{}: Permission denied", named.display())),
            "{line}"
        );
        // Said once: the OS error is not repeated from the error's source.
        assert_eq!(line.matches("Permission denied").count(), 1, "{line}");
        assert!(
            names(output).is_empty(),
            "{} written into",
            output.display()
        );
    }
}

#[test]
fn an_output_path_that_is_a_file_is_an_error_naming_it() {
    let dir = scratch("writers-file-in-the-way");
    let file = dir.join("not-a-dir");
    std::fs::write(&file, "a file\n").unwrap();
    let dangling = dir.join("dangling");
    std::os::unix::fs::symlink(dir.join("nowhere/at/all"), &dangling).unwrap();
    for in_the_way in [&file, &dangling] {
        for output in [in_the_way.clone(), in_the_way.join("cache")] {
            let line = error_line(&encode_command(&output, "pixels").output().unwrap());
            assert!(
                line.contains(&format!("{}: not a directory", in_the_way.display())),
                "{line}"
            );
        }
        let line = error_line(
            &train_command(&in_the_way.join("runs"), "100")
                .output()
                .unwrap(),
        );
        assert!(
            line.contains(&format!("{}: not a directory", in_the_way.display())),
            "{line}"
        );
    }
    assert_eq!(std::fs::read_to_string(&file).unwrap(), "a file\n");
}

#[test]
fn an_episode_deleted_mid_encode_is_an_error_naming_it_and_the_rest_is_kept() {
    let dir = scratch("writers-vanished");
    let archive = dir.join("archive");
    common::copy_dir(tiny_archive(), &archive);
    let listed = pvrkit::archive::Archive::open(&archive).unwrap().episodes;
    let last = listed.last().unwrap().path.clone();
    let cache = dir.join("cache");
    let child = encode_archive_command(&archive, &cache, "random-resnet18")
        .spawn()
        .unwrap();
    // The lock is taken once every episode is planned: delete the last one then,
    // before the encode (episode by episode, in the archive's order) reaches it.
    let started = std::time::Instant::now();
    while !cache.join(LOCK_FILE).exists() {
        assert!(started.elapsed().as_secs() < 120, "no lock taken");
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    std::fs::remove_file(&last).unwrap();
    let output = finish(child);
    let line = error_line(&output);
    assert!(
        line.contains(&format!("{}: the file is gone", last.display()))
            && line.contains("when this encode began"),
        "{line}"
    );
    // The episodes before it are in the cache, complete.
    let stored = Cache::open(&cache).unwrap().stored().unwrap();
    assert_eq!(stored.len(), listed.len() - 1);
    for episode in &stored {
        read_episode_file(&episode.path).expect("a complete file");
    }
    assert!(!cache.join(LOCK_FILE).exists());
}

/// The holder text of a lock whose holder is gone: a pid no process of this
/// host has.
fn dead_holder_text() -> String {
    live_holder_text().replacen(
        &format!("pid={} ", std::process::id()),
        "pid=4000000000 ",
        1,
    )
}

#[test]
fn many_trains_resuming_one_dead_holders_run_at_once_train_it_once() {
    const RESUMERS: usize = 8;
    for round in 0..3 {
        let dir = scratch(&format!("writers-resumers-{round}"));
        let runs = dir.join("runs");
        let lock = run_dir(&runs, 0).join(pvrkit::policy::train::RUN_LOCK_FILE);
        std::fs::create_dir_all(run_dir(&runs, 0)).unwrap();
        std::fs::write(&lock, dead_holder_text()).unwrap();
        // A gate: each resumer waits for its line on the fifo, written for all
        // at once (held open read-write here, so a late reader still finds it).
        let gate = dir.join("gate");
        run_ok(Command::new("mkfifo").arg(&gate));
        let mut lines = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(&gate)
            .unwrap();
        let resumers: Vec<Child> = (0..RESUMERS)
            .map(|_| {
                let train = train_seeds_command(&runs, "0", "100");
                let mut gated = Command::new("sh");
                gated
                    .arg("-c")
                    .arg("read _ < \"$0\" && exec \"$@\"")
                    .arg(&gate)
                    .arg(train.get_program())
                    .args(train.get_args())
                    .envs(train.get_envs().filter_map(|(k, v)| Some((k, v?))))
                    .stdout(Stdio::piped())
                    .stderr(Stdio::piped());
                gated.spawn().unwrap()
            })
            .collect();
        std::io::Write::write_all(&mut lines, "go\n".repeat(RESUMERS).as_bytes()).unwrap();
        let outputs: Vec<Output> = resumers.into_iter().map(finish).collect();
        drop(lines);
        let stdout = |o: &Output| String::from_utf8_lossy(&o.stdout).into_owned();
        let trained = outputs
            .iter()
            .filter(|o| stdout(o).contains("seed 0: trained"))
            .count();
        let took_over = outputs
            .iter()
            .filter(|o| stderr(o).contains("taking it over"))
            .count();
        let all: Vec<String> = outputs.iter().map(stderr).collect();
        assert_eq!(trained, 1, "round {round}: exactly one trains: {all:#?}");
        assert_eq!(
            took_over, 1,
            "round {round}: exactly one takes over: {all:#?}"
        );
        for output in &outputs {
            // The others: refused for the winner's lock, or after it, found the run done.
            assert!(
                stdout(output).contains("seed 0: trained")
                    || (!output.status.success()
                        && stderr(output).contains("locked by another writer"))
                    || stdout(output).contains("already trained"),
                "round {round}: {}{}",
                stdout(output),
                stderr(output)
            );
        }
        assert!(run_dir(&runs, 0).join("run.json").is_file());
        assert!(!lock.exists(), "round {round}: the lock is left");
    }
}

#[test]
fn cache_gc_removes_a_killed_writers_temp_files_and_keeps_a_live_ones() {
    let dir = scratch("writers-gc-temp-files");
    let study = dir.join("gc.toml");
    std::fs::write(
        &study,
        "[study]\nname = \"gc\"\n[archive]\ntasks = [\"drawer-open\"]\ntrain_episodes = 2\n\
         test_episodes = 1\nimage_size = 64\nrender = \"fast\"\n\
         [cache]\nroot = \"caches\"\n[[pvr]]\nid = \"pixels\"\n",
    )
    .unwrap();
    let located = pvrkit::study::Study::load(&study)
        .unwrap()
        .locate(false)
        .unwrap();
    let cache = located.caches["pixels"].clone();
    // An encode into the study's cache, killed halfway through its second write
    // (the manifest; its first is the lock).
    let killed = encode_command(&cache, "pixels")
        .env(pvrkit::atomic::KILL_AT_WRITE_ENV, "2:during-write")
        .spawn()
        .unwrap();
    let pid = killed.id();
    let output = finish(killed);
    assert_eq!(
        std::os::unix::process::ExitStatusExt::signal(&output.status),
        Some(libc::SIGKILL),
        "{}",
        stderr(&output)
    );
    let is_temp = |path: &std::path::PathBuf| {
        pvrkit::atomic::is_temp_name(path.file_name().unwrap_or_default())
    };
    let dead: Vec<_> = walk(&cache).into_iter().filter(is_temp).collect();
    assert_eq!(dead.len(), 1, "the killed write's temp file: {dead:?}");
    let name = dead[0].file_name().unwrap().to_string_lossy().into_owned();
    assert!(
        name.starts_with(&format!(".tmp-{pid}-")),
        "named for its writer: {name}"
    );
    // A temp file of a writer that runs: this test process.
    let live = cache.join(format!("{}live", pvrkit::atomic::temp_prefix()));
    std::fs::write(&live, "being written").unwrap();

    let gc = |extra: &[&str]| {
        let output = run_ok(
            pvrkit()
                .args(["cache", "gc"])
                .arg(cache.parent().unwrap())
                .arg("--keep-used-by")
                .arg(&study)
                .args(extra),
        );
        String::from_utf8_lossy(&output.stdout).into_owned()
    };
    let listed = gc(&[]);
    assert!(
        listed.contains(&format!("would remove {}", dead[0].display())) && !listed.contains("live"),
        "{listed}"
    );
    assert!(dead[0].exists(), "a dry run removes nothing");
    let removed = gc(&["--delete"]);
    assert!(
        removed.contains(&format!("removed {}", dead[0].display())) && !removed.contains("live"),
        "{removed}"
    );
    assert!(!dead[0].exists());
    assert!(live.exists(), "a running writer's temp file is kept");
    assert!(cache.is_dir(), "the used cache stays");
    let left: Vec<_> = walk(&cache).into_iter().filter(is_temp).collect();
    assert_eq!(left, [live]);
}
