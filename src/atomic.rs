//! Writing a file so that readers see either the old content or the new,
//! never half of it, whatever happens to the writer: a temp file in the same
//! directory, synced, then renamed over the target.
//!
//! Two faults can be injected here for the tests (docs/RELIABILITY.md), each
//! by an environment variable read once, and costing nothing when unset: a
//! full disk ([`DISK_FULL_AFTER_ENV`]) and the process killed at its k-th
//! write ([`KILL_AT_WRITE_ENV`]).

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::OnceLock;

use crate::{Error, Result};

/// Fault injection for the tests (docs/RELIABILITY.md): with
/// `PVRKIT_FAULT_DISK_FULL_AFTER=N` set, this module writes as onto a disk
/// that is full once the process has written N bytes through it.
pub const DISK_FULL_AFTER_ENV: &str = "PVRKIT_FAULT_DISK_FULL_AFTER";

/// Bytes written through this module, counted only under fault injection.
static WRITTEN: AtomicU64 = AtomicU64::new(0);

fn disk_full_after() -> Option<u64> {
    static LIMIT: OnceLock<Option<u64>> = OnceLock::new();
    *LIMIT.get_or_init(|| std::env::var(DISK_FULL_AFTER_ENV).ok()?.parse().ok())
}

/// Fault injection for the crash tests: with `PVRKIT_FAULT_KILL_AT_WRITE=K`
/// or `K:PHASE` set, the process sends itself SIGKILL at its K-th atomic
/// write (counted from 1) in PHASE: `during-write` (half the bytes in the temp
/// file), `before-rename` (the default: the temp file complete and synced) or
/// `after-rename` (the file under its final name, before the caller goes on);
/// [`create_new`]'s link counts as its rename.
/// Only this process dies, as in a crash of it; a Python child it waits on
/// at that moment would be left running, and none is at any write. While it
/// is set, every write is traced on stderr (`fault injection: write K: PATH`).
pub const KILL_AT_WRITE_ENV: &str = "PVRKIT_FAULT_KILL_AT_WRITE";

/// Where in a write [`KILL_AT_WRITE_ENV`] kills the process.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum KillPhase {
    DuringWrite,
    BeforeRename,
    AfterRename,
}

impl KillPhase {
    pub const ALL: [KillPhase; 3] = [
        KillPhase::DuringWrite,
        KillPhase::BeforeRename,
        KillPhase::AfterRename,
    ];

    pub fn name(self) -> &'static str {
        match self {
            KillPhase::DuringWrite => "during-write",
            KillPhase::BeforeRename => "before-rename",
            KillPhase::AfterRename => "after-rename",
        }
    }
}

/// The value of [`KILL_AT_WRITE_ENV`]: `K` or `K:PHASE`.
pub fn parse_kill_at_write(value: &str) -> std::result::Result<(u64, KillPhase), String> {
    let (count, phase) = value.split_once(':').unwrap_or((value, "before-rename"));
    let count = count
        .parse::<u64>()
        .ok()
        .filter(|&k| k > 0)
        .ok_or_else(|| {
            format!("{KILL_AT_WRITE_ENV}={value}: the write's number must be 1 or more")
        })?;
    let phase = KillPhase::ALL
        .into_iter()
        .find(|p| p.name() == phase)
        .ok_or_else(|| {
            format!(
                "{KILL_AT_WRITE_ENV}={value}: the phase must be during-write, before-rename or after-rename"
            )
        })?;
    Ok((count, phase))
}

/// Atomic writes begun, counted only under [`KILL_AT_WRITE_ENV`].
static WRITES: AtomicU64 = AtomicU64::new(0);

fn kill_at_write() -> Result<Option<(u64, KillPhase)>> {
    static AT: OnceLock<std::result::Result<Option<(u64, KillPhase)>, String>> = OnceLock::new();
    AT.get_or_init(|| match std::env::var(KILL_AT_WRITE_ENV) {
        Ok(value) => parse_kill_at_write(&value).map(Some),
        Err(_) => Ok(None),
    })
    .clone()
    .map_err(Error::InvalidArgument)
}

/// Kills this process if `write` (its number) is the one to die at, in `phase`.
fn maybe_kill(write: Option<u64>, phase: KillPhase) -> Result<()> {
    if let (Some(write), Some((at, at_phase))) = (write, kill_at_write()?) {
        if write == at && phase == at_phase {
            // SAFETY: kill and getpid take plain integers and touch no memory.
            unsafe {
                libc::kill(libc::getpid(), libc::SIGKILL);
            }
        }
    }
    Ok(())
}

/// Writes `bytes` to `file`, or as much as the injected full disk takes and
/// then the error the kernel gives on a full disk.
fn write_all(file: &mut impl std::io::Write, bytes: &[u8]) -> std::io::Result<()> {
    let Some(limit) = disk_full_after() else {
        return file.write_all(bytes);
    };
    let before = WRITTEN.fetch_add(bytes.len() as u64, Ordering::SeqCst);
    let room = limit.saturating_sub(before).min(bytes.len() as u64) as usize;
    file.write_all(&bytes[..room])?;
    if room < bytes.len() {
        const ENOSPC: i32 = 28;
        return Err(std::io::Error::from_raw_os_error(ENOSPC));
    }
    Ok(())
}

/// Writes `value` to `path` as pretty JSON with a final newline, atomically.
pub fn write_json(path: &Path, value: &impl serde::Serialize) -> Result<()> {
    let text = serde_json::to_string_pretty(value)
        .map_err(|error| Error::InvalidArgument(format!("{}: {error}", path.display())))?;
    write_atomically(path, (text + "\n").as_bytes())
}

/// Writes `bytes` to `path` atomically. The file is readable by everyone who
/// can read the directory (temp files start out private).
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<()> {
    place(path, bytes, Placing::Rename).map(|_| ())
}

/// Creates `path` holding `bytes` unless a file of that name exists
/// (`Ok(false)`). Linked into place: a link, unlike a rename, fails if the
/// name exists, so the file appears complete or not at all, and of two
/// processes creating it at once exactly one succeeds.
pub fn create_new(path: &Path, bytes: &[u8]) -> Result<bool> {
    place(path, bytes, Placing::Link)
}

/// How a complete temp file takes its final name.
#[derive(Clone, Copy, PartialEq)]
enum Placing {
    /// Over whatever file has the name.
    Rename,
    /// Only if no file has it.
    Link,
}

/// Writes `bytes` to a temp file beside `path`, syncs it and gives it the
/// name; `false` if linking found the name taken.
fn place(path: &Path, bytes: &[u8], placing: Placing) -> Result<bool> {
    let write = kill_at_write()?.map(|_| WRITES.fetch_add(1, Ordering::SeqCst) + 1);
    if let Some(write) = write {
        // The trace the crash tests count writes by and name a kill's file with.
        eprintln!("fault injection: write {write}: {}", path.display());
    }
    let dir = match path.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => dir,
        _ => Path::new("."),
    };
    let mut temp = tempfile::Builder::new()
        .prefix(temp_prefix())
        .tempfile_in(dir)
        .map_err(|source| Error::io(dir, without_temp_path(source)))?;
    // On failure the temp file is removed when `temp` drops: nothing partial stays.
    let (first, rest) = bytes.split_at(if write.is_some() { bytes.len() / 2 } else { 0 });
    write_all(&mut temp, first).map_err(|source| Error::io(path, source))?;
    maybe_kill(write, KillPhase::DuringWrite)?;
    write_all(&mut temp, rest).map_err(|source| Error::io(path, source))?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        temp.as_file()
            .set_permissions(std::fs::Permissions::from_mode(0o644))
            .map_err(|source| Error::io(path, source))?;
    }
    temp.as_file()
        .sync_all()
        .map_err(|source| Error::io(path, source))?;
    maybe_kill(write, KillPhase::BeforeRename)?;
    let placed = match placing {
        Placing::Rename => {
            temp.persist(path)
                .map_err(|error| Error::io(path, error.error))?;
            true
        }
        Placing::Link => match std::fs::hard_link(temp.path(), path) {
            Ok(()) => true,
            Err(error) if error.kind() == std::io::ErrorKind::AlreadyExists => false,
            Err(error) => return Err(Error::io(path, error)),
        },
    };
    maybe_kill(write, KillPhase::AfterRename)?;
    Ok(placed)
}

/// tempfile's errors end in ` at path "<the temp file's random name>"`, a
/// file the user never sees: the caller names the directory instead.
fn without_temp_path(error: std::io::Error) -> std::io::Error {
    match error.to_string().split_once(" at path ") {
        Some((cause, _)) => std::io::Error::new(error.kind(), cause.to_string()),
        None => error,
    }
}

/// The names this module's temp files start with: never a final name, so no
/// reader takes one for output (a killed writer leaves its temp file behind).
pub const TEMP_PREFIX: &str = ".tmp-";

/// Whether `name` is a temp file of this module.
pub fn is_temp_name(name: &std::ffi::OsStr) -> bool {
    name.to_str()
        .is_some_and(|name| name.starts_with(TEMP_PREFIX))
}

/// This process's temp file names begin `.tmp-<pid>-<start>-<host>-` (a
/// random part follows): its pid, its start ([`process::start_ticks`], 0
/// where unknown) and its host (8 hex digits of the host name's SHA-256, so
/// that any host name fits a file name), which is what
/// [`temp_writer_is_gone`] asks whether it still runs.
///
/// [`process::start_ticks`]: crate::process::start_ticks
pub fn temp_prefix() -> &'static str {
    static PREFIX: OnceLock<String> = OnceLock::new();
    PREFIX.get_or_init(|| {
        let pid = std::process::id();
        let started = crate::process::start_ticks(pid).unwrap_or(0);
        let host = host_tag(&crate::process::hostname());
        format!("{TEMP_PREFIX}{pid}-{started}-{host}-")
    })
}

fn host_tag(host: &str) -> String {
    use sha2::Digest;
    hex::encode(&sha2::Sha256::digest(host.as_bytes())[..4])
}

/// How long a temp file whose writer cannot be asked whether it runs (one of
/// another host, over shared storage, or one a pvrkit named before the writer
/// was in the name) must have been left untouched to count as a dead
/// writer's. A writer writes its temp file from start to end in one go (a
/// few seconds, minutes for the largest), so a day is generous, also for the
/// clocks of two hosts that differ.
pub const UNASKABLE_TEMP_AGE: std::time::Duration = std::time::Duration::from_secs(24 * 3600);

/// Whether the writer of the temp file `name` (modified last at `modified`)
/// is gone: a process of this host that no longer runs (or a later one has
/// its pid), or, when it cannot be asked, untouched for [`UNASKABLE_TEMP_AGE`].
pub fn temp_writer_is_gone(
    name: &std::ffi::OsStr,
    modified: Option<std::time::SystemTime>,
) -> bool {
    let writer = name
        .to_str()
        .and_then(|name| name.strip_prefix(TEMP_PREFIX))
        .and_then(|rest| {
            let mut parts = rest.splitn(4, '-');
            let pid: u32 = parts.next()?.parse().ok()?;
            let started: u64 = parts.next()?.parse().ok()?;
            let host = parts.next()?;
            parts.next()?;
            Some((pid, started, host))
        });
    match writer {
        Some((pid, started, host)) if host == host_tag(&crate::process::hostname()) => {
            !crate::process::runs(pid, (started != 0).then_some(started))
        }
        _ => modified
            .and_then(|at| std::time::SystemTime::now().duration_since(at).ok())
            .is_some_and(|age| age > UNASKABLE_TEMP_AGE),
    }
}

/// Creates the directory `dir` and its parents, as output directories are
/// made: where a file is in the way, the error names it as such (the bare
/// OS error would be "File exists" or "Not a directory").
pub fn create_dir_all(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|source| {
        // An entry that is no directory: a file, or a link to none.
        let in_the_way = dir
            .ancestors()
            .find(|at| at.symlink_metadata().is_ok() && !at.is_dir());
        match in_the_way {
            Some(file) => Error::NotADirectory {
                path: file.to_path_buf(),
                wanted: dir.to_path_buf(),
            },
            None => Error::io(dir, source),
        }
    })
}

/// The text of `path`, or `None` if there is no such file.
pub fn read_if_exists(path: &Path) -> Result<Option<String>> {
    match std::fs::read_to_string(path) {
        Ok(text) => Ok(Some(text)),
        Err(error) if error.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(error) => Err(Error::io(path, error)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_kill_point_is_a_write_number_and_a_phase() {
        assert_eq!(parse_kill_at_write("3"), Ok((3, KillPhase::BeforeRename)));
        assert_eq!(
            parse_kill_at_write("12:after-rename"),
            Ok((12, KillPhase::AfterRename))
        );
        assert_eq!(
            parse_kill_at_write("1:during-write"),
            Ok((1, KillPhase::DuringWrite))
        );
        for bad in ["0", "x", "2:later", "-1:before-rename", ""] {
            let error = parse_kill_at_write(bad).unwrap_err();
            assert!(error.contains(KILL_AT_WRITE_ENV), "{error}");
        }
    }

    #[test]
    fn a_temp_file_is_a_dead_writers_only_when_its_writer_is_gone() {
        use std::ffi::OsStr;
        use std::time::{Duration, SystemTime};
        let now = Some(SystemTime::now());
        let old = Some(SystemTime::now() - UNASKABLE_TEMP_AGE - Duration::from_secs(60));
        let mine = format!("{}AbC123", temp_prefix());
        assert!(
            !temp_writer_is_gone(OsStr::new(&mine), old),
            "this process runs"
        );
        let here = host_tag(&crate::process::hostname());
        let dead = format!("{TEMP_PREFIX}4000000000-5-{here}-AbC123");
        assert!(temp_writer_is_gone(OsStr::new(&dead), now));
        // This process's pid with another start: a later process than the writer.
        let started = crate::process::start_ticks(std::process::id()).unwrap();
        let reused = format!(
            "{TEMP_PREFIX}{}-{}-{here}-AbC123",
            std::process::id(),
            started + 1
        );
        assert!(temp_writer_is_gone(OsStr::new(&reused), now));
        // Another host's, or a name without its writer: by age only.
        for name in [
            format!("{TEMP_PREFIX}4000000000-5-0badc0de-AbC123"),
            format!("{TEMP_PREFIX}AbC123"),
        ] {
            assert!(!temp_writer_is_gone(OsStr::new(&name), now), "{name}");
            assert!(temp_writer_is_gone(OsStr::new(&name), old), "{name}");
        }
    }

    #[test]
    fn create_new_makes_the_file_once_and_leaves_no_temp_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("once");
        assert!(create_new(&path, b"first\n").unwrap());
        assert!(!create_new(&path, b"second\n").unwrap());
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "first\n");
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, ["once"]);
    }
}
