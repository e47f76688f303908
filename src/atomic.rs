//! Writing a file so that readers see either the old content or the new,
//! never half of it, whatever happens to the writer: a temp file in the same
//! directory, synced, then renamed over the target.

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
    let dir = match path.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => dir,
        _ => Path::new("."),
    };
    let mut temp = tempfile::Builder::new()
        .prefix(".tmp-")
        .tempfile_in(dir)
        .map_err(|source| Error::io(dir, source))?;
    // On failure the temp file is removed when `temp` drops: nothing partial stays.
    write_all(&mut temp, bytes).map_err(|source| Error::io(path, source))?;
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
    temp.persist(path)
        .map_err(|error| Error::io(path, error.error))?;
    Ok(())
}

/// The text of `path`, or `None` if there is no such file.
pub fn read_if_exists(path: &Path) -> Result<Option<String>> {
    match std::fs::read_to_string(path) {
        Ok(text) => Ok(Some(text)),
        Err(error) if error.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(error) => Err(Error::io(path, error)),
    }
}
