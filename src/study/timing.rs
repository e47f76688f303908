//! What each piece of a study's work cost: `study run` records every call of
//! its runner (one item, or several folded into one call) in
//! `OUT/timing/items/<first item id>.json` — its wall time, its CPU time
//! (this process's and its finished children's: the Python recorders and
//! rollout workers), the machine and the outcome. Under the Ray executor each
//! task's `pvrkit study run --item` writes its own. `bench/cell_timing.py`
//! turns them, with the stages' own records (the encoders' inference time,
//! the rollouts' per-step times), into a study's cost per stage.

use std::path::PathBuf;
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};

use super::{Stage, Work, WorkItem};
use crate::executor::Runner;
use crate::Result;

/// One call's record.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ItemTiming {
    /// The items the call ran, the first naming the file.
    pub items: Vec<String>,
    pub stage: Stage,
    /// Seconds since the Unix epoch when it started.
    pub started: f64,
    pub wall_seconds: f64,
    /// User + system seconds of the `pvrkit` process itself over the call.
    pub cpu_seconds: f64,
    /// User + system seconds of the child processes that ended during it.
    pub children_cpu_seconds: f64,
    /// Whether it finished without an error.
    pub ok: bool,
    pub host: String,
    pub cpu: String,
    /// Cores this process could use.
    pub cores: usize,
    pub pvrkit_version: String,
}

/// A runner that records what each call of `inner` cost.
pub struct Timed<'a> {
    pub inner: &'a dyn Runner,
    pub layout: super::layout::Layout<'a>,
}

impl Runner for Timed<'_> {
    fn run(&self, items: &[&WorkItem], work: &Work) -> Result<()> {
        let (self_before, children_before) = crate::process::cpu_seconds();
        let started = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0.0, |d| d.as_secs_f64());
        let clock = Instant::now();
        let result = self.inner.run(items, work);
        let (self_after, children_after) = crate::process::cpu_seconds();
        if let Some(first) = items.first() {
            let record = ItemTiming {
                items: items.iter().map(|item| item.id.clone()).collect(),
                stage: first.stage,
                started,
                wall_seconds: clock.elapsed().as_secs_f64(),
                cpu_seconds: self_after - self_before,
                children_cpu_seconds: children_after - children_before,
                ok: result.is_ok(),
                host: crate::process::hostname(),
                cpu: crate::process::cpu_model(),
                cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
                pvrkit_version: crate::VERSION.to_string(),
            };
            // A record is for benchmarks: failing to write one stops no study.
            let file: PathBuf = self.layout.item_timing_file(&first.id);
            let written = file
                .parent()
                .map_or(Ok(()), crate::atomic::create_dir_all)
                .and_then(|()| crate::atomic::write_json(&file, &record));
            if let Err(error) = written {
                eprintln!("warning: no timing record: {error}");
            }
        }
        result
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Burns CPU in this process and in a child process, then fails.
    struct Busy;

    impl Runner for Busy {
        fn run(&self, _items: &[&WorkItem], _work: &Work) -> Result<()> {
            let clock = Instant::now();
            let mut x = 0u64;
            while clock.elapsed().as_millis() < 150 {
                x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
            }
            std::hint::black_box(x);
            std::process::Command::new("sh")
                .args(["-c", "i=0; while [ $i -lt 20000 ]; do i=$((i+1)); done"])
                .status()
                .unwrap();
            Err(crate::Error::InvalidArgument("failed on purpose".into()))
        }
    }

    #[test]
    fn a_call_is_recorded_with_its_wall_and_cpu_time_failed_or_not() {
        let dir = tempfile::tempdir().unwrap();
        let item = WorkItem {
            gpus: 0.0,
            id: "train/pixels/drawer-open/none/seed0".into(),
            stage: Stage::Train,
            group: "pixels".into(),
            needs: Vec::new(),
            inputs: Vec::new(),
            outputs: Vec::new(),
            work: Work::Report(crate::report::ReportRequest {
                results: dir.path().into(),
                out: dir.path().into(),
                options: Default::default(),
            }),
        };
        let layout = super::super::layout::Layout::new(dir.path());
        let timed = Timed {
            inner: &Busy,
            layout,
        };
        assert!(timed.run(&[&item], &item.work).is_err());
        let file = dir
            .path()
            .join("timing/items/train/pixels/drawer-open/none/seed0.json");
        let record: ItemTiming =
            serde_json::from_str(&std::fs::read_to_string(file).unwrap()).unwrap();
        assert_eq!(record.items, [item.id.clone()]);
        assert_eq!(record.stage, Stage::Train);
        assert!(!record.ok);
        assert!(record.wall_seconds >= 0.15, "{record:?}");
        // The busy loop's CPU time is this process's; the shell's is its child's.
        assert!(record.cpu_seconds >= 0.1, "{record:?}");
        assert!(record.children_cpu_seconds > 0.0, "{record:?}");
        assert!(record.cpu.contains("family"), "{}", record.cpu);
    }
}
