//! Executors: what runs a study's work items (`pvrkit::study::WorkItem`).
//!
//! An executor takes the study's items in dependency order and runs those
//! that are not done, each after the items it needs, with a [`Runner`] that
//! knows how to run one item's work. The `local` executor runs them one after
//! the other in this process. Another executor (a cluster) implements
//! [`Executor`] in a file of its own and is named in [`ExecutorKind`].

mod local;

pub use local::Local;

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
    /// Stops at the first item that fails, with its error.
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
}

impl ExecutorKind {
    pub fn name(self) -> &'static str {
        match self {
            ExecutorKind::Local => "local",
        }
    }

    pub fn executor(self) -> Box<dyn Executor> {
        match self {
            ExecutorKind::Local => Box::new(Local),
        }
    }
}
