//! One writer per cache directory: a lock file created exclusively, naming
//! its holder, removed when the writer ends. A lock left by a process that no
//! longer runs on this host is taken over with a warning.

use std::io::Write;
use std::path::{Path, PathBuf};

use crate::{Error, Result};

pub const LOCK_FILE: &str = "_cache.lock";

/// Held while a process writes to a cache directory.
#[derive(Debug)]
pub struct WriterLock {
    path: PathBuf,
}

fn hostname() -> String {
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

/// Whether the holder text names a process of this host that no longer runs.
fn is_stale(holder: &str) -> bool {
    let field = |name: &str| {
        holder
            .split_whitespace()
            .find_map(|part| part.strip_prefix(&format!("{name}=")))
            .map(String::from)
    };
    match (field("pid"), field("host")) {
        (Some(pid), Some(host)) if host == hostname() => !Path::new("/proc").join(pid).exists(),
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
        for _ in 0..2 {
            match std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(&path)
            {
                Ok(mut file) => {
                    file.write_all(holder_text().as_bytes())
                        .map_err(|source| Error::io(&path, source))?;
                    return Ok(WriterLock { path });
                }
                Err(error) if error.kind() == std::io::ErrorKind::AlreadyExists => {
                    let holder = std::fs::read_to_string(&path).unwrap_or_default();
                    if is_stale(&holder) {
                        eprintln!(
                            "warning: {} was left by a process that no longer runs ({}); taking it over",
                            path.display(),
                            holder.trim()
                        );
                        std::fs::remove_file(&path).map_err(|source| Error::io(&path, source))?;
                        continue;
                    }
                    return Err(Error::CacheLocked {
                        path,
                        holder: holder.trim().to_string(),
                    });
                }
                Err(source) => return Err(Error::io(&path, source)),
            }
        }
        Err(Error::CacheLocked {
            path,
            holder: "another writer took the lock again".into(),
        })
    }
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

/// The holder of the lock file at `path`, if a running process holds it.
pub fn live_holder(path: &Path) -> Option<String> {
    let holder = std::fs::read_to_string(path).ok()?;
    (!is_stale(&holder)).then(|| holder.trim().to_string())
}

impl Drop for WriterLock {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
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

    #[test]
    fn a_lock_of_a_dead_process_is_taken_over() {
        let dir = tempfile::tempdir().unwrap();
        let text = format!("pid=4000000000 host={} started=0\n", hostname());
        std::fs::write(dir.path().join(LOCK_FILE), text).unwrap();
        WriterLock::acquire(dir.path()).expect("stale lock taken over");
    }
}
