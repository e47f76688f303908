//! `study run` as a library call: take the study's lock, locate its archive
//! and caches, clear the locks a killed run left, record `study.json`, and
//! hand the items up to a stage to an executor, which runs those not done
//! through a [`Runner`]. What it reports goes to the [`Observer`].

use crate::cache::{remove_stale_under, WriterLock};
use crate::executor::{self, ExecutorOptions, Observer, Runner, Summary};
use crate::{Error, Result};

use super::timing::Timed;
use super::{folded_work, DiskState, Located, Stage, Study, StudyRecord, WorkItem};

/// What `study run` is asked for.
#[derive(Clone, Debug, Default)]
pub struct RunRequest {
    /// Stop after this stage [default: every stage].
    pub until: Option<Stage>,
    /// Worker processes of each record and evaluate item.
    pub workers: Option<u32>,
    pub executor: ExecutorOptions,
}

/// What a run did, and where the study's archive and caches are.
pub struct RunOutcome {
    pub summary: Summary,
    pub located: Located,
    /// The items the run was given (those of the stages up to `until`).
    pub items: usize,
}

/// Runs (or resumes) the study: every item up to `request.until` that is not done.
pub fn run(
    study: &Study,
    request: &RunRequest,
    runner: &dyn Runner,
    observer: &mut dyn Observer,
) -> Result<RunOutcome> {
    let out = &study.out;
    crate::atomic::create_dir_all(out)?;
    let _lock = WriterLock::acquire_file(study.layout().lock_file())?;
    let located = study.locate(true)?;
    // Locks a killed run left on outputs it had finished: no item takes them
    // over, since the resumed study skips those items.
    for root in std::iter::once(out).chain(located.caches.values()) {
        for (path, holder) in remove_stale_under(root) {
            observer.note(&format!(
                "removed {}, left by a process that no longer runs ({holder})",
                path.display()
            ));
        }
    }
    crate::cleanup::clear_temp_files_of_dead_writers(
        std::iter::once(out).chain(located.caches.values()),
        observer,
    );
    crate::atomic::write_json(
        &study.layout().study_file(),
        &StudyRecord::new(study, &located),
    )?;
    let until = request.until.unwrap_or(Stage::Inspect);
    let items: Vec<WorkItem> = study
        .work_items(&located, request.workers)
        .into_iter()
        .filter(|item| item.stage <= until)
        .collect();
    let context = executor::Context {
        study_file: study.file.clone(),
        out: out.clone(),
        workers: request.workers,
    };
    observer.planned(&items, request.executor.executor.name());
    let timed = Timed {
        inner: runner,
        layout: study.layout(),
    };
    let outcome = request
        .executor
        .executor(&context)?
        .execute(&items, &timed, observer);
    note_uses(study, &located, observer);
    let _ = std::fs::remove_file(study.layout().stage_file());
    Ok(RunOutcome {
        summary: outcome?,
        located,
        items: items.len(),
    })
}

/// Items of the study, in this process, those not done as one call: what a
/// Ray task runs. No study lock: the run that submitted them holds that; the
/// items' own outputs have their locks.
pub fn run_items(
    study: &Study,
    ids: &[String],
    workers: Option<u32>,
    runner: &dyn Runner,
    observer: &mut dyn Observer,
) -> Result<()> {
    let located = study.locate(true)?;
    let items = study.work_items(&located, workers);
    let disk = DiskState::default();
    let mut pending = Vec::new();
    for id in ids {
        let Some(item) = items.iter().find(|item| &item.id == id) else {
            return Err(Error::BadStudy {
                path: study.file.clone(),
                reason: format!(
                    "no work item {id:?} (the study has {} items; `pvrkit study status {} \
                     --items` lists them)",
                    items.len(),
                    study.file.display()
                ),
            });
        };
        if item.progress(&disk)?.finished() {
            observer.skipped(item);
        } else {
            pending.push(item);
        }
    }
    if pending.is_empty() {
        return Ok(());
    }
    let Some(work) = folded_work(&pending) else {
        return Err(Error::BadStudy {
            path: study.file.clone(),
            reason: format!(
                "items {} cannot run as one call (only the seeds of one training condition, or \
                 the evaluations of runs with the same settings, can)",
                ids.join(", ")
            ),
        });
    };
    observer.started(&pending);
    let timed = Timed {
        inner: runner,
        layout: study.layout(),
    };
    timed.run(&pending, &work)?;
    observer.finished(&pending);
    Ok(())
}

/// Notes in each of the study's caches that exist that this study uses it
/// (what `pvrkit cache ls` shows); after the run, stopped or not, so that
/// caches it made count too.
fn note_uses(study: &Study, located: &Located, observer: &mut dyn Observer) {
    for dir in located.caches.values() {
        if dir.join(crate::cache::MANIFEST_FILE).is_file() {
            if let Err(error) = crate::cache::store::record_use(dir, &study.name, &study.file) {
                observer.note(&format!("warning: {error}"));
            }
        }
    }
}
