//! What killed writers leave behind, removed: the temp files (`.tmp-*`, see
//! [`crate::atomic::temp_prefix`]) of writers that no longer run, never a
//! live writer's. `study run` clears them under its lock, over its output and
//! the caches it uses; `cache gc` over its store. (Stale locks are
//! [`crate::cache::remove_stale_under`]'s.)

use std::ffi::OsStr;
use std::path::{Path, PathBuf};

use crate::executor::Observer;

/// The files under `root`, at any depth, whose names `wanted` picks, sorted.
/// Links are not followed; unreadable directories are passed over.
pub(crate) fn files_under(root: &Path, wanted: impl Fn(&OsStr) -> bool) -> Vec<PathBuf> {
    let mut found = Vec::new();
    let mut pending = vec![root.to_path_buf()];
    while let Some(dir) = pending.pop() {
        let Ok(entries) = std::fs::read_dir(&dir) else {
            continue;
        };
        for entry in entries.flatten() {
            let Ok(kind) = entry.file_type() else {
                continue;
            };
            if kind.is_dir() {
                pending.push(entry.path());
            } else if kind.is_file() && wanted(&entry.file_name()) {
                found.push(entry.path());
            }
        }
    }
    found.sort();
    found
}

/// The temp files under `root` whose writers are gone
/// ([`crate::atomic::temp_writer_is_gone`]).
pub fn temp_files_of_dead_writers(root: &Path) -> Vec<PathBuf> {
    files_under(root, crate::atomic::is_temp_name)
        .into_iter()
        .filter(|path| {
            let modified = path.metadata().and_then(|m| m.modified()).ok();
            path.file_name()
                .is_some_and(|name| crate::atomic::temp_writer_is_gone(name, modified))
        })
        .collect()
}

/// Removes the temp files under `root` whose writers are gone, and returns
/// them (one another process removed first, or that cannot be removed, is
/// not among them).
pub fn remove_temp_files_of_dead_writers(root: &Path) -> Vec<PathBuf> {
    temp_files_of_dead_writers(root)
        .into_iter()
        .filter(|path| std::fs::remove_file(path).is_ok())
        .collect()
}

/// `study run`'s clearing, at its start under the study's lock: the temp
/// files of dead writers under each of `roots` (its output and its caches),
/// with a note for each.
pub fn clear_temp_files_of_dead_writers(
    roots: impl IntoIterator<Item = impl AsRef<Path>>,
    observer: &mut dyn Observer,
) {
    for root in roots {
        for path in remove_temp_files_of_dead_writers(root.as_ref()) {
            observer.note(&format!(
                "removed {}, a temp file of a writer that no longer runs",
                path.display()
            ));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::atomic::{temp_prefix, TEMP_PREFIX};

    #[test]
    fn dead_writers_temp_files_are_removed_and_live_ones_kept() {
        let dir = tempfile::tempdir().unwrap();
        let deep = dir.path().join("cache/drawer-open/train");
        std::fs::create_dir_all(&deep).unwrap();
        // This process's (live) and one of a pid that no process has.
        let live = deep.join(format!("{}AbC123", temp_prefix()));
        let mine = temp_prefix().trim_start_matches(TEMP_PREFIX);
        let host_tag = mine.trim_end_matches('-').rsplit('-').next().unwrap();
        let dead = deep.join(format!("{TEMP_PREFIX}4000000000-7-{host_tag}-AbC123"));
        let content = deep.join("0.parquet");
        for path in [&live, &dead, &content] {
            std::fs::write(path, "x").unwrap();
        }
        assert_eq!(temp_files_of_dead_writers(dir.path()), [dead.clone()]);
        assert_eq!(
            remove_temp_files_of_dead_writers(dir.path()),
            [dead.clone()]
        );
        assert!(live.exists() && content.exists() && !dead.exists());
    }
}
