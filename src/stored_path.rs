//! Paths that results hold — a run's cache (`run.json`), a cache's archive
//! (`_cache.json`), a study's file, archive and caches (`study.json`), a
//! study's use of a cache (`_uses/`) — are stored relative to the directory
//! of the file holding them, so that a study directory copied to another
//! machine, mounted at another path or handed to a colleague still reads.
//! The absolute path at writing time is kept beside it, as a hint only: a
//! reader tries the relative path first, then the hint (a shared store left
//! where it was while the study moved). Files written before this have no
//! hints and hold paths as they were given (absolute, or relative to where
//! the command ran), which read as they are.

use std::path::{Component, Path, PathBuf};

/// `path` as stored in a file in `holder_dir`: relative to it, with the
/// absolute path as the hint. Both sides are resolved through symbolic
/// links where they exist, so `..` walks the directories really there.
pub fn store(path: &Path, holder_dir: &Path) -> (PathBuf, PathBuf) {
    let absolute = real(path);
    (relative(&absolute, &real(holder_dir)), absolute)
}

/// The path a file in `holder_dir` means by `stored` (and `hint`, the
/// absolute path at writing time): relative paths resolve against the
/// holder's directory first; where nothing is there, the hint where it
/// exists. What does not exist anywhere comes back as the relative reading,
/// for the error to name. A path without a hint was written before paths
/// were stored relative (absolute, or as given on the command line) and is
/// read as it is.
pub fn resolve(stored: &Path, holder_dir: &Path, hint: Option<&Path>) -> PathBuf {
    let Some(hint) = hint else {
        return stored.to_path_buf();
    };
    if stored.is_absolute() {
        return stored.to_path_buf();
    }
    let here = normalize(&holder_dir.join(stored));
    if here.exists() {
        return here;
    }
    if hint.exists() {
        hint.to_path_buf()
    } else {
        here
    }
}

/// `path` relative to `base` (both absolute and normalised): as many `..`
/// as `base` has components past the common part, then the rest of `path`.
pub fn relative(path: &Path, base: &Path) -> PathBuf {
    let path: Vec<Component> = path.components().collect();
    let base: Vec<Component> = base.components().collect();
    let common = path.iter().zip(&base).take_while(|(a, b)| a == b).count();
    let mut out = PathBuf::new();
    for _ in common..base.len() {
        out.push("..");
    }
    for component in &path[common..] {
        out.push(component);
    }
    if out.as_os_str().is_empty() {
        out.push(".");
    }
    out
}

/// `path` made absolute and normalised, through the links of the part of it
/// that exists (a directory not made yet reads as it will be).
fn real(path: &Path) -> PathBuf {
    let absolute = normalize(&std::path::absolute(path).unwrap_or_else(|_| path.to_path_buf()));
    let mut existing = absolute.as_path();
    let mut rest = Vec::new();
    loop {
        if let Ok(canonical) = existing.canonicalize() {
            return rest
                .iter()
                .rev()
                .fold(canonical, |path, part| path.join(part));
        }
        match (existing.parent(), existing.file_name()) {
            (Some(parent), Some(name)) => {
                rest.push(name.to_os_string());
                existing = parent;
            }
            _ => return absolute,
        }
    }
}

/// `a/b/../c` as `a/c`, without touching the file system.
pub fn normalize(path: &Path) -> PathBuf {
    let mut out = PathBuf::new();
    for component in path.components() {
        match component {
            Component::CurDir => {}
            Component::ParentDir
                if matches!(out.components().next_back(), Some(Component::Normal(_))) =>
            {
                out.pop();
            }
            other => out.push(other),
        }
    }
    if out.as_os_str().is_empty() {
        out.push(".");
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_path_is_stored_relative_to_its_holder_and_read_back_after_a_move() {
        let root = std::env::temp_dir().join(format!("pvrkit-stored-path-{}", std::process::id()));
        let cache = root.join("study/cache/pixels-1");
        let run = root.join("study/runs/pixels/drawer-open/none/seed0");
        std::fs::create_dir_all(&cache).unwrap();
        std::fs::create_dir_all(&run).unwrap();
        let (stored, hint) = store(&cache, &run);
        assert_eq!(stored, Path::new("../../../../../cache/pixels-1"));
        assert_eq!(hint, cache.canonicalize().unwrap());
        assert_eq!(resolve(&stored, &run, Some(&hint)), normalize(&cache));

        // Moved: the relative reading finds it at the new place.
        let moved = root.join("elsewhere");
        std::fs::rename(root.join("study"), &moved).unwrap();
        let run = moved.join("runs/pixels/drawer-open/none/seed0");
        assert_eq!(
            resolve(&stored, &run, Some(&hint)),
            moved.join("cache/pixels-1")
        );
        // The holder alone moved (a store left where it was): the hint.
        std::fs::create_dir_all(&cache).unwrap();
        let lone = root.join("lone/a/b/c/d");
        std::fs::create_dir_all(&lone).unwrap();
        assert_eq!(resolve(&stored, &lone, Some(&hint)), hint);
        // Older files, without hints: paths as they are.
        assert_eq!(resolve(&cache, &lone, None), cache);
        assert_eq!(
            resolve(Path::new("archive"), &lone, None),
            Path::new("archive")
        );
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn relative_paths_walk_up_only_past_the_common_part() {
        assert_eq!(
            relative(Path::new("/a/b/c"), Path::new("/a/b")),
            Path::new("c")
        );
        assert_eq!(
            relative(Path::new("/a/x"), Path::new("/a/b/c")),
            Path::new("../../x")
        );
        assert_eq!(relative(Path::new("/a"), Path::new("/a")), Path::new("."));
        assert_eq!(normalize(Path::new("a/./b/../c")), Path::new("a/c"));
        assert_eq!(normalize(Path::new("../a")), Path::new("../a"));
    }
}
