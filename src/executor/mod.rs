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

    /// The executor; `ray` is what the Ray executor needs (the others ignore it).
    pub fn executor(self, ray: Ray) -> Box<dyn Executor> {
        match self {
            ExecutorKind::Local => Box::new(Local),
            ExecutorKind::Ray => Box::new(ray),
        }
    }
}
