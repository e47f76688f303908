//! The figures as a JSON spec that `python -m pvrkit_collect figures` draws
//! (python/collect/pvrkit_collect/figures.py): every number is computed here,
//! Python only places it. Each figure has a fixed pixel size (figsize × dpi,
//! no tight bounding box), checked against the PNG it gets back.

use std::path::Path;

use serde::Serialize;

use crate::{Error, Result};

use super::analysis::{Correlation, Fit, Measure};
use super::Report;
use crate::augment::Augmentation;
use crate::encoders::registry::Subgroup;

pub const DPI: u32 = 100;

/// One PNG to draw.
#[derive(Clone, Debug, Serialize)]
pub struct Figure {
    /// File name inside the figures directory.
    pub file: String,
    pub width: u32,
    pub height: u32,
    pub dpi: u32,
    pub title: String,
    #[serde(flatten)]
    pub plot: Plot,
    /// The report's caption (not drawn).
    #[serde(skip)]
    pub caption: String,
}

#[derive(Clone, Debug, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Plot {
    /// Grouped bars, one panel per grouping.
    Bars { panels: Vec<BarPanel> },
    /// Points with an optional fitted line, one panel per measure.
    Scatter { panels: Vec<ScatterPanel> },
    /// 2-D trajectories coloured by a value in [0, 1], a grid of panels.
    Trajectories {
        columns: usize,
        colour_label: String,
        panels: Vec<TrajectoryPanel>,
    },
}

#[derive(Clone, Debug, Serialize)]
pub struct BarPanel {
    pub title: String,
    pub ylabel: String,
    pub groups: Vec<String>,
    pub series: Vec<BarSeries>,
}

#[derive(Clone, Debug, Serialize)]
pub struct BarSeries {
    pub label: String,
    /// One per group; null where the group has no value.
    pub values: Vec<Option<f64>>,
    /// Printed above each bar ("+0.12"), or null.
    pub annotations: Vec<Option<String>>,
}

#[derive(Clone, Debug, Serialize)]
pub struct ScatterPanel {
    pub title: String,
    pub xlabel: String,
    pub ylabel: String,
    pub points: Vec<Point>,
    /// Least-squares lines: over all points (`group` null, drawn grey) and per subgroup.
    pub lines: Vec<Line>,
    /// Shown in the panel's corner (r and p over all points, or why there are none).
    pub annotation: String,
}

#[derive(Clone, Debug, Serialize)]
pub struct Point {
    pub label: String,
    /// The point's subgroup (its colour), or null.
    pub group: Option<String>,
    pub x: f64,
    pub y: f64,
}

/// y = intercept + slope · x drawn from x `from` to `to` (its points' range).
#[derive(Clone, Debug, Serialize)]
pub struct Line {
    /// The legend's text.
    pub label: String,
    /// The subgroup it fits, or null for all points.
    pub group: Option<String>,
    pub intercept: f64,
    pub slope: f64,
    pub from: f64,
    pub to: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct TrajectoryPanel {
    pub title: String,
    pub x: Vec<f32>,
    pub y: Vec<f32>,
    pub colour: Vec<f32>,
}

#[derive(Serialize)]
struct Spec<'a> {
    figures: &'a [Figure],
}

pub const SUCCESS_FIGURE: &str = "success_gains.png";
pub const FETCH_FIGURE: &str = "fetch_success.png";
pub const ENTANGLEMENT_FIGURE: &str = "entanglement_vs_success.png";
pub const PROGRESSION_FIGURE: &str = "progression_vs_success.png";
pub const PCA_FIGURE: &str = "pca_trajectories.png";

/// Fig. 4 draws no line for the non-temporal ResNets: "no trend emerged" (the paper's caption).
const FIG4_SUBGROUPS: [Subgroup; 2] = [Subgroup::Vit, Subgroup::TemporalResnet];

/// A scatter of `correlation`'s points with the all-PVR line and those of `subgroups`.
fn scatter_panel(correlation: &Correlation, subgroups: &[Subgroup]) -> Option<ScatterPanel> {
    if correlation.points.is_empty() {
        return None;
    }
    let fit_text = |fit: &Fit| match &fit.pearson {
        Ok(r) => format!("r = {:.2}, n = {}", r.statistic, fit.n),
        Err(_) => format!("n = {}", fit.n),
    };
    let line = |label: String, group: Option<Subgroup>, fit: &Fit| {
        fit.line.map(|(intercept, slope)| Line {
            label,
            group: group.map(|g| g.label().to_string()),
            intercept,
            slope,
            from: fit.x_range.0,
            to: fit.x_range.1,
        })
    };
    let mut lines: Vec<Line> = line(
        format!("all PVRs ({})", fit_text(&correlation.all)),
        None,
        &correlation.all,
    )
    .into_iter()
    .collect();
    lines.extend(
        correlation
            .subgroups
            .iter()
            .filter(|(group, _)| subgroups.contains(group))
            .filter_map(|(group, fit)| {
                line(
                    format!("{} ({})", group.label(), fit_text(fit)),
                    Some(*group),
                    fit,
                )
            }),
    );
    let all = &correlation.all;
    Some(ScatterPanel {
        title: format!(
            "{} vs {}",
            short_label(correlation.y),
            short_label(correlation.x)
        ),
        xlabel: correlation.x.label().into(),
        ylabel: correlation.y.label().into(),
        points: correlation
            .points
            .iter()
            .map(|(label, group, x, y)| Point {
                label: label.clone(),
                group: group.map(|g| g.label().to_string()),
                x: *x,
                y: *y,
            })
            .collect(),
        lines,
        annotation: match (&all.pearson, &all.spearman) {
            (Ok(r), Ok(rho)) => format!(
                "all PVRs: Pearson r = {:.3}, p = {}; Spearman ρ = {:.3}, p = {}; n = {}",
                r.statistic,
                p_text(r.pvalue),
                rho.statistic,
                p_text(rho.pvalue),
                r.n
            ),
            (Ok(r), Err(_)) => format!(
                "all PVRs: Pearson r = {:.3}, p = {}, n = {}",
                r.statistic,
                p_text(r.pvalue),
                r.n
            ),
            (Err(_), _) => format!("n = {}: no correlation", all.n),
        },
    })
}

/// Bars of each row's IQM success per augmentation, its gain over none above each bar.
fn success_panel(
    title: &str,
    rows: &[super::SummaryRow],
    augmentations: &[Augmentation],
) -> BarPanel {
    BarPanel {
        title: title.into(),
        ylabel: "IQM success".into(),
        groups: rows.iter().map(|r| r.name.clone()).collect(),
        series: augmentations
            .iter()
            .map(|&augmentation| BarSeries {
                label: augmentation.to_string(),
                values: rows
                    .iter()
                    .map(|r| r.success.get(&augmentation).copied())
                    .collect(),
                annotations: rows
                    .iter()
                    .map(|r| r.gain.get(&augmentation).map(|g| format!("{g:+.2}")))
                    .collect(),
            })
            .collect(),
    }
}

/// A panel title's name of a measure.
fn short_label(measure: Measure) -> &'static str {
    match measure {
        Measure::ShortRange => "short-range",
        Measure::LongRange => "long-range",
        Measure::EntanglementProduct => "short × long",
        Measure::ProgressionLoss => "progression loss",
        Measure::AverageSuccess => "success",
    }
}

fn p_text(p: f64) -> String {
    if p >= 1e-3 {
        format!("{p:.3}")
    } else {
        format!("{p:.1e}")
    }
}

impl Report {
    /// Fig. 7's bars: per task, none and TE, where the archive is of the Fetch suite.
    fn fetch_panel(&self) -> Option<BarPanel> {
        let success = self.success.as_ref()?;
        let shown: Vec<Augmentation> = [Augmentation::None, Augmentation::Te]
            .into_iter()
            .filter(|a| success.augmentations.contains(a))
            .collect();
        if self.results.suite != crate::suite::Suite::Fetch || shown.is_empty() {
            return None;
        }
        Some(success_panel(
            &format!("per Fetch task, mean over {}", self.coverage.describe()),
            &self.by_task,
            &shown,
        ))
    }

    /// The figures this report's data can fill.
    pub fn figures(&self) -> Vec<Figure> {
        let mut figures = Vec::new();
        if let Some(success) = &self.success {
            let panel = |title: &str, rows: &[super::SummaryRow]| {
                success_panel(title, rows, &success.augmentations)
            };
            figures.push(Figure {
                file: SUCCESS_FIGURE.into(),
                width: 1400,
                height: 520,
                dpi: DPI,
                title: "Success with each temporal augmentation (labels: gain over none)".into(),
                plot: Plot::Bars {
                    panels: vec![
                        panel(
                            &format!("(a) per task, mean over {}", self.coverage.describe()),
                            &self.by_task,
                        ),
                        panel(
                            &format!(
                                "(b) per {}, mean over tasks",
                                self.coverage.noun().trim_end_matches('s')
                            ),
                            &self.by_pvr,
                        ),
                    ],
                },
                caption: format!(
                    "Fig. 3: IQM success per task (a) and per {} (b) with each augmentation, \
                     over {}, sorted by TE; the numbers above the FLARE and TE bars are their \
                     gains over none.",
                    self.coverage.noun().trim_end_matches('s'),
                    self.coverage.describe()
                ),
            });
        }
        if let Some(panel) = self.fetch_panel() {
            figures.push(Figure {
                file: FETCH_FIGURE.into(),
                width: 700,
                height: 480,
                dpi: DPI,
                title: "Fetch tasks: success without and with TE".into(),
                plot: Plot::Bars {
                    panels: vec![panel],
                },
                caption: format!(
                    "Fig. 7: IQM success per Fetch task, the mean over {}, without \
                     augmentation and with TE; the number above the TE bar is its gain.",
                    self.coverage.describe()
                ),
            });
        }
        let scatter = |x: Measure, y: Measure, subgroups: &[Subgroup]| {
            let correlation = self.correlations.iter().find(|c| (c.x, c.y) == (x, y))?;
            scatter_panel(correlation, subgroups)
        };
        let entanglement: Vec<ScatterPanel> = [Measure::ShortRange, Measure::LongRange]
            .into_iter()
            .filter_map(|x| scatter(x, Measure::AverageSuccess, &FIG4_SUBGROUPS))
            .collect();
        if !entanglement.is_empty() {
            figures.push(Figure {
                file: ENTANGLEMENT_FIGURE.into(),
                width: 560 * entanglement.len() as u32,
                height: 480,
                dpi: DPI,
                title: "Temporal entanglement against average success".into(),
                plot: Plot::Scatter {
                    panels: entanglement,
                },
                caption: "Fig. 4: short- and long-range temporal entanglement of each PVR \
                          against its average success, with the least-squares line over all \
                          PVRs (grey) and over the ViT-based and the temporal ResNets (R3M, \
                          VIP, VFS) subgroups; as in the paper, no line for the other ResNets \
                          (their fit is in the table)."
                    .into(),
            });
        }
        let progression: Vec<ScatterPanel> = [
            (Measure::EntanglementProduct, Measure::ProgressionLoss),
            (Measure::ProgressionLoss, Measure::AverageSuccess),
        ]
        .into_iter()
        .filter_map(|(x, y)| scatter(x, y, &Subgroup::ALL))
        .collect();
        if !progression.is_empty() {
            figures.push(Figure {
                file: PROGRESSION_FIGURE.into(),
                width: 560 * progression.len() as u32,
                height: 480,
                dpi: DPI,
                title: "Task-progression loss against entanglement and success".into(),
                plot: Plot::Scatter {
                    panels: progression,
                },
                caption: "Fig. 6: left, each PVR's task-progression probe test loss against \
                          the product of its short- and long-range entanglement; right, its \
                          average success against that loss; least-squares lines over all \
                          PVRs (grey) and per subgroup."
                    .into(),
            });
        }
        if !self.pca.is_empty() {
            let columns = self.pca.len().min(4);
            let rows = self.pca.len().div_ceil(columns) as u32;
            figures.push(Figure {
                file: PCA_FIGURE.into(),
                width: 320 * columns as u32 + 120,
                height: 320 * rows + 60,
                dpi: DPI,
                title: match self.pca.first() {
                    Some(first) if self.pca.iter().all(|p| p.episode == first.episode) => {
                        format!("PCA of one expert episode's features ({})", first.episode)
                    }
                    _ => "PCA of one expert episode's features".into(),
                },
                plot: Plot::Trajectories {
                    columns,
                    colour_label: "trajectory stage (progress)".into(),
                    panels: self
                        .pca
                        .iter()
                        .map(|panel| TrajectoryPanel {
                            title: format!(
                                "{}: {}\nexpert: {}",
                                panel.pvr,
                                match panel.policy_success {
                                    Some((iqm, _)) => format!("policy {:.0} %", 100.0 * iqm),
                                    None => "policy not evaluated".into(),
                                },
                                match panel.first_success {
                                    Some(step) => format!("success at step {step}"),
                                    None => "failed".into(),
                                }
                            ),
                            x: panel.coords.iter().map(|c| c[0]).collect(),
                            y: panel.coords.iter().map(|c| c[1]).collect(),
                            colour: panel.progress.clone(),
                        })
                        .collect(),
                },
                caption: "Fig. 1: each PVR's features of one expert episode on their first \
                          two principal components, coloured by trajectory stage (the \
                          cache's progress label, start dark to end light); each title gives \
                          the success of the PVR's policy on that task (IQM over seeds, no \
                          augmentation), as the paper does, and below it whether the expert \
                          succeeded, and at which step."
                    .into(),
            });
        }
        figures
    }
}

/// Draws `figures` into `dir` with the project's Python and checks that every
/// PNG has its stated size.
pub fn draw(figures: &[Figure], dir: &Path) -> Result<()> {
    crate::atomic::create_dir_all(dir)?;
    if figures.is_empty() {
        return Ok(());
    }
    let scratch = tempfile::tempdir().map_err(|source| Error::io(std::env::temp_dir(), source))?;
    let spec_path = scratch.path().join("figures.json");
    let spec = serde_json::to_string(&Spec { figures }).map_err(|error| {
        Error::InvalidArgument(format!("figure spec does not serialise: {error}"))
    })?;
    std::fs::write(&spec_path, spec).map_err(|source| Error::io(&spec_path, source))?;
    let args = [
        "figures".to_string(),
        "--spec".to_string(),
        spec_path.display().to_string(),
        "--out".to_string(),
        dir.display().to_string(),
    ];
    let status = crate::python::run_collect(&args, &[])?;
    if !status.success() {
        return Err(Error::External {
            program: "python -m pvrkit_collect figures".into(),
            reason: format!("drawing the report's figures failed ({status})"),
        });
    }
    for figure in figures {
        let path = dir.join(&figure.file);
        let bytes = std::fs::read(&path).map_err(|source| Error::io(&path, source))?;
        match png_size(&bytes) {
            Some(size) if size == (figure.width, figure.height) => {}
            found => {
                return Err(Error::External {
                    program: "python -m pvrkit_collect figures".into(),
                    reason: format!(
                        "{}: expected a {}×{} PNG, found {}",
                        path.display(),
                        figure.width,
                        figure.height,
                        found
                            .map(|(w, h)| format!("{w}×{h}"))
                            .unwrap_or_else(|| "no PNG".into())
                    ),
                })
            }
        }
    }
    Ok(())
}

/// Width and height from a PNG's IHDR chunk, if `bytes` start like a PNG.
pub fn png_size(bytes: &[u8]) -> Option<(u32, u32)> {
    const SIGNATURE: &[u8] = b"\x89PNG\r\n\x1a\n";
    if bytes.len() < 24 || &bytes[..8] != SIGNATURE || &bytes[12..16] != b"IHDR" {
        return None;
    }
    let be =
        |at: usize| u32::from_be_bytes([bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]]);
    Some((be(16), be(20)))
}
