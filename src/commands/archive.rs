//! `pvrkit archive info|validate`: what an archive holds, and whether it is sound.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::Subcommand;
use pvrkit::archive::provenance::{self, Combination, Versions, NOT_RECORDED, PVRKIT_VERSION_KEY};
use pvrkit::archive::{validate, Archive, Episode, EpisodeSummary};

use super::{markdown_table, progress, write_json};

#[derive(Subcommand)]
pub enum ArchiveCommand {
    /// A table per task and split: episodes, successes, frames, image size,
    /// cameras, bytes on disk; then each distinct combination of software
    /// versions and renderer the episodes were recorded with. Reads metadata
    /// only, so it is quick.
    Info {
        /// The archive directory (as written by `pvrkit record --out`).
        archive: PathBuf,
        /// Also write the tables as JSON to this file: `{"splits": [...],
        /// "versions": [{"versions", "episodes", "example"}]}`.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Check every episode: schemas, step continuity, image sizes, metadata,
    /// truncation. Prints each problem with its file.
    ///
    /// Exit status (as the mcap CLI's): 0 every file is sound, 1 pvrkit could
    /// not do the check (e.g. no such archive), 2 usage error, 3 problems were
    /// found in the data.
    Validate {
        /// The archive directory.
        archive: PathBuf,
    },
}

use super::PROBLEMS_FOUND;

pub fn run(command: ArchiveCommand) -> anyhow::Result<ExitCode> {
    match command {
        ArchiveCommand::Info { archive, json } => info(&archive, json),
        ArchiveCommand::Validate { archive } => validate(&archive),
    }
}

/// One row of `archive info`.
#[derive(Default, serde::Serialize)]
struct SplitRow {
    task: String,
    split: String,
    episodes: u64,
    successes: u64,
    frames: u64,
    truncated: u64,
    image_size: String,
    cameras: String,
    render: String,
    bytes: u64,
}

/// Joins distinct values with '/', so mixed settings show instead of hiding.
fn merge(field: &mut String, value: &str) {
    if !field.split('/').any(|existing| existing == value) {
        if !field.is_empty() {
            field.push('/');
        }
        field.push_str(value);
    }
}

fn info(root: &std::path::Path, json: Option<PathBuf>) -> anyhow::Result<ExitCode> {
    let archive = Archive::open(root)?;
    let mut rows: BTreeMap<(String, String), SplitRow> = BTreeMap::new();
    let mut versions = Vec::new();
    for file in &archive.episodes {
        let summary = EpisodeSummary::read(&file.path)?;
        versions.push((file, Versions::from_metadata(&summary.meta.all)));
        let row = rows
            .entry((file.task.clone(), file.split.clone()))
            .or_insert_with(|| SplitRow {
                task: file.task.clone(),
                split: file.split.clone(),
                ..Default::default()
            });
        row.episodes += 1;
        row.bytes += summary.bytes;
        let meta = &summary.meta;
        merge(
            &mut row.image_size,
            &format!("{}x{}", meta.image_width, meta.image_height),
        );
        merge(&mut row.cameras, &meta.cameras.join(","));
        merge(&mut row.render, &meta.render_quality);
        match &summary.outcome {
            Some(outcome) if !summary.truncated => {
                row.frames += u64::from(outcome.length);
                row.successes += u64::from(outcome.success);
            }
            _ => {
                // A cut-off file has no outcome: count what it still holds.
                let episode = Episode::read(&file.path)?;
                row.frames += episode.steps.len() as u64;
                row.successes += u64::from(episode.steps.iter().any(|r| r.step.success));
                row.truncated += 1;
            }
        }
    }
    let rows: Vec<SplitRow> = rows.into_values().collect();
    let combinations = provenance::combinations(&versions);
    print!("{}", render_info(&archive, &rows));
    print!(
        "{}",
        render_versions(&combinations, &provenance::mixed(&versions))
    );
    if let Some(path) = json {
        write_json(
            &path,
            &serde_json::json!({"splits": rows, "versions": combinations}),
        )?;
    }
    Ok(ExitCode::SUCCESS)
}

/// The renderer fields of `archive info`'s versions table, in one cell.
const RENDERER_KEYS: &[&str] = &[
    "gl_backend",
    "egl_vendor",
    "gl_vendor",
    "gl_renderer",
    "gl_version",
];

fn render_versions(combinations: &[Combination], mixed: &[String]) -> String {
    let header = [
        "episodes",
        "MuJoCo",
        "MetaWorld",
        "gymnasium",
        "gymnasium-robotics",
        "Python",
        "renderer",
        "pvrkit",
        "e.g.",
    ];
    let table: Vec<Vec<String>> = combinations
        .iter()
        .map(|combination| {
            let versions = &combination.versions;
            let renderer: Vec<&str> = RENDERER_KEYS
                .iter()
                .filter(|key| versions.0.contains_key(**key))
                .map(|key| versions.get(key))
                .collect();
            let mut row = vec![combination.episodes.to_string()];
            row.extend(
                [
                    "mujoco_version",
                    "metaworld_version",
                    "gymnasium_version",
                    "gymnasium_robotics_version",
                    "python_version",
                ]
                .iter()
                .map(|key| versions.get(key).to_string()),
            );
            row.push(if renderer.is_empty() {
                NOT_RECORDED.to_string()
            } else {
                renderer.join(" / ")
            });
            row.push(versions.get(PVRKIT_VERSION_KEY).to_string());
            row.push(combination.example.clone());
            row
        })
        .collect();
    let mut out = format!("\nversions: {} combination(s)\n\n", combinations.len());
    out.push_str(&markdown_table(&header, &table));
    if !mixed.is_empty() {
        out.push_str(&format!(
            "\nmixed versions ({}); `pvrkit archive validate` reports them\n",
            mixed.join("; ")
        ));
    }
    out
}

fn render_info(archive: &Archive, rows: &[SplitRow]) -> String {
    let header = [
        "task",
        "split",
        "episodes",
        "successes",
        "frames",
        "image",
        "cameras",
        "render",
        "MB",
    ];
    let mut table: Vec<Vec<String>> = rows
        .iter()
        .map(|row| {
            let episodes = if row.truncated > 0 {
                format!("{} ({} truncated)", row.episodes, row.truncated)
            } else {
                row.episodes.to_string()
            };
            vec![
                row.task.clone(),
                row.split.clone(),
                episodes,
                row.successes.to_string(),
                row.frames.to_string(),
                row.image_size.clone(),
                row.cameras.clone(),
                row.render.clone(),
                format!("{:.1}", row.bytes as f64 / 1e6),
            ]
        })
        .collect();
    let total_bytes: u64 = rows.iter().map(|row| row.bytes).sum();
    let total = |f: fn(&SplitRow) -> u64| rows.iter().map(f).sum::<u64>().to_string();
    table.push(vec![
        "total".into(),
        String::new(),
        total(|row| row.episodes),
        total(|row| row.successes),
        total(|row| row.frames),
        String::new(),
        String::new(),
        String::new(),
        format!("{:.1}", total_bytes as f64 / 1e6),
    ]);
    let mut out = format!("archive {}\n\n", archive.root.display());
    out.push_str(&markdown_table(&header, &table));
    if !archive.ignored.is_empty() {
        out.push_str(&format!(
            "\n{} non-episode file(s) ignored (e.g. {}); `pvrkit archive validate` lists them\n",
            archive.ignored.len(),
            archive.ignored[0].display()
        ));
    }
    out
}

fn validate(root: &std::path::Path) -> anyhow::Result<ExitCode> {
    let archive = Archive::open(root)?;
    let bar = progress::bar(archive.episodes.len() as u64, "episodes");
    bar.set_prefix("validate");
    let problems = validate::check_archive(&archive, &mut |_| bar.inc(1));
    bar.finish_and_clear();
    for problem in &problems {
        println!("{problem}");
    }
    let files_with_problems = {
        let mut paths: Vec<_> = problems.iter().map(|p| &p.path).collect();
        paths.dedup();
        paths.len()
    };
    if problems.is_empty() {
        println!(
            "{}: {} episode(s), no problems",
            archive.root.display(),
            archive.episodes.len()
        );
        Ok(ExitCode::SUCCESS)
    } else {
        println!(
            "{}: {} problem(s) in {} file(s) of {} episode(s)",
            archive.root.display(),
            problems.len(),
            files_with_problems,
            archive.episodes.len()
        );
        Ok(ExitCode::from(PROBLEMS_FOUND))
    }
}
