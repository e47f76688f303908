//! `pvrkit cache info`: what a feature cache holds.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::Subcommand;
use pvrkit::cache::Cache;

use super::markdown_table;

#[derive(Subcommand)]
pub enum CacheCommand {
    /// Key parts, source archive, episodes and frames per task and split,
    /// feature dimension, bytes. Reads the Parquet footers only.
    Info {
        /// The cache directory (`pvrkit encode --cache`).
        cache: PathBuf,
    },
}

pub fn run(command: CacheCommand) -> anyhow::Result<ExitCode> {
    match command {
        CacheCommand::Info { cache } => info(&cache),
    }
}

fn info(dir: &std::path::Path) -> anyhow::Result<ExitCode> {
    let cache = Cache::open(dir)?;
    let manifest = &cache.manifest;
    let key = &manifest.key;
    println!("cache {}", cache.dir.display());
    println!("  key            {}", manifest.key_hash);
    println!("  pvr            {}", key.pvr);
    println!(
        "  weights        {}",
        key.weights_sha256
            .as_deref()
            .map_or("none (built in)".into(), |s| format!("sha256 {s}"))
    );
    println!("  preprocessing  {}", key.preprocessing);
    println!(
        "  camera         {} ({}x{}, {} render)",
        key.camera, key.image_size.0, key.image_size.1, key.render_quality
    );
    println!("  feature dim    {}", manifest.feature_dim);
    println!("  source archive {}", manifest.source_archive.display());
    println!("  written by     pvrkit {}", manifest.pvrkit_version);
    println!();
    let mut rows: BTreeMap<(String, String), (u64, u64, u64)> = BTreeMap::new();
    for episode in cache.stored()? {
        let row = rows.entry((episode.task, episode.split)).or_default();
        row.0 += 1;
        row.1 += episode.rows;
        row.2 += episode.bytes;
    }
    let mut table: Vec<Vec<String>> = rows
        .iter()
        .map(|((task, split), (episodes, frames, bytes))| {
            vec![
                task.clone(),
                split.clone(),
                episodes.to_string(),
                frames.to_string(),
                format!("{:.2}", *bytes as f64 / 1e6),
            ]
        })
        .collect();
    let sum = |f: fn(&(u64, u64, u64)) -> u64| rows.values().map(f).sum::<u64>();
    table.push(vec![
        "total".into(),
        String::new(),
        sum(|r| r.0).to_string(),
        sum(|r| r.1).to_string(),
        format!("{:.2}", sum(|r| r.2) as f64 / 1e6),
    ]);
    print!(
        "{}",
        markdown_table(&["task", "split", "episodes", "frames", "MB"], &table)
    );
    Ok(ExitCode::SUCCESS)
}
