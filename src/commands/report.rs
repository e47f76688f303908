//! `pvrkit report`: a study's results as `report.md` and a self-contained
//! `report.html`, with the PNG figures under `figures/` (see `pvrkit::report`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use pvrkit::atomic::write_atomically;
use pvrkit::report::{self, Block, Document, EpisodeRef, Options};

use super::markdown_table;

#[derive(Args)]
pub struct ReportArgs {
    /// A study file (`*.toml`: its `out` directory is reported) or a study's
    /// results directory (archive/, cache/, metrics/, probe/, runs/, eval/).
    pub input: PathBuf,
    /// Directory for report.md, report.html and figures/ (created if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// The episode of the PCA figure, `<task>/<split>/<seed>` [default: the
    /// first test episode of the first task].
    #[arg(long)]
    pub pca_episode: Option<EpisodeRef>,
}

pub fn run(args: ReportArgs) -> anyhow::Result<ExitCode> {
    let results = results_dir(&args.input)?;
    let options = Options {
        pca_episode: args.pca_episode.clone(),
    };
    let report = report::build(&results, &options)?;
    let figures = report.figures();
    let (markdown_path, html_path, figures_dir) = report::output_paths(&args.out);
    report::figures::draw(&figures, &figures_dir)?;
    let document = report.document(&figures);

    let mut pngs = BTreeMap::new();
    for file in document.figure_files() {
        let path = args.out.join(file);
        let bytes = std::fs::read(&path)
            .with_context(|| format!("reading the figure {}", path.display()))?;
        pngs.insert(file.to_string(), bytes);
    }
    write_atomically(&markdown_path, markdown(&document).as_bytes())?;
    write_atomically(
        &html_path,
        report::html(&document, "pvrkit report", &pngs).as_bytes(),
    )?;

    println!(
        "report of {}: {}, {} ({} figures)",
        results.display(),
        markdown_path.display(),
        html_path.display(),
        figures.len()
    );
    if !report.notes.is_empty() {
        println!(
            "{} note(s) on missing parts, listed at the end of the report",
            report.notes.len()
        );
    }
    Ok(ExitCode::SUCCESS)
}

/// The results directory: the argument itself, or a study file's `out`.
fn results_dir(input: &Path) -> anyhow::Result<PathBuf> {
    let is_study = input.extension().and_then(|e| e.to_str()) == Some("toml");
    if is_study && input.is_file() {
        return Ok(pvrkit::study::Study::load(input)?.out);
    }
    if is_study {
        anyhow::bail!("{}: no such study file", input.display());
    }
    Ok(input.to_path_buf())
}

/// The document as Markdown (tables by the shared helper).
fn markdown(document: &Document) -> String {
    let mut out = String::new();
    for block in &document.blocks {
        match block {
            Block::Heading(level, text) => {
                out += &format!("{} {text}\n\n", "#".repeat(*level as usize));
            }
            Block::Paragraph(text) => out += &format!("{text}\n\n"),
            Block::List(items) => {
                for item in items {
                    out += &format!("- {item}\n");
                }
                out += "\n";
            }
            Block::Table(table) => {
                let header: Vec<&str> = table.header.iter().map(String::as_str).collect();
                out += &markdown_table(&header, &table.rows);
                out += "\n";
            }
            Block::Figure { file, caption } => {
                out += &format!("![{caption}]({file})\n\n*{caption}*\n\n");
            }
        }
    }
    out
}
