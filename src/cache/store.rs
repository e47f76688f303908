//! A cache store: a directory of caches that studies share (`[cache] root`),
//! each at `<root>/<pvr>-<id>` (`store_dir`). Every study run notes its use of
//! a cache in the cache's `_uses/` (ignored by Parquet readers, like every
//! name starting with `_`), which `pvrkit cache ls` shows; `pvrkit cache gc`
//! removes the caches that no study named on its command line uses.

use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::{Cache, LOCK_FILE};
use crate::{Error, Result};

/// The directory of use records in a cache.
pub const USES_DIR: &str = "_uses";

/// One study's use of a cache.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Use {
    pub study: String,
    /// The study file: relative to the `_uses/` directory in the file
    /// (`stored_path`), resolved when read.
    pub file: PathBuf,
    /// Where it was when the study ran (a hint).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub file_hint: Option<PathBuf>,
    /// Seconds since the Unix epoch of the study's latest run.
    pub last_run: u64,
}

/// Notes that the study `name` (file `file`) uses the cache in `dir`.
pub fn record_use(dir: &Path, name: &str, file: &Path) -> Result<()> {
    let file = std::path::absolute(file).unwrap_or_else(|_| file.to_path_buf());
    let uses = dir.join(USES_DIR);
    crate::atomic::create_dir_all(&uses)?;
    let digest = Sha256::digest(file.display().to_string().as_bytes());
    let (stored, hint) = crate::stored_path::store(&file, &uses);
    let record = Use {
        study: name.to_string(),
        file: stored,
        file_hint: Some(hint),
        last_run: SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0, |d| d.as_secs()),
    };
    crate::atomic::write_json(
        &uses.join(format!("{}.json", hex::encode(&digest[..8]))),
        &record,
    )
}

/// A cache found in a store.
#[derive(Clone, Debug)]
pub struct StoredCache {
    pub cache: Cache,
    pub episodes: usize,
    /// Bytes of every file in the directory.
    pub bytes: u64,
    pub uses: Vec<Use>,
}

impl StoredCache {
    /// The latest run of a study that used it.
    pub fn last_use(&self) -> Option<u64> {
        self.uses.iter().map(|u| u.last_run).max()
    }
}

/// The caches in `root`, by directory; what is not a cache is left out, with
/// a line in the second list saying why.
pub fn list(root: &Path) -> Result<(Vec<StoredCache>, Vec<String>)> {
    let mut found = Vec::new();
    let mut skipped = Vec::new();
    let entries = std::fs::read_dir(root).map_err(|source| Error::io(root, source))?;
    let mut dirs: Vec<PathBuf> = entries
        .filter_map(|entry| entry.ok().map(|e| e.path()))
        .filter(|path| path.is_dir())
        .collect();
    dirs.sort();
    for dir in dirs {
        let cache = match Cache::open(&dir) {
            Ok(cache) => cache,
            Err(error) => {
                skipped.push(error.to_string());
                continue;
            }
        };
        let episodes = cache.stored()?.len();
        let mut uses = Vec::new();
        if let Ok(entries) = std::fs::read_dir(dir.join(USES_DIR)) {
            for entry in entries.flatten() {
                let text = std::fs::read_to_string(entry.path()).unwrap_or_default();
                if let Ok(mut record) = serde_json::from_str::<Use>(&text) {
                    record.file = crate::stored_path::resolve(
                        &record.file,
                        &dir.join(USES_DIR),
                        record.file_hint.as_deref(),
                    );
                    uses.push(record);
                }
            }
        }
        uses.sort_by(|a, b| a.file.cmp(&b.file));
        found.push(StoredCache {
            bytes: directory_bytes(&dir),
            cache,
            episodes,
            uses,
        });
    }
    Ok((found, skipped))
}

/// The caches of `root` that are not in `keep` (directories, compared after
/// resolving links and `..`).
pub fn unused(root: &Path, keep: &[PathBuf]) -> Result<Vec<StoredCache>> {
    let canonical = |path: &Path| path.canonicalize().unwrap_or_else(|_| path.to_path_buf());
    let keep: Vec<PathBuf> = keep.iter().map(|p| canonical(p)).collect();
    Ok(list(root)?
        .0
        .into_iter()
        .filter(|stored| !keep.contains(&canonical(&stored.cache.dir)))
        .collect())
}

/// Deletes a cache directory, unless a live process holds its lock (or the
/// lock of one of its shards' writers).
pub fn remove(stored: &StoredCache) -> Result<()> {
    let dir = &stored.cache.dir;
    let locks = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .map(|entry| entry.path())
        .filter(|path| {
            path.file_name().is_some_and(|name| {
                super::is_lock_name(name) && name.to_string_lossy().starts_with("_cache")
            })
        });
    for lock in std::iter::once(dir.join(LOCK_FILE)).chain(locks) {
        if let Some(holder) = super::live_holder(&lock) {
            return Err(Error::CacheLocked { path: lock, holder });
        }
    }
    std::fs::remove_dir_all(dir).map_err(|source| Error::io(dir, source))
}

fn directory_bytes(dir: &Path) -> u64 {
    let mut total = 0;
    let mut pending = vec![dir.to_path_buf()];
    while let Some(dir) = pending.pop() {
        for entry in std::fs::read_dir(&dir).into_iter().flatten().flatten() {
            let path = entry.path();
            if path.is_dir() {
                pending.push(path);
            } else {
                total += entry.metadata().map_or(0, |m| m.len());
            }
        }
    }
    total
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cache::CacheKey;

    fn key(pvr: &str) -> CacheKey {
        CacheKey {
            pvr: pvr.into(),
            weights_sha256: None,
            preprocessing: serde_json::json!({}),
            camera: "corner".into(),
            image_size: (64, 64),
            render_quality: "fast".into(),
        }
    }

    #[test]
    fn lists_caches_with_their_uses_and_finds_the_unused() {
        let root = tempfile::tempdir().unwrap();
        let a = crate::cache::store_dir(root.path(), &key("pixels"), Some("0123456789abcdef"));
        let b = crate::cache::store_dir(
            root.path(),
            &key("random-resnet18"),
            Some("0123456789abcdef"),
        );
        for (dir, pvr) in [(&a, "pixels"), (&b, "random-resnet18")] {
            Cache::open_or_create(
                dir,
                &key(pvr),
                3,
                Path::new("archive"),
                Some("0123456789abcdef"),
            )
            .unwrap();
        }
        std::fs::create_dir(root.path().join("stray")).unwrap();
        record_use(&a, "demo", Path::new("/studies/demo.toml")).unwrap();
        record_use(&a, "demo", Path::new("/studies/demo.toml")).unwrap();
        record_use(&a, "other", Path::new("/studies/other.toml")).unwrap();

        let (caches, skipped) = list(root.path()).unwrap();
        assert_eq!(caches.len(), 2);
        assert_eq!(skipped.len(), 1, "{skipped:?}");
        assert_eq!(caches[0].cache.dir, a);
        assert_eq!(caches[0].uses.len(), 2, "one record per study file");
        assert!(caches[0].last_use().is_some() && caches[1].last_use().is_none());
        let studies: Vec<&str> = caches[0].uses.iter().map(|u| u.study.as_str()).collect();
        assert_eq!(studies, ["demo", "other"]);

        let unused = unused(root.path(), std::slice::from_ref(&a)).unwrap();
        assert_eq!(unused.len(), 1);
        assert_eq!(unused[0].cache.dir, b);
        remove(&unused[0]).unwrap();
        assert!(!b.exists() && a.exists());
    }
}
