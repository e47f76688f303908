//! Executors: what runs a study's work items (`pvrkit::study::WorkItem`).
//!
//! An executor takes the study's items in dependency order and runs those
//! that are not done, each after the items it needs, with a [`Runner`] that
//! knows how to run one item's work. The `local` executor runs them one after
//! the other in this process; the `ray` executor runs them as Ray tasks on
//! a cluster. Another executor implements [`Executor`] in a file of its own
//! and is named in [`ExecutorKind`].

mod local;
pub mod ray;

pub use local::Local;
pub use ray::Ray;

use crate::study::{Work, WorkItem};
use crate::Result;

/// Runs one item's work (several items' when they were folded together, see
/// `Work::absorb`), e.g. by calling the stage's library API.
pub trait Runner {
    /// `items`: the items `work` does (for naming them in errors).
    fn run(&self, items: &[&WorkItem], work: &Work) -> Result<()>;
}

/// What an executor reports as it goes.
pub trait Observer {
    /// `item` was done already (its outputs are on disk and current).
    fn skipped(&mut self, item: &WorkItem);
    /// `items` start now, as one piece of work.
    fn started(&mut self, items: &[&WorkItem]);
    /// `items` finished.
    fn finished(&mut self, items: &[&WorkItem]);
    /// The items a run hands to the executor named, before any runs.
    fn planned(&mut self, _items: &[WorkItem], _executor: &str) {}
    /// Something the user should know that is no item's outcome.
    fn note(&mut self, _text: &str) {}
}

/// What an execution did.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Summary {
    pub ran: usize,
    pub skipped: usize,
}

pub trait Executor {
    /// Runs every item of `items` (in dependency order) that is not done.
    /// Returns an error naming the items that failed (the local executor
    /// stops at the first; the Ray executor finishes the others first).
    fn execute(
        &self,
        items: &[WorkItem],
        runner: &dyn Runner,
        observer: &mut dyn Observer,
    ) -> Result<Summary>;
}

/// The executors, by the name `pvrkit study run --executor` takes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum ExecutorKind {
    /// One item after the other, in this process.
    #[default]
    Local,
    /// Each item a Ray task, on a cluster (`--address`) or a Ray started for the run.
    Ray,
}

impl ExecutorKind {
    pub fn name(self) -> &'static str {
        match self {
            ExecutorKind::Local => "local",
            ExecutorKind::Ray => "ray",
        }
    }
}

/// Which executor runs a study's items, and each executor's own options
/// (flattened into `pvrkit study run`'s arguments).
#[derive(Clone, Debug, Default, clap::Args)]
pub struct ExecutorOptions {
    /// What runs the study's work items: `local`, one after the other in
    /// this process; `ray`, each item a Ray task (items whose inputs are
    /// ready run at once, as many as the cluster's CPUs allow, and GPU items
    /// — a study's `[device]` — only where a GPU share is free; a failed item
    /// is reported and the others go on). With `ray`, `--workers` is per
    /// record or evaluate item [default 1].
    #[arg(long, value_enum, default_value_t)]
    pub executor: ExecutorKind,
    #[command(flatten)]
    pub ray: ray::RayOptions,
}

/// What every executor may need of the study it runs.
#[derive(Clone, Debug)]
pub struct Context {
    /// The study file, as the user named it.
    pub study_file: std::path::PathBuf,
    /// Its output directory.
    pub out: std::path::PathBuf,
    /// `--workers`, if given.
    pub workers: Option<u32>,
}

impl ExecutorOptions {
    /// The executor these options choose, set up for the study of `context`.
    pub fn executor(&self, context: &Context) -> Result<Box<dyn Executor>> {
        Ok(match self.executor {
            ExecutorKind::Local => Box::new(Local),
            ExecutorKind::Ray => Box::new(Ray::new(&self.ray, context)?),
        })
    }
}

/// What a running study's executors say of its progress beyond the items'
/// done-checks (`study status` shows it), read from the output directory.
pub fn live_status(out: &std::path::Path) -> Option<String> {
    ray::live_status(out)
}
