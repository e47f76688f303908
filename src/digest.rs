//! Content hashes: the SHA-256 of source episodes and weights files, which
//! make the cache incremental and its key exact.

use std::path::Path;

use sha2::{Digest, Sha256};

use crate::{Error, Result};

/// SHA-256 of a file's bytes, lower-case hex. Remembered for the process
/// while the file's size and modification time stay the same: a study checks
/// its checkpoints (hundreds of megabytes each) and then locates its caches
/// by the same hashes.
pub fn file_sha256(path: &Path) -> Result<String> {
    use std::collections::HashMap;
    use std::sync::{Mutex, OnceLock};
    type Stamp = (std::path::PathBuf, u64, Option<std::time::SystemTime>);
    static SEEN: OnceLock<Mutex<HashMap<Stamp, String>>> = OnceLock::new();
    let mut file = std::fs::File::open(path).map_err(|source| Error::io(path, source))?;
    let metadata = file.metadata().map_err(|source| Error::io(path, source))?;
    let stamp = (path.to_path_buf(), metadata.len(), metadata.modified().ok());
    let seen = SEEN.get_or_init(Default::default);
    if let Some(hash) = seen.lock().ok().and_then(|seen| seen.get(&stamp).cloned()) {
        return Ok(hash);
    }
    let mut hasher = Sha256::new();
    std::io::copy(&mut file, &mut hasher).map_err(|source| Error::io(path, source))?;
    let hash = hex::encode(hasher.finalize());
    if let Ok(mut seen) = seen.lock() {
        seen.insert(stamp, hash.clone());
    }
    Ok(hash)
}
