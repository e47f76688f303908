//! `pvrkit cache info|ls|gc|compare`: what a feature cache holds; the caches
//! of a cache store and which studies use them; removing those none uses;
//! how far two caches' features are apart.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::Subcommand;
use pvrkit::cache::{compare, store, Cache};

use super::markdown_table;

#[derive(Subcommand)]
pub enum CacheCommand {
    /// Key parts, source archive, episodes and frames per task and split,
    /// feature dimension, bytes. Reads the Parquet footers only.
    Info {
        /// The cache directory (`pvrkit encode --cache`).
        cache: PathBuf,
    },
    /// The caches of a cache store (a study's `[cache] root`, default
    /// OUT/cache): key, PVR, source archive, episodes, size, the studies
    /// that use it and when they last ran.
    Ls {
        /// The cache store directory.
        root: PathBuf,
    },
    /// Remove the caches of a store that none of the named studies uses, and
    /// the temp files (`.tmp-*`) that killed writers left in it (never a
    /// running writer's). A dry run unless --delete: it lists what would go.
    Gc {
        /// The cache store directory.
        root: PathBuf,
        /// Study files whose caches stay (repeatable).
        #[arg(long = "keep-used-by", value_name = "STUDY", required = true, num_args = 1..)]
        keep_used_by: Vec<PathBuf>,
        /// Delete them (default: only list them).
        #[arg(long)]
        delete: bool,
    },
    /// How far OTHER's features are from REFERENCE's, over the episode steps
    /// both hold (e.g. a GPU's or a bf16 encode against the CPU's f32 one):
    /// max abs error, relative to the reference's scale, least cosine.
    Compare {
        reference: PathBuf,
        other: PathBuf,
        /// Print the result as JSON.
        #[arg(long)]
        json: bool,
    },
}

pub fn run(command: CacheCommand) -> anyhow::Result<ExitCode> {
    match command {
        CacheCommand::Info { cache } => info(&cache),
        CacheCommand::Ls { root } => ls(&root),
        CacheCommand::Gc {
            root,
            keep_used_by,
            delete,
        } => gc(&root, &keep_used_by, delete),
        CacheCommand::Compare {
            reference,
            other,
            json,
        } => {
            let found = compare::compare(&reference, &other)?;
            if json {
                println!("{}", serde_json::to_string(&found)?);
            } else {
                println!(
                    "{} rows of {} episodes ({} missing from the other): max abs error {:.3e} \
                     (relative to the reference's scale {:.3}: {:.3e}), least cosine {:.6}",
                    found.rows,
                    found.episodes,
                    found.missing,
                    found.max_abs_error,
                    found.reference_scale,
                    found.relative_error,
                    found.min_cosine
                );
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}

fn megabytes(bytes: u64) -> String {
    format!("{:.2}", bytes as f64 / 1e6)
}

fn ls(root: &Path) -> anyhow::Result<ExitCode> {
    let (caches, skipped) = store::list(root)?;
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let rows: Vec<Vec<String>> = caches
        .iter()
        .map(|stored| {
            let manifest = &stored.cache.manifest;
            let archive = match &manifest.source_archive_id {
                Some(id) => format!("{} ({id})", manifest.source_archive.display()),
                None => manifest.source_archive.display().to_string(),
            };
            let users: Vec<&str> = stored.uses.iter().map(|u| u.study.as_str()).collect();
            vec![
                stored
                    .cache
                    .dir
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default(),
                manifest.key.pvr.clone(),
                manifest.key_hash.clone(),
                archive,
                stored.episodes.to_string(),
                megabytes(stored.bytes),
                if users.is_empty() {
                    "-".into()
                } else {
                    users.join(", ")
                },
                stored
                    .last_use()
                    .map_or("-".into(), |at| ago(now.saturating_sub(at))),
            ]
        })
        .collect();
    println!(
        "cache store {}: {} cache(s)\n",
        root.display(),
        caches.len()
    );
    print!(
        "{}",
        markdown_table(
            &["cache", "pvr", "key", "archive", "episodes", "MB", "used by", "last use"],
            &rows
        )
    );
    for line in skipped {
        println!("skipped: {line}");
    }
    Ok(ExitCode::SUCCESS)
}

/// "3 h ago", for the last-use column.
fn ago(seconds: u64) -> String {
    match seconds {
        s if s < 120 => format!("{s} s ago"),
        s if s < 7200 => format!("{} min ago", s / 60),
        s if s < 172_800 => format!("{} h ago", s / 3600),
        s => format!("{} days ago", s / 86_400),
    }
}

fn gc(root: &Path, studies: &[PathBuf], delete: bool) -> anyhow::Result<ExitCode> {
    let mut keep = Vec::new();
    for file in studies {
        let study = pvrkit::study::Study::load(file)?;
        keep.extend(study.locate(false)?.caches.into_values());
    }
    let unused = store::unused(root, &keep)?;
    let bytes: u64 = unused.iter().map(|s| s.bytes).sum();
    for stored in &unused {
        if delete {
            store::remove(stored)?;
        }
        println!(
            "{} {}  ({} {}, {} episodes, {} MB)",
            if delete { "removed" } else { "would remove" },
            stored.cache.dir.display(),
            stored.cache.manifest.key.pvr,
            stored.cache.manifest.key_hash,
            stored.episodes,
            megabytes(stored.bytes)
        );
    }
    // What killed writers left in the caches that stay: never a live writer's.
    let temp_files = if delete {
        pvrkit::cleanup::remove_temp_files_of_dead_writers(root)
    } else {
        pvrkit::cleanup::temp_files_of_dead_writers(root)
    };
    for path in &temp_files {
        println!(
            "{} {}  (a temp file of a writer that no longer runs)",
            if delete { "removed" } else { "would remove" },
            path.display()
        );
    }
    match (unused.is_empty(), delete) {
        (true, _) if temp_files.is_empty() => {
            println!("nothing to remove: every cache in {} is used", root.display())
        }
        (true, _) => println!("every cache in {} is used", root.display()),
        (false, true) => println!("removed {} cache(s), {} MB", unused.len(), megabytes(bytes)),
        (false, false) => println!(
            "{} cache(s), {} MB, unused by the {} study file(s); run again with --delete to remove them",
            unused.len(),
            megabytes(bytes),
            studies.len()
        ),
    }
    Ok(ExitCode::SUCCESS)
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
