//! Writing a file so that readers see either the old content or the new,
//! never half of it, whatever happens to the writer: a temp file in the same
//! directory, synced, then renamed over the target.

use std::path::Path;

use crate::{Error, Result};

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
    std::io::Write::write_all(&mut temp, bytes).map_err(|source| Error::io(path, source))?;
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
