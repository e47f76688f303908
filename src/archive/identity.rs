//! An archive's identity: `_archive.json` in its root, holding an id made
//! once, when the archive is first recorded into (or first used by a study,
//! for an archive recorded before pvrkit wrote one). A copy or a move keeps
//! the id; caches name the archive they were encoded from by it, so two
//! studies over one archive find the same caches wherever the archive lies.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// The identity file, in the archive's root.
pub const IDENTITY_FILE: &str = "_archive.json";

#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Identity {
    /// 16 hex digits, unique per archive.
    pub id: String,
    /// The pvrkit version that made the id.
    pub pvrkit_version: String,
}

/// The archive's identity, `None` if it has none yet.
pub fn read(root: &Path) -> Result<Option<Identity>> {
    let path = root.join(IDENTITY_FILE);
    let Some(text) = crate::atomic::read_if_exists(&path)? else {
        return Ok(None);
    };
    let identity: Identity = serde_json::from_str(&text).map_err(|error| Error::NotAnArchive {
        path: path.clone(),
        reason: format!("{IDENTITY_FILE} does not parse ({error}); delete it to make a new one"),
    })?;
    if identity.id.len() != 16 || !identity.id.chars().all(|c| c.is_ascii_hexdigit()) {
        return Err(Error::NotAnArchive {
            path,
            reason: format!("the id {:?} is not 16 hex digits", identity.id),
        });
    }
    Ok(Some(identity))
}

/// The archive's identity, made (with the directory) if it has none.
pub fn ensure(root: &Path) -> Result<Identity> {
    if let Some(identity) = read(root)? {
        return Ok(identity);
    }
    crate::atomic::create_dir_all(root)?;
    let identity = Identity {
        id: fresh_id(root),
        pvrkit_version: crate::VERSION.to_string(),
    };
    // Linked into place: of two processes making one at once, one id wins
    // and both return it.
    let text = serde_json::to_string_pretty(&identity).unwrap_or_default() + "\n";
    let path = root.join(IDENTITY_FILE);
    if crate::atomic::create_new(&path, text.as_bytes())? {
        return Ok(identity);
    }
    read(root)?.ok_or_else(|| Error::NotAnArchive {
        path,
        reason: format!("{IDENTITY_FILE} vanished while it was being made"),
    })
}

/// An id no other archive has: a hash of the place and the moment.
fn fresh_id(root: &Path) -> String {
    use sha2::{Digest, Sha256};
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    let host = crate::process::hostname();
    let seed = format!(
        "{}|{host}|{}|{now}|{}",
        std::path::absolute(root)
            .unwrap_or_else(|_| root.to_path_buf())
            .display(),
        std::process::id(),
        rand::random::<u64>()
    );
    hex::encode(&Sha256::digest(seed.as_bytes())[..8])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_archive_gets_one_id_that_survives_a_move() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("archive");
        assert_eq!(read(&root).unwrap(), None);
        let made = ensure(&root).unwrap();
        assert_eq!(made.id.len(), 16);
        assert_eq!(ensure(&root).unwrap(), made, "made once");
        let moved = dir.path().join("moved");
        std::fs::rename(&root, &moved).unwrap();
        assert_eq!(read(&moved).unwrap(), Some(made));
        let other = ensure(&dir.path().join("other")).unwrap();
        assert_ne!(other.id, read(&moved).unwrap().unwrap().id);
        std::fs::write(moved.join(IDENTITY_FILE), "{").unwrap();
        let error = read(&moved).unwrap_err().to_string();
        assert!(
            error.contains("_archive.json") && error.contains("delete it"),
            "{error}"
        );
    }
}
