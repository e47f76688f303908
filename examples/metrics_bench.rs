//! Benchmark of `pvrkit metrics` against a plain sequential read-and-sum of
//! the same features, on a paper-scale synthetic cache (10 tasks × 25
//! episodes × 175 frames × 2048-d), in one run on one machine.
//!
//! cargo run --release --example metrics_bench [-- CACHE_DIR]
//!
//! The cache is made once (smooth random walks, so frames are correlated in
//! time as real features are) and reused by later runs.

use std::path::PathBuf;
use std::time::Instant;

use arrow::array::{Array, FixedSizeListArray, Float32Array};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use pvrkit::cache::Cache;

#[path = "synthetic/mod.rs"]
mod synthetic;

const TASKS: usize = 10;
const EPISODES: usize = 25;
const FRAMES: usize = 175;
const DIM: usize = 2048;

/// Reads every file one after the other and sums the feature column.
fn read_and_sum(cache: &Cache) -> anyhow::Result<(f64, usize)> {
    let mut sum = 0f64;
    let mut values = 0;
    for stored in cache.stored()? {
        let reader = ParquetRecordBatchReaderBuilder::try_new(std::fs::File::open(&stored.path)?)?
            .build()?;
        for batch in reader {
            let batch = batch?;
            let list = batch
                .column_by_name("feature")
                .and_then(|c| c.as_any().downcast_ref::<FixedSizeListArray>())
                .ok_or_else(|| anyhow::anyhow!("no feature column"))?;
            let floats = list
                .values()
                .as_any()
                .downcast_ref::<Float32Array>()
                .ok_or_else(|| anyhow::anyhow!("feature values are not f32"))?;
            sum += floats.values().iter().map(|&v| f64::from(v)).sum::<f64>();
            values += floats.len();
        }
    }
    Ok((sum, values))
}

fn main() -> anyhow::Result<()> {
    let dir = std::env::args()
        .nth(1)
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("target/bench/metrics-cache"));
    if !dir.join("_cache.json").exists() {
        eprintln!("making the synthetic cache in {} ...", dir.display());
        synthetic::make_cache(&dir, TASKS, EPISODES, FRAMES, DIM)?;
    }
    let cache = Cache::open(&dir)?;
    let gigabytes = (TASKS * EPISODES * FRAMES * DIM * 4) as f64 / 1e9;
    let binary = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("target/release/pvrkit");

    let mut report = Vec::new();
    for round in 0..3 {
        let started = Instant::now();
        let (sum, values) = read_and_sum(&cache)?;
        let baseline = started.elapsed().as_secs_f64();
        assert_eq!(values, TASKS * EPISODES * FRAMES * DIM);
        let started = Instant::now();
        let status = std::process::Command::new(&binary)
            .args(["metrics", "--cache", &dir.display().to_string()])
            .stdout(std::process::Stdio::null())
            .status()?;
        anyhow::ensure!(status.success(), "pvrkit metrics failed");
        let metrics = started.elapsed().as_secs_f64();
        println!(
            "round {round}: read-and-sum {:.2} GB/s ({baseline:.2} s, checksum {sum:.3e}); pvrkit metrics {:.2} GB/s ({metrics:.2} s); ratio {:.2}",
            gigabytes / baseline,
            gigabytes / metrics,
            baseline / metrics
        );
        report.push(baseline / metrics);
    }
    report.sort_by(f64::total_cmp);
    println!(
        "median ratio metrics / read-and-sum: {:.2} (target >= 0.5); {gigabytes:.2} GB of features",
        report[1]
    );
    Ok(())
}
