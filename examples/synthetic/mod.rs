//! Synthetic feature caches for the benchmarks: smooth non-negative random
//! walks (correlated in time, like real PVR features after a ReLU).

use std::path::Path;

use pvrkit::cache::{Cache, CacheKey, EpisodeRows, Source};
use rand::{Rng, SeedableRng};

/// One synthetic episode of `frames × dim` features.
pub fn episode(task: usize, seed: u64, frames: usize, dim: usize) -> EpisodeRows {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(task as u64 * 1_000 + seed);
    let mut z: Vec<f32> = (0..dim).map(|_| rng.random::<f32>()).collect();
    let mut features = Vec::with_capacity(frames * dim);
    for _ in 0..frames {
        for value in z.iter_mut() {
            *value = (*value + 0.05 * (rng.random::<f32>() - 0.5)).max(0.0);
        }
        features.extend_from_slice(&z);
    }
    EpisodeRows {
        episode_id: format!("task{task}/train/{seed}"),
        task: format!("task{task}"),
        split: "train".into(),
        seed,
        proprio: vec![[0.0; 4]; frames],
        action: vec![[0.0; 4]; frames],
        success: (0..frames).map(|n| n + 1 == frames).collect(),
        features,
        dim,
    }
}

pub fn key(dim: usize) -> CacheKey {
    CacheKey {
        pvr: format!("synthetic-{dim}"),
        weights_sha256: None,
        preprocessing: serde_json::json!({"synthetic": "random walk"}),
        camera: "corner".into(),
        image_size: (224, 224),
        render_quality: "default".into(),
    }
}

/// Writes `tasks × episodes` synthetic episodes into a cache at `dir`.
pub fn make_cache(
    dir: &Path,
    tasks: usize,
    episodes: usize,
    frames: usize,
    dim: usize,
) -> anyhow::Result<()> {
    let cache = Cache::open_or_create(dir, &key(dim), dim, Path::new("synthetic"), None)?;
    for task in 0..tasks {
        for seed in 0..episodes as u64 {
            let source = Source {
                sha256: String::new(),
                truncated: false,
            };
            cache.write_episode(&episode(task, seed, frames, dim), &source)?;
        }
    }
    Ok(())
}
