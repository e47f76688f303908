//! `pvrkit report`: a study's results as Markdown and a self-contained HTML
//! page with PNG figures (the paper's Figs. 1, 3, 4, 6 and 7 and its tests).
//!
//! The input is a study's output directory:
//!
//! ```text
//! RESULTS/study.json                where the archive and the caches are (`study run`)
//! RESULTS/archive/                  the MCAP archive (optional; else study.json's)
//! RESULTS/cache/*/                  feature caches (without study.json)
//! RESULTS/metrics/<pvr>.json        `pvrkit metrics --json`, also <pvr>+<aug>.json
//! RESULTS/probe/<pvr>.json          `pvrkit probe --json`
//! RESULTS/runs/<pvr>/<task>/<augmentation>/seed<k>/run.json
//! RESULTS/eval/episodes.parquet     one row per evaluation episode
//! ```
//!
//! Rust computes every number ([`build`]); Python only draws them, from a
//! JSON figure spec ([`figures::draw`]). Whatever part is missing becomes a
//! note in the report.

mod analysis;
mod document;
pub mod figures;
pub mod load;
mod tables;

use std::path::{Path, PathBuf};

use crate::augment::Augmentation;
use crate::evaluate::episodes::EpisodeRow;
use crate::policy::PolicyKind;
use crate::{Error, Result};

pub use analysis::{Comparison, Correlation, Measure, Measures, PcaPanel, Success, SummaryRow};
pub use document::{html, markdown, markdown_table, Block, Document, Table};
pub use figures::Figure;
pub use load::Results;

/// `<task>/<split>/<seed>`: the episode whose features the PCA figure shows.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct EpisodeRef {
    pub task: String,
    pub split: String,
    pub seed: u64,
}

impl std::str::FromStr for EpisodeRef {
    type Err = Error;

    fn from_str(text: &str) -> Result<Self> {
        let bad = || {
            Error::InvalidArgument(format!(
                "episode {text:?}: expected <task>/<split>/<seed>, e.g. drawer-open/test/1000000"
            ))
        };
        let parts: Vec<&str> = text.split('/').collect();
        let [task, split, seed] = parts[..] else {
            return Err(bad());
        };
        if task.is_empty() || split.is_empty() {
            return Err(bad());
        }
        Ok(EpisodeRef {
            task: task.into(),
            split: split.into(),
            seed: seed.parse().map_err(|_| bad())?,
        })
    }
}

impl std::fmt::Display for EpisodeRef {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}/{}", self.task, self.split, self.seed)
    }
}

#[derive(Clone, Debug, Default)]
pub struct Options {
    /// The PCA figure's episode; default the first test episode of the first task.
    pub pca_episode: Option<EpisodeRef>,
}

/// Every number of the report.
pub struct Report {
    pub results: Results,
    /// The MLP's success over the single-frame PVRs: the paper's main analyses.
    pub success: Option<Success>,
    /// Which PVRs those are.
    pub coverage: analysis::Coverage,
    /// The headline against the paper's averages and tests.
    pub headline: Option<analysis::Headline>,
    pub by_task: Vec<SummaryRow>,
    pub by_pvr: Vec<SummaryRow>,
    pub comparisons: Vec<Comparison>,
    pub measures: Vec<Measures>,
    pub correlations: Vec<Correlation>,
    pub pca: Vec<PcaPanel>,
    pub pca_episode: Option<EpisodeRef>,
    /// Table II: the runs of every policy but the paper's MLP — the causal
    /// transformer's, … — (empty when the study has none).
    pub table_ii: Vec<analysis::PolicyRow>,
    /// Table III: the video PVRs (empty when the study has none).
    pub video: Vec<analysis::VideoRow>,
    /// What is missing or could not be computed, in the order found.
    pub notes: Vec<String>,
}

/// Reads the results directory `dir` and computes the report.
pub fn build(dir: &Path, options: &Options) -> Result<Report> {
    let results = load::load(dir)?;
    let mut notes = results.notes.clone();
    // The paper's main analyses are of its MLP (the first policy type); every
    // other policy is in Table II.
    let paper = PolicyKind::default().name();
    let mlp_rows: Option<Vec<EpisodeRow>> = results.eval.as_ref().map(|eval| {
        eval.iter()
            .filter(|row| row.policy == paper)
            .cloned()
            .collect()
    });
    let table_ii = analysis::table_ii(results.eval.as_deref().unwrap_or(&[]), paper)?;
    let every_pvr = match &mlp_rows {
        Some(eval) if eval.is_empty() && table_ii.is_empty() => {
            notes.push(format!("{} holds no episode", load::EVAL_FILE));
            None
        }
        Some(eval) if eval.is_empty() => None,
        Some(eval) => Some(analysis::success(eval)?),
        None => None,
    };
    // The main analyses never pool a video PVR (Table III is its experiment).
    let success = every_pvr.as_ref().and_then(Success::single_frame);
    let video_success = every_pvr
        .as_ref()
        .and_then(|s| s.of_role(crate::encoders::registry::Role::Video));
    let (by_task, by_pvr, comparisons) = match &success {
        Some(success) => {
            if !success.augmentations.contains(&Augmentation::None) {
                notes.push(
                    "no run was evaluated with augmentation none: no gains and no average success"
                        .into(),
                );
            }
            (
                analysis::summary(success, true),
                analysis::summary(success, false),
                analysis::comparisons(success, &mut notes)?,
            )
        }
        None => Default::default(),
    };
    let headline = success.as_ref().map(analysis::headline).transpose()?;
    let measures = analysis::measures(&results, success.as_ref());
    for m in &measures {
        let missing: Vec<&str> = [
            (m.short_range.is_none(), "metrics"),
            (m.progression_loss.is_none(), "probe"),
            (
                m.average_success.is_none() && success.is_some(),
                "evaluation with augmentation none",
            ),
        ]
        .into_iter()
        .filter_map(|(missing, what)| missing.then_some(what))
        .collect();
        if !missing.is_empty() {
            notes.push(format!("{}: no {}", m.pvr, missing.join(", no ")));
        }
    }
    let correlations = analysis::correlations(&measures, &mut notes);
    let mut per_pvr = by_pvr.clone();
    if let Some(video_success) = &video_success {
        per_pvr.extend(analysis::summary(video_success, false));
    }
    let video = analysis::video_table(&results, &per_pvr);
    let pca = analysis::pca(
        &results,
        options.pca_episode.as_ref(),
        every_pvr.as_ref(),
        &mut notes,
    )?;
    check_keys(&results, &mut notes);
    let everything = analysis::Coverage::of(&results.pvrs());
    let coverage = match &success {
        Some(success) => analysis::Coverage {
            video: everything.video,
            ..analysis::Coverage::of(&success.pvrs)
        },
        None => everything,
    };
    Ok(Report {
        coverage,
        results,
        success,
        headline,
        by_task,
        by_pvr,
        comparisons,
        measures,
        correlations,
        pca,
        pca_episode: options.pca_episode.clone(),
        table_ii,
        video,
        notes,
    })
}

/// Every input of a PVR should come from the features of its cache: a note
/// for each one that names another cache key.
fn check_keys(results: &Results, notes: &mut Vec<String>) {
    for (pvr, cache) in &results.caches {
        let key = &cache.manifest.key_hash;
        let mut other = |what: String, found: &str| {
            if found != key {
                notes.push(format!(
                    "{what} names cache key {found}, but cache/{pvr} holds key {key}"
                ));
            }
        };
        if let Some((path, metrics)) = results.metrics.get(pvr) {
            other(results.show(path), &metrics.key_hash);
        }
        if let Some((path, probe)) = results.probe.get(pvr) {
            other(results.show(path), &probe.key_hash);
        }
        let mut eval_keys: Vec<&str> = results
            .eval
            .iter()
            .flatten()
            .filter(|e| &e.pvr == pvr)
            .map(|e| e.cache_key_hash.as_str())
            .collect();
        eval_keys.sort();
        eval_keys.dedup();
        for found in eval_keys {
            other(format!("{} ({pvr} rows)", load::EVAL_FILE), found);
        }
        let mut run_keys: Vec<&str> = results
            .runs
            .iter()
            .filter(|r| &r.info.pvr == pvr)
            .map(|r| r.info.cache.key_hash.as_str())
            .collect();
        run_keys.sort();
        run_keys.dedup();
        for found in run_keys {
            other(format!("runs/{pvr}"), found);
        }
    }
}

/// The files `pvrkit report --out DIR` writes, relative to DIR.
pub const MARKDOWN_FILE: &str = "report.md";
pub const HTML_FILE: &str = "report.html";
pub const FIGURES_DIR: &str = "figures";

/// Where a report's files go.
pub fn output_paths(out: &Path) -> (PathBuf, PathBuf, PathBuf) {
    (
        out.join(MARKDOWN_FILE),
        out.join(HTML_FILE),
        out.join(FIGURES_DIR),
    )
}

/// What to report, into which directory.
#[derive(Clone, Debug, Default)]
pub struct ReportRequest {
    /// A study's results directory (archive/, cache/, metrics/, probe/, runs/, eval/).
    pub results: PathBuf,
    /// Directory for report.md, report.html and figures/ (created if missing).
    pub out: PathBuf,
    pub options: Options,
}

/// What [`write`] wrote.
#[derive(Clone, Debug)]
pub struct Written {
    pub markdown: PathBuf,
    pub html: PathBuf,
    pub figures: usize,
    /// Notes on missing parts (listed at the end of the report).
    pub notes: usize,
}

/// The results directory named by `input`: a study file's `out`, or the
/// directory itself.
pub fn results_dir(input: &Path) -> Result<PathBuf> {
    let is_study = input.extension().and_then(|e| e.to_str()) == Some("toml");
    if is_study && input.is_file() {
        return Ok(crate::study::Study::load(input)?.out);
    }
    if is_study {
        return Err(Error::InvalidArgument(format!(
            "{}: no such study file",
            input.display()
        )));
    }
    Ok(input.to_path_buf())
}

/// Builds the report, draws its figures and writes report.md and the
/// self-contained report.html (each atomically).
pub fn write(request: &ReportRequest) -> Result<Written> {
    let report = build(&request.results, &request.options)?;
    let figures = report.figures();
    let (markdown_path, html_path, figures_dir) = output_paths(&request.out);
    figures::draw(&figures, &figures_dir)?;
    let document = report.document(&figures);

    let mut pngs = std::collections::BTreeMap::new();
    for file in document.figure_files() {
        let path = request.out.join(file);
        let bytes = std::fs::read(&path).map_err(|source| Error::io(&path, source))?;
        pngs.insert(file.to_string(), bytes);
    }
    crate::atomic::write_atomically(&markdown_path, markdown(&document).as_bytes())?;
    crate::atomic::write_atomically(
        &html_path,
        html(&document, "pvrkit report", &pngs).as_bytes(),
    )?;
    Ok(Written {
        markdown: markdown_path,
        html: html_path,
        figures: figures.len(),
        notes: report.notes.len(),
    })
}
