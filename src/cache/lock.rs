//! One writer per cache directory (and per run directory, evaluation log,
//! study): a lock file created exclusively with its holder's name in it,
//! removed when the writer ends. A lock left by a process that no
//! longer runs on this host is taken over with a warning. A holder on another
//! host (a Ray node, over shared storage) cannot be asked whether it runs: it
//! touches its lock every [`HEARTBEAT`], and a lock of another host untouched
//! for [`STALE_AFTER`] is taken over. Of any number of processes that find
//! one stale lock at once, exactly one takes it over ([`remove_if_stale`]).

use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::{Duration, SystemTime};

use crate::process::hostname;
use crate::{Error, Result};

pub const LOCK_FILE: &str = "_cache.lock";

/// Whether `name` is a lock file's (every lock's name ends in `.lock`):
/// bookkeeping, not content, for the done-checks that compare times.
pub fn is_lock_name(name: &std::ffi::OsStr) -> bool {
    name.to_str().is_some_and(|name| name.ends_with(".lock"))
}

/// How often a holder touches its lock file.
pub const HEARTBEAT: Duration = Duration::from_secs(10);
/// How old another host's lock may be before its holder counts as gone
/// (twelve missed heartbeats: room for clocks that differ).
pub const STALE_AFTER: Duration = Duration::from_secs(120);

/// Held while a process writes to a cache directory (or to several outputs
/// at once: one lock file each, one heartbeat for all).
#[derive(Debug)]
pub struct WriterLock {
    paths: Vec<PathBuf>,
    /// Dropping it stops the heartbeat thread.
    heartbeat: Option<(mpsc::Sender<()>, std::thread::JoinHandle<()>)>,
}

/// Touches `files` every `interval` until the sender is dropped.
fn heartbeat(
    files: Vec<std::fs::File>,
    interval: Duration,
) -> (mpsc::Sender<()>, std::thread::JoinHandle<()>) {
    let (stop, stopped) = mpsc::channel::<()>();
    let thread = std::thread::spawn(move || {
        while let Err(mpsc::RecvTimeoutError::Timeout) = stopped.recv_timeout(interval) {
            for file in &files {
                let _ = file.set_modified(SystemTime::now());
            }
        }
    });
    (stop, thread)
}

fn holder_text() -> String {
    format!(
        "pid={} host={} started={}\n",
        std::process::id(),
        hostname(),
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0)
    )
}

/// Whether the holder text names a process of this host that no longer runs,
/// or one of another host whose lock (`modified` last) has missed its
/// heartbeats. A lock naming no holder is stale too: locks appear with their
/// holder's text, so it was left by a crash of a pvrkit before that (which
/// created the file first and wrote into it after).
fn is_stale(holder: &str, modified: Option<SystemTime>) -> bool {
    let field = |name: &str| {
        holder
            .split_whitespace()
            .find_map(|part| part.strip_prefix(&format!("{name}=")))
            .map(String::from)
    };
    match (field("pid"), field("host")) {
        (Some(pid), Some(host)) if host == hostname() => {
            !pid.parse().is_ok_and(|pid| crate::process::runs(pid, None))
        }
        (Some(_), Some(_)) => modified
            .and_then(|m| SystemTime::now().duration_since(m).ok())
            .is_some_and(|age| age > STALE_AFTER),
        _ => true,
    }
}

/// The lock file's text and modification time, read through `file`.
fn holder_of(file: &std::fs::File) -> (String, Option<SystemTime>) {
    let mut bytes = Vec::new();
    let text = match std::io::Read::read_to_end(&mut &*file, &mut bytes) {
        Ok(_) => String::from_utf8_lossy(&bytes).into_owned(),
        Err(_) => String::new(),
    };
    (text, file.metadata().and_then(|m| m.modified()).ok())
}

/// The lock file at `path`, open; `None` if there is none (its holder has
/// just finished). Open for writing where it can be: an exclusive `flock` on
/// NFS needs it.
fn open_lock(path: &Path) -> Result<Option<std::fs::File>> {
    let open = |write| {
        std::fs::OpenOptions::new()
            .read(true)
            .write(write)
            .open(path)
    };
    match open(true).or_else(|error| match error.kind() {
        std::io::ErrorKind::PermissionDenied => open(false),
        _ => Err(error),
    }) {
        Ok(file) => Ok(Some(file)),
        Err(error) if error.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(source) => Err(Error::io(path, source)),
    }
}

/// What [`remove_if_stale`] found at a lock's path.
enum Found {
    /// No lock, or not the one judged any more: look again.
    Gone,
    /// A live holder's lock (its text).
    Live(String),
    /// A stale lock, removed by this call (its holder's text).
    Removed(String),
}

/// Removes the lock file at `path` if its holder is gone, so that of any
/// number of processes doing so at once exactly one removes it.
///
/// Reading the holder and then removing by name let two takers both remove:
/// the later one removed the lock the earlier one had just created. Each
/// taker now locks the stale file itself (`flock`, held by one open file at
/// a time, released when its process dies) and removes it only if it is still
/// the file at `path`: the file judged is the file removed, and a taker that
/// waited finds another file (or none) there and looks again, seeing the
/// winner's live lock. Renaming the stale file away picks one winner as well,
/// but the others' renames (judged on the same old file) then move the
/// winner's new lock aside, and while it is away a third process can create
/// its own. On a filesystem without `flock` the lock call fails and the
/// check of the file's identity alone remains.
fn remove_if_stale(path: &Path) -> Result<Found> {
    let Some(file) = open_lock(path)? else {
        return Ok(Found::Gone);
    };
    let (holder, modified) = holder_of(&file);
    let holder = holder.trim().to_string();
    if !is_stale(&holder, modified) {
        return Ok(Found::Live(holder));
    }
    // Held for the few system calls below by whichever taker locks first.
    let _ = file.lock();
    if !is_the_file_at(&file, path) {
        return Ok(Found::Gone);
    }
    match std::fs::remove_file(path) {
        Ok(()) => Ok(Found::Removed(holder)),
        Err(error) if error.kind() == std::io::ErrorKind::NotFound => Ok(Found::Gone),
        Err(source) => Err(Error::io(path, source)),
    }
}

/// Whether `file` is (still) the file that `path` names.
fn is_the_file_at(file: &std::fs::File, path: &Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    match (file.metadata(), std::fs::metadata(path)) {
        (Ok(open), Ok(named)) => open.dev() == named.dev() && open.ino() == named.ino(),
        _ => false,
    }
}

impl WriterLock {
    /// The cache directory's lock.
    pub fn acquire(dir: &Path) -> Result<Self> {
        WriterLock::acquire_file(dir.join(LOCK_FILE))
    }

    /// A lock file of any name (a study's output directory has one too).
    pub fn acquire_file(path: PathBuf) -> Result<Self> {
        WriterLock::acquire_files(vec![path])
    }

    /// Lock files of several outputs, taken in the order given, or none: the
    /// ones taken are released when one is refused.
    pub fn acquire_files(paths: Vec<PathBuf>) -> Result<Self> {
        WriterLock::acquire_beating(paths, HEARTBEAT)
    }

    fn acquire_beating(paths: Vec<PathBuf>, interval: Duration) -> Result<Self> {
        // Dropped on an error, it removes the lock files taken so far.
        let mut held = WriterLock {
            paths: Vec::new(),
            heartbeat: None,
        };
        let mut files = Vec::new();
        for path in paths {
            files.push(take(&path)?);
            held.paths.push(path);
        }
        held.heartbeat = Some(heartbeat(files, interval));
        Ok(held)
    }
}

/// Creates the lock file at `path` (taking over a stale one); returns it open
/// for the heartbeat.
fn take(path: &Path) -> Result<std::fs::File> {
    // A round ends with the lock taken, a live holder's refusal, or a look
    // again after a change another process made (its lock gone, or a stale
    // one taken over by it or by this one).
    for _ in 0..3 {
        // Linked into place with its holder's text: a lock file is never
        // empty, so a crash while taking it cannot leave one that no
        // holder can be read from (and that would never count as stale).
        if crate::atomic::create_new(path, holder_text().as_bytes())? {
            return std::fs::OpenOptions::new()
                .write(true)
                .open(path)
                .map_err(|source| Error::io(path, source));
        }
        match remove_if_stale(path)? {
            Found::Gone => {}
            Found::Removed(holder) => eprintln!(
                "warning: {} was left by a process that no longer runs ({holder}); taking it over",
                path.display()
            ),
            Found::Live(holder) => {
                return Err(Error::CacheLocked {
                    path: path.to_path_buf(),
                    holder,
                })
            }
        }
    }
    Err(Error::CacheLocked {
        path: path.to_path_buf(),
        holder: "another writer took the lock again".into(),
    })
}

impl WriterLock {
    /// The cache directory's lock, waiting for as long as a live process
    /// holds it (saying so once on stderr): how two studies sharing a cache
    /// store take turns, the second finding the first one's work done.
    pub fn acquire_waiting(dir: &Path) -> Result<Self> {
        WriterLock::acquire_file_waiting(dir.join(LOCK_FILE))
    }

    /// The lock file at `path`, waiting as [`WriterLock::acquire_waiting`] does.
    pub fn acquire_file_waiting(path: PathBuf) -> Result<Self> {
        let mut said = false;
        loop {
            match WriterLock::acquire_file(path.clone()) {
                Err(Error::CacheLocked { path, holder }) => {
                    if !said {
                        eprintln!(
                            "{} is held by {holder}; waiting for it to finish",
                            path.display()
                        );
                        said = true;
                    }
                    std::thread::sleep(std::time::Duration::from_millis(500));
                }
                other => return other,
            }
        }
    }
}

/// Removes every lock file under `root` whose holder no longer runs, and
/// returns them with the holder each named. A writer killed after its output
/// was complete leaves its lock behind, and nothing takes it over: a resumed
/// study skips the finished item. Unreadable directories are passed over.
pub fn remove_stale_under(root: &Path) -> Vec<(PathBuf, String)> {
    crate::cleanup::files_under(root, is_lock_name)
        .into_iter()
        .filter_map(|path| match remove_if_stale(&path) {
            Ok(Found::Removed(holder)) => Some((path, holder)),
            _ => None,
        })
        .collect()
}

/// The holder of the lock file at `path`, if a running process holds it.
pub fn live_holder(path: &Path) -> Option<String> {
    let (holder, modified) = holder_of(&open_lock(path).ok()??);
    (!is_stale(&holder, modified)).then(|| holder.trim().to_string())
}

impl Drop for WriterLock {
    fn drop(&mut self) {
        if let Some((stop, thread)) = self.heartbeat.take() {
            drop(stop);
            let _ = thread.join();
        }
        for path in &self.paths {
            let _ = std::fs::remove_file(path);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_writer_is_refused_with_the_holder_named() {
        let dir = tempfile::tempdir().unwrap();
        let first = WriterLock::acquire(dir.path()).unwrap();
        let error = WriterLock::acquire(dir.path()).unwrap_err().to_string();
        assert!(
            error.contains(&format!("pid={}", std::process::id())),
            "{error}"
        );
        drop(first);
        WriterLock::acquire(dir.path()).expect("free again after the first ends");
    }

    fn set_modified(path: &Path, time: SystemTime) {
        let file = std::fs::File::options().write(true).open(path).unwrap();
        file.set_modified(time).unwrap();
    }

    #[test]
    fn another_hosts_lock_is_live_while_it_beats_and_stale_after() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(LOCK_FILE);
        std::fs::write(&path, "pid=1 host=some-other-node started=0\n").unwrap();
        // Just touched: its holder may be running there.
        assert!(live_holder(&path).is_some());
        assert!(matches!(
            WriterLock::acquire(dir.path()),
            Err(Error::CacheLocked { .. })
        ));
        // Untouched for longer than STALE_AFTER: taken over.
        let old = SystemTime::now() - STALE_AFTER - Duration::from_secs(5);
        set_modified(&path, old);
        assert!(live_holder(&path).is_none());
        WriterLock::acquire(dir.path()).expect("a silent holder's lock is taken over");
    }

    #[test]
    fn a_held_lock_beats() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(LOCK_FILE);
        let lock =
            WriterLock::acquire_beating(vec![path.clone()], Duration::from_millis(20)).unwrap();
        let old = SystemTime::now() - Duration::from_secs(3600);
        set_modified(&path, old);
        std::thread::sleep(Duration::from_millis(200));
        let modified = std::fs::metadata(&path).unwrap().modified().unwrap();
        assert!(modified > old + Duration::from_secs(3000), "not touched");
        drop(lock);
        assert!(!path.exists());
    }

    #[test]
    fn several_locks_are_taken_together_or_not_at_all() {
        let dir = tempfile::tempdir().unwrap();
        let [a, b, c] = ["a.lock", "b.lock", "c.lock"].map(|n| dir.path().join(n));
        let held_b = WriterLock::acquire_file(b.clone()).unwrap();
        let error = WriterLock::acquire_files(vec![a.clone(), b.clone(), c.clone()]).unwrap_err();
        assert!(
            matches!(error, Error::CacheLocked { ref path, .. } if *path == b),
            "{error}"
        );
        assert!(
            !a.exists() && !c.exists(),
            "the lock taken before is released"
        );
        drop(held_b);
        let all = WriterLock::acquire_files(vec![a.clone(), b.clone(), c.clone()]).unwrap();
        assert!(a.exists() && b.exists() && c.exists());
        drop(all);
        assert!(!a.exists() && !b.exists() && !c.exists());
    }

    #[test]
    fn a_lock_of_a_zombie_is_taken_over() {
        // A child that has exited and is not reaped yet: a zombie.
        let mut child = std::process::Command::new("true").spawn().unwrap();
        let pid = child.id();
        let stat = Path::new("/proc").join(pid.to_string()).join("stat");
        while !std::fs::read_to_string(&stat).unwrap().contains(") Z ") {
            std::thread::sleep(Duration::from_millis(5));
        }
        let dir = tempfile::tempdir().unwrap();
        let text = format!("pid={pid} host={} started=0\n", hostname());
        std::fs::write(dir.path().join(LOCK_FILE), text).unwrap();
        assert!(live_holder(&dir.path().join(LOCK_FILE)).is_none());
        WriterLock::acquire(dir.path()).expect("a zombie's lock is taken over");
        child.wait().unwrap();
    }

    #[test]
    fn stale_locks_under_a_directory_are_removed_and_live_ones_kept() {
        let dir = tempfile::tempdir().unwrap();
        let deep = dir.path().join("eval/logs/pixels/task");
        std::fs::create_dir_all(&deep).unwrap();
        let dead = deep.join("seed0.jsonl.lock");
        std::fs::write(
            &dead,
            format!("pid=4000000000 host={} started=0\n", hostname()),
        )
        .unwrap();
        let content = deep.join("seed0.jsonl");
        std::fs::write(&content, "{}\n").unwrap();
        let live = WriterLock::acquire(dir.path()).unwrap();
        let removed = remove_stale_under(dir.path());
        assert_eq!(removed.len(), 1, "{removed:?}");
        assert_eq!(removed[0].0, dead);
        assert!(removed[0].1.starts_with("pid=4000000000"), "{removed:?}");
        assert!(!dead.exists() && content.exists());
        assert!(dir.path().join(LOCK_FILE).exists(), "the live lock is kept");
        drop(live);
    }

    #[test]
    fn an_empty_lock_is_taken_over() {
        // What a pvrkit that wrote its holder after creating the file left
        // when killed in between.
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join(LOCK_FILE), "").unwrap();
        assert!(live_holder(&dir.path().join(LOCK_FILE)).is_none());
        WriterLock::acquire(dir.path()).expect("an empty lock is taken over");
    }

    /// Resumers that find one dead holder's lock at the same instant: exactly
    /// one takes it over, every other is refused for the winner's lock.
    #[test]
    fn many_takers_of_one_dead_holders_lock_leave_exactly_one_holder() {
        const TAKERS: usize = 8;
        for round in 0..200 {
            let dir = tempfile::tempdir().unwrap();
            let path = dir.path().join(LOCK_FILE);
            let dead = format!("pid=4000000000 host={} started=0\n", hostname());
            std::fs::write(&path, &dead).unwrap();
            let barrier = std::sync::Barrier::new(TAKERS);
            // Each result is kept (a lock held) until all are in.
            let results: Vec<Result<WriterLock>> = std::thread::scope(|scope| {
                let takers: Vec<_> = (0..TAKERS)
                    .map(|_| {
                        scope.spawn(|| {
                            barrier.wait();
                            WriterLock::acquire_file(path.clone())
                        })
                    })
                    .collect();
                takers.into_iter().map(|t| t.join().unwrap()).collect()
            });
            let holders = results.iter().filter(|r| r.is_ok()).count();
            assert_eq!(holders, 1, "round {round}: {results:?}");
            for refused in results.iter().filter_map(|r| r.as_ref().err()) {
                assert!(
                    matches!(refused, Error::CacheLocked { .. }),
                    "round {round}: {refused}"
                );
            }
            let text = std::fs::read_to_string(&path).unwrap();
            assert!(
                text.starts_with(&format!("pid={} ", std::process::id())),
                "{text}"
            );
        }
    }

    #[test]
    fn a_lock_of_a_dead_process_is_taken_over() {
        let dir = tempfile::tempdir().unwrap();
        let text = format!("pid=4000000000 host={} started=0\n", hostname());
        std::fs::write(dir.path().join(LOCK_FILE), text).unwrap();
        WriterLock::acquire(dir.path()).expect("stale lock taken over");
    }
}
