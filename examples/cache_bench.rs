//! Feature-cache write and read figures: bytes per frame on disk, write rate,
//! and `Cache::load` throughput in GB/s of features, on synthetic 2048-d and
//! 512-d features (10 tasks × 25 episodes × 175 frames).
//!
//! cargo run --release --example cache_bench

use std::path::PathBuf;
use std::time::Instant;

use pvrkit::cache::{Cache, Selection};

#[path = "synthetic/mod.rs"]
mod synthetic;

fn main() -> anyhow::Result<()> {
    let (tasks, episodes, frames) = (10, 25, 175);
    for dim in [2048usize, 512] {
        let dir = PathBuf::from(format!("target/bench/cache-bench-{dim}"));
        let _ = std::fs::remove_dir_all(&dir);
        let started = Instant::now();
        synthetic::make_cache(&dir, tasks, episodes, frames, dim)?;
        let write_seconds = started.elapsed().as_secs_f64();
        let cache = Cache::open(&dir)?;
        let bytes: u64 = cache.stored()?.iter().map(|s| s.bytes).sum();
        let rows = (tasks * episodes * frames) as f64;
        let raw = rows * dim as f64 * 4.0;
        let mut best = f64::INFINITY;
        for _ in 0..3 {
            let started = Instant::now();
            let features = cache.load(&Selection::default())?;
            best = best.min(started.elapsed().as_secs_f64());
            assert_eq!(features.rows(), rows as usize);
        }
        println!(
            "{dim}-d: {:.0} bytes/frame on disk ({:.2} of raw f32), write {:.0} MB/s of features, load {:.2} GB/s of features (best of 3)",
            bytes as f64 / rows,
            bytes as f64 / raw,
            raw / 1e6 / write_seconds,
            raw / 1e9 / best
        );
    }
    Ok(())
}
