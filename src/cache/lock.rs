//! One writer per cache directory (and per run directory, evaluation log,
//! study): a lock file created exclusively with its holder's name in it,
//! removed when the writer ends. A lock left by a process that no
//! longer runs on this host is taken over with a warning. A holder on another
//! host (a Ray node, over shared storage) cannot be asked whether it runs: it
//! touches its lock every [`HEARTBEAT`], and a lock of another host untouched
//! for [`STALE_AFTER`] is taken over.

use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::{Duration, SystemTime};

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

/// This machine's name (for lock holders and timing records).
pub(crate) fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|name| name.trim().to_string())
        .unwrap_or_else(|_| "unknown-host".into())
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
        (Some(pid), Some(host)) if host == hostname() => !runs(&pid),
        (Some(_), Some(_)) => modified
            .and_then(|m| SystemTime::now().duration_since(m).ok())
            .is_some_and(|age| age > STALE_AFTER),
        _ => true,
    }
}

/// Whether process `pid` of this host runs. A zombie does not: it is dead,
/// holds no file, and waits only for its parent (or, orphaned, for an init
/// that may never reap it) to read its exit status.
fn runs(pid: &str) -> bool {
    let Ok(pid) = pid.parse::<u32>() else {
        return false;
    };
    let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
        return false;
    };
    // The state follows the command name, which is in parentheses.
    let state = stat
        .rsplit_once(')')
        .and_then(|(_, rest)| rest.split_whitespace().next());
    !matches!(state, Some("Z" | "X"))
}

/// The lock file's text and modification time; `None` if there is no lock
/// file (its holder has just finished).
fn read_holder(path: &Path) -> Option<(String, Option<SystemTime>)> {
    let text = match std::fs::read(path) {
        Ok(bytes) => String::from_utf8_lossy(&bytes).into_owned(),
        Err(error) if error.kind() == std::io::ErrorKind::NotFound => return None,
        Err(_) => String::new(),
    };
    Some((
        text,
        std::fs::metadata(path).and_then(|m| m.modified()).ok(),
    ))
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
    for _ in 0..2 {
        // Linked into place with its holder's text: a lock file is never
        // empty, so a crash while taking it cannot leave one that no
        // holder can be read from (and that would never count as stale).
        if crate::atomic::create_new(path, holder_text().as_bytes())? {
            return std::fs::OpenOptions::new()
                .write(true)
                .open(path)
                .map_err(|source| Error::io(path, source));
        }
        let Some((holder, modified)) = read_holder(path) else {
            continue;
        };
        if is_stale(&holder, modified) {
            eprintln!(
                "warning: {} was left by a process that no longer runs ({}); taking it over",
                path.display(),
                holder.trim()
            );
            match std::fs::remove_file(path) {
                Ok(()) => {}
                // Another process took it over first; try again.
                Err(error) if error.kind() == std::io::ErrorKind::NotFound => {}
                Err(source) => return Err(Error::io(path, source)),
            }
            continue;
        }
        return Err(Error::CacheLocked {
            path: path.to_path_buf(),
            holder: holder.trim().to_string(),
        });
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
        let mut said = false;
        loop {
            match WriterLock::acquire(dir) {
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
    let mut removed = Vec::new();
    let mut pending = vec![root.to_path_buf()];
    while let Some(dir) = pending.pop() {
        let Ok(entries) = std::fs::read_dir(&dir) else {
            continue;
        };
        for entry in entries.flatten() {
            let Ok(kind) = entry.file_type() else {
                continue;
            };
            let path = entry.path();
            if kind.is_dir() {
                pending.push(path);
            } else if kind.is_file() && is_lock_name(&entry.file_name()) {
                let Some((holder, modified)) = read_holder(&path) else {
                    continue;
                };
                if is_stale(&holder, modified) && std::fs::remove_file(&path).is_ok() {
                    removed.push((path, holder.trim().to_string()));
                }
            }
        }
    }
    removed.sort();
    removed
}

/// The holder of the lock file at `path`, if a running process holds it.
pub fn live_holder(path: &Path) -> Option<String> {
    let (holder, modified) = read_holder(path)?;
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

    #[test]
    fn a_lock_of_a_dead_process_is_taken_over() {
        let dir = tempfile::tempdir().unwrap();
        let text = format!("pid=4000000000 host={} started=0\n", hostname());
        std::fs::write(dir.path().join(LOCK_FILE), text).unwrap();
        WriterLock::acquire(dir.path()).expect("stale lock taken over");
    }
}
