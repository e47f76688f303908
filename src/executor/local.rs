//! The local executor: the items one after the other in this process, as a
//! user would run the stages by hand.

use super::{Executor, Observer, Runner, Summary};
use crate::study::{DiskState, WorkItem};
use crate::Result;

/// Runs items in list order (the study's dependency order). Each item's
/// done-check is read just before its turn, so an item whose inputs an
/// earlier item changed runs again. Consecutive items that one call can do
/// together (`Work::absorb`: the seeds of a training condition, the
/// rollouts of many runs) run as one, as the stages were designed to.
pub struct Local;

impl Executor for Local {
    fn execute(
        &self,
        items: &[WorkItem],
        runner: &dyn Runner,
        observer: &mut dyn Observer,
    ) -> Result<Summary> {
        let disk = DiskState::default();
        let mut summary = Summary::default();
        let mut next = 0;
        while next < items.len() {
            let item = &items[next];
            next += 1;
            if item.progress(&disk)?.finished() {
                observer.skipped(item);
                summary.skipped += 1;
                continue;
            }
            let mut batch = vec![item];
            let mut work = item.work.clone();
            while let Some(following) = items.get(next) {
                if following.progress(&disk)?.finished() {
                    observer.skipped(following);
                    summary.skipped += 1;
                } else if !work.absorb(&following.work) {
                    break;
                } else {
                    batch.push(following);
                }
                next += 1;
            }
            observer.started(&batch);
            runner.run(&batch, &work)?;
            observer.finished(&batch);
            summary.ran += batch.len();
        }
        Ok(summary)
    }
}

#[cfg(test)]
mod tests {
    use std::cell::RefCell;
    use std::path::{Path, PathBuf};

    use super::*;
    use crate::executor::{Observer, Runner};
    use crate::study::{Work, WorkItem};

    /// Runs each item by writing its metrics file: the executor's order,
    /// skipping and folding, without a stage behind it.
    struct WriteOutput(RefCell<Vec<PathBuf>>);

    impl Runner for WriteOutput {
        fn run(&self, _items: &[&WorkItem], work: &Work) -> Result<()> {
            let Work::Metrics { out, .. } = work else {
                panic!("only metrics items here")
            };
            std::fs::write(out, "{}").unwrap();
            self.0.borrow_mut().push(out.clone());
            Ok(())
        }
    }

    #[derive(Default)]
    struct Record(Vec<String>);

    impl Observer for Record {
        fn skipped(&mut self, item: &WorkItem) {
            self.0.push(format!("skip {}", item.id));
        }
        fn started(&mut self, items: &[&WorkItem]) {
            self.0.push(format!("start {}", items.len()));
        }
        fn finished(&mut self, _items: &[&WorkItem]) {}
    }

    fn metrics_item(id: &str, cache: &Path, out: PathBuf) -> WorkItem {
        WorkItem {
            gpus: 0.0,
            id: id.into(),
            stage: crate::study::Stage::Metrics,
            group: id.into(),
            needs: Vec::new(),
            inputs: vec![cache.to_path_buf()],
            outputs: vec![out.clone()],
            work: Work::Metrics {
                request: crate::metrics::MetricsRequest::new(cache.to_path_buf()),
                out,
            },
        }
    }

    #[test]
    fn runs_what_is_not_done_and_skips_what_is() {
        let dir = tempfile::tempdir().unwrap();
        let cache = dir.path().join("cache");
        std::fs::create_dir(&cache).unwrap();
        std::fs::write(cache.join("episode"), "").unwrap();
        std::thread::sleep(std::time::Duration::from_millis(20));
        let done = dir.path().join("a.json");
        std::fs::write(&done, "{}").unwrap();
        let items = vec![
            metrics_item("a", &cache, done),
            metrics_item("b", &cache, dir.path().join("b.json")),
            metrics_item("c", &cache, dir.path().join("c.json")),
        ];
        let runner = WriteOutput(RefCell::new(Vec::new()));
        let mut observer = Record::default();
        let summary = Local.execute(&items, &runner, &mut observer).unwrap();
        assert_eq!(summary, Summary { ran: 2, skipped: 1 });
        assert_eq!(observer.0, ["skip a", "start 1", "start 1"]);
        assert_eq!(runner.0.borrow().len(), 2);

        // Everything is done now: a second execution runs nothing.
        let mut observer = Record::default();
        let summary = Local.execute(&items, &runner, &mut observer).unwrap();
        assert_eq!(summary, Summary { ran: 0, skipped: 3 });
        assert_eq!(runner.0.borrow().len(), 2);
    }
}
