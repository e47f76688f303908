//! A whole study checked before any of its items runs, every problem listed
//! at once, each naming its table or entry: a typo in the seventh task of a
//! 5,000-CPU-hour grid is found before the first six are recorded.
//! `pvrkit study check` prints the list; `pvrkit study run` refuses to start
//! on any of it.
//!
//! The settings' own mistakes (a count out of range, an unknown key value)
//! are [`Study::parse_listing_problems`]'s; this adds what only the machine
//! can tell: the suite's tasks, the PVR zoo and its checkpoints, whether the
//! outputs can be written, and whether the archive and caches found where
//! the study points are the study's.

use std::path::Path;

use super::Study;
use crate::{Error, Result};

/// A study and the problems found in it (none: ready to run).
pub struct Report {
    pub study: Study,
    pub problems: Vec<String>,
}

/// Reads and checks the study file `file`: an error only where it cannot be
/// read as a study at all (then nothing else can be checked).
pub fn check_file(file: &Path) -> Result<Report> {
    let text = std::fs::read_to_string(file).map_err(|e| Error::io(file, e))?;
    let (study, mut problems) = Study::parse_listing_problems(&text, file)?;
    problems.extend(problems_on_this_machine(&study));
    Ok(Report { study, problems })
}

/// The study of `file`, or an error listing every problem of it.
pub fn checked(file: &Path) -> Result<Study> {
    let report = check_file(file)?;
    if report.problems.is_empty() {
        return Ok(report.study);
    }
    Err(Error::BadStudy {
        path: file.to_path_buf(),
        reason: format!(
            "{}\nnothing was run; `pvrkit study check {}` lists these again",
            list(&report.problems),
            file.display()
        ),
    })
}

/// Problems as one message: the one, or a count and a line each.
pub fn list(problems: &[String]) -> String {
    match problems {
        [one] => one.clone(),
        _ => format!(
            "{} problems:\n  - {}",
            problems.len(),
            problems.join("\n  - ")
        ),
    }
}

/// What the study's settings cannot say by themselves.
pub fn problems_on_this_machine(study: &Study) -> Vec<String> {
    let mut problems = Vec::new();
    for pvr in &study.pvrs {
        if let Err(error) =
            crate::encoders::identify(&pvr.id, pvr.weights.as_deref(), study.device.precision)
        {
            problems.push(format!("[[pvr]] {}: {error}", pvr.id));
        }
    }
    // The archive and the cache store where they are not under `out`.
    let mut outputs = vec![("[study] out", study.out.clone())];
    if let (Some(path), true) = (&study.archive.path, study.archive.record) {
        outputs.push(("[archive] path", path.clone()));
    }
    if let Some(root) = &study.cache.root {
        outputs.push(("[cache] root", root.clone()));
    }
    for (what, dir) in outputs {
        if let Err(problem) = writable(&dir) {
            problems.push(format!("{what} {}: {problem}", dir.display()));
        }
    }
    problems.extend(archive_problems(study));
    problems.extend(cache_problems(study));
    problems.extend(task_problems(study));
    problems
}

/// Whether files can be made in `dir`, which need not exist yet: its nearest
/// existing ancestor must be a directory this process can write in.
fn writable(dir: &Path) -> std::result::Result<(), String> {
    let mut existing = dir;
    while !existing.exists() {
        match existing.parent() {
            Some(parent) if !parent.as_os_str().is_empty() => existing = parent,
            _ => {
                existing = Path::new(".");
                break;
            }
        }
    }
    if !existing.is_dir() {
        return Err(format!(
            "{} is not a directory, so nothing can be written under it",
            existing.display()
        ));
    }
    tempfile::Builder::new()
        .prefix(".pvrkit-check-")
        .tempfile_in(existing)
        .map(drop)
        .map_err(|error| format!("cannot write in {}: {error}", existing.display()))
}

/// The episodes of an existing archive against the study's recording
/// settings, and, with `record = false`, whether it holds all it needs.
fn archive_problems(study: &Study) -> Vec<String> {
    let archive = study.archive_dir();
    if !archive.is_dir() {
        return if study.archive.record {
            Vec::new()
        } else {
            vec![format!(
                "[archive] path {} does not exist, and record = false",
                archive.display()
            )]
        };
    }
    let mut problems = Vec::new();
    for task in &study.archive.tasks {
        let request = study.record_request(task, None);
        let outcome = if study.archive.record {
            crate::record::coverage(&request).map(drop)
        } else {
            crate::record::require(&request)
        };
        if let Err(error) = outcome {
            problems.push(format!("[archive] task {task}: {error}"));
        }
    }
    problems
}

/// Caches already in the study's store under its caches' names must hold
/// the study's key and archive.
fn cache_problems(study: &Study) -> Vec<String> {
    let located = match study.locate(false) {
        Ok(located) => located,
        // A PVR's own problem is listed with the PVRs.
        Err(Error::BadStudy { .. }) => return Vec::new(),
        Err(error) => return vec![format!("locating the archive and caches: {error}")],
    };
    let mut problems = Vec::new();
    for pvr in &study.pvrs {
        let dir = located.cache_dir(&pvr.id);
        if !dir.join(crate::cache::MANIFEST_FILE).exists() {
            continue;
        }
        let (Ok(cache), Ok(key)) = (crate::cache::Cache::open(&dir), study.cache_key(pvr)) else {
            problems.push(format!(
                "[[pvr]] {}: the cache {} cannot be opened",
                pvr.id,
                dir.display()
            ));
            continue;
        };
        if cache.manifest.key != key {
            problems.push(format!(
                "[[pvr]] {}: the cache {} holds key {}, not the study's {}",
                pvr.id,
                dir.display(),
                cache.manifest.key_hash,
                key.hash()
            ));
        }
        if let (Some(found), Some(wanted)) =
            (&cache.manifest.source_archive_id, &located.archive_id)
        {
            if found != wanted {
                problems.push(format!(
                    "[[pvr]] {}: the cache {} holds features of archive {found}, not of the \
                     study's archive {wanted}",
                    pvr.id,
                    dir.display()
                ));
            }
        }
    }
    problems
}

/// Tasks the archive lacks must be ones the suite can record: asked of the
/// Python recorder, which owns each suite's task list (a second or two, so
/// only when some task is not in the archive yet).
fn task_problems(study: &Study) -> Vec<String> {
    let recorded: std::collections::HashSet<String> =
        crate::archive::Archive::open(&study.archive_dir())
            .map(|archive| archive.episodes.into_iter().map(|e| e.task).collect())
            .unwrap_or_default();
    let new: Vec<&String> = study
        .archive
        .tasks
        .iter()
        .filter(|task| !recorded.contains(*task))
        .collect();
    if new.is_empty() || !study.archive.record {
        return Vec::new();
    }
    let suite = study.archive.suite.name();
    let asked = crate::python::interpreter().and_then(|python| {
        std::process::Command::new(&python)
            .args(["-m", "pvrkit_collect", "check-tasks", "--suite", suite])
            .args(&new)
            .stdin(std::process::Stdio::null())
            .output()
            .map_err(|source| Error::External {
                program: python.display().to_string(),
                reason: format!("could not start the Python recorder: {source}"),
            })
    });
    match asked {
        Ok(output) if output.status.success() => Vec::new(),
        Ok(output) => {
            let stderr = String::from_utf8_lossy(&output.stderr);
            let message = stderr.trim().trim_start_matches("error: ");
            vec![format!("[archive] tasks: {message}")]
        }
        Err(error) => vec![format!(
            "[archive] tasks: cannot ask the recorder which tasks {suite} has: {error}"
        )],
    }
}
