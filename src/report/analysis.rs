//! The report's numbers, all from `pvrkit::stats` and `pvrkit::pca`: success
//! per run and its IQM over seeds, the gains of the augmentations, the paired
//! tests, the per-PVR measures against success and the PCA of one episode.

use std::collections::{BTreeMap, BTreeSet};

use crate::augment::Augmentation;
use crate::cache::read_episode_file;
use crate::encoders::registry::{Role, Subgroup};
use crate::stats::{
    compare_paired, pearson, spearman, BootstrapConfig, CorrelationResult, PairedComparison,
};
use crate::{Error, Result};

use super::load::Results;
use super::EpisodeRef;
use crate::evaluate::episodes::EpisodeRow;

/// The augmentations in the order the report shows them.
pub const ORDER: [Augmentation; 4] = [
    Augmentation::None,
    Augmentation::Flare,
    Augmentation::Te,
    Augmentation::TePaperEq,
];

/// One (PVR, task, augmentation): each seed's success, and their IQM.
#[derive(Clone, Debug)]
pub struct Cell {
    /// (seed, success rate over its episodes, episodes).
    pub seeds: Vec<(u64, f64, usize)>,
    pub iqm: f64,
}

pub type CellKey = (String, String, Augmentation);

/// Success of every cell.
pub struct Success {
    pub cells: BTreeMap<CellKey, Cell>,
    pub pvrs: Vec<String>,
    pub tasks: Vec<String>,
    /// The augmentations evaluated, in [`ORDER`].
    pub augmentations: Vec<Augmentation>,
}

impl Success {
    pub fn cell(&self, pvr: &str, task: &str, augmentation: Augmentation) -> Option<&Cell> {
        self.cells
            .get(&(pvr.to_string(), task.to_string(), augmentation))
    }

    /// The cells of the (PVR, task) pairs `keep` keeps; `None` if none is kept.
    pub fn restricted(&self, keep: impl Fn(&str, &str) -> bool) -> Option<Success> {
        let cells: BTreeMap<CellKey, Cell> = self
            .cells
            .iter()
            .filter(|((pvr, task, _), _)| keep(pvr, task))
            .map(|(key, cell)| (key.clone(), cell.clone()))
            .collect();
        if cells.is_empty() {
            return None;
        }
        let present: BTreeSet<Augmentation> = cells.keys().map(|k| k.2).collect();
        Some(Success {
            pvrs: self
                .pvrs
                .iter()
                .filter(|pvr| cells.keys().any(|k| &k.0 == *pvr))
                .cloned()
                .collect(),
            tasks: self
                .tasks
                .iter()
                .filter(|task| cells.keys().any(|k| &k.1 == *task))
                .cloned()
                .collect(),
            augmentations: ORDER.into_iter().filter(|a| present.contains(a)).collect(),
            cells,
        })
    }

    /// The cells of the PVRs of `role`.
    pub fn of_role(&self, role: Role) -> Option<Success> {
        self.restricted(|pvr, _| Role::of(pvr) == role)
    }

    /// The cells of the single-frame PVRs: the paper's main analyses.
    pub fn single_frame(&self) -> Option<Success> {
        self.restricted(|pvr, _| Role::of(pvr) != Role::Video)
    }

    /// The mean over cells of the IQM success with `augmentation`, and the number of cells.
    pub fn average(&self, augmentation: Augmentation) -> Option<(f64, usize)> {
        let values: Vec<f64> = self
            .cells
            .iter()
            .filter(|(key, _)| key.2 == augmentation)
            .map(|(_, cell)| cell.iqm)
            .collect();
        (!values.is_empty()).then(|| (mean(&values), values.len()))
    }
}

/// The PVRs a report's main analyses cover: the single-frame ones, of which
/// Table I's PVRs are the paper's and the rest weight-free baselines (or
/// encoders outside the zoo).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Coverage {
    pub table_i: Vec<String>,
    pub baselines: Vec<String>,
    /// Video PVRs found in the results, kept out of the main analyses.
    pub video: Vec<String>,
}

impl Coverage {
    pub fn of<'a>(pvrs: impl IntoIterator<Item = &'a String>) -> Coverage {
        let mut coverage = Coverage::default();
        for pvr in pvrs {
            match Role::of(pvr) {
                Role::TableI => coverage.table_i.push(pvr.clone()),
                Role::Baseline => coverage.baselines.push(pvr.clone()),
                Role::Video => coverage.video.push(pvr.clone()),
            }
        }
        coverage
    }

    /// "9 Table I PVRs and 2 weight-free baselines": what a mean over the
    /// single-frame PVRs is over (baselines are never called PVRs).
    pub fn describe(&self) -> String {
        self.parts(false)
    }

    /// [`Coverage::describe`] with each part's ids in brackets.
    pub fn listed(&self) -> String {
        self.parts(true)
    }

    fn parts(&self, with_ids: bool) -> String {
        let part = |ids: &[String], one: &str, many: &str| {
            let mut text = match ids.len() {
                1 => format!("1 {one}"),
                n => format!("{n} {many}"),
            };
            if with_ids {
                text.push_str(&format!(" ({})", ids.join(", ")));
            }
            text
        };
        let mut parts = Vec::new();
        if !self.table_i.is_empty() {
            parts.push(part(&self.table_i, "Table I PVR", "Table I PVRs"));
        }
        if !self.baselines.is_empty() {
            parts.push(part(
                &self.baselines,
                "weight-free baseline",
                "weight-free baselines",
            ));
        }
        if parts.is_empty() {
            return "no encoder".into();
        }
        parts.join(" and ")
    }

    /// "PVRs" where every single-frame encoder is one of Table I's, else "encoders".
    pub fn noun(&self) -> &'static str {
        if self.baselines.is_empty() {
            "PVRs"
        } else {
            "encoders"
        }
    }
}

/// Success = mean over a run's episodes; IQM over the seeds of each cell
/// (`episodes::summarize`, the numbers `pvrkit evaluate` prints).
pub fn success(eval: &[EpisodeRow]) -> Result<Success> {
    let summary = crate::evaluate::episodes::summarize(eval)?;
    let augmentation = |text: &str| {
        <Augmentation as clap::ValueEnum>::from_str(text, false)
            .map_err(|_| Error::InvalidArgument(format!("unknown augmentation {text:?}")))
    };
    let mut cells = BTreeMap::new();
    for condition in &summary.conditions {
        let seeds = summary
            .runs
            .iter()
            .filter(|run| {
                (&run.pvr, &run.task, &run.augmentation)
                    == (&condition.pvr, &condition.task, &condition.augmentation)
            })
            .map(|run| (run.seed, run.success_rate, run.episodes))
            .collect();
        cells.insert(
            (
                condition.pvr.clone(),
                condition.task.clone(),
                augmentation(&condition.augmentation)?,
            ),
            Cell {
                seeds,
                iqm: condition.iqm_success,
            },
        );
    }
    let pvrs: BTreeSet<String> = cells.keys().map(|k| k.0.clone()).collect();
    let tasks: BTreeSet<String> = cells.keys().map(|k| k.1.clone()).collect();
    let present: BTreeSet<Augmentation> = cells.keys().map(|k| k.2).collect();
    Ok(Success {
        cells,
        pvrs: pvrs.into_iter().collect(),
        tasks: tasks.into_iter().collect(),
        augmentations: ORDER.into_iter().filter(|a| present.contains(a)).collect(),
    })
}

/// Success over seeds: the mean and the sample standard deviation (0 for one seed).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Spread {
    pub mean: f64,
    pub std: f64,
    pub seeds: usize,
}

impl Spread {
    fn of(rates: &[f64]) -> Spread {
        let mean = crate::stats::mean(rates);
        let std = if rates.len() > 1 {
            let squares: f64 = rates.iter().map(|r| (r - mean).powi(2)).sum();
            (squares / (rates.len() - 1) as f64).sqrt()
        } else {
            0.0
        };
        Spread {
            mean,
            std,
            seeds: rates.len(),
        }
    }
}

/// Table II: one condition of a policy other than the paper's MLP (policy
/// type, PVR, augmentation, chunk execution), its success per task and
/// averaged over tasks, over seeds.
#[derive(Clone, Debug, PartialEq)]
pub struct PolicyRow {
    /// The policy type, as run.json names it.
    pub policy: String,
    pub pvr: String,
    pub augmentation: Augmentation,
    pub chunk_execution: Option<String>,
    pub per_task: BTreeMap<String, Spread>,
    /// Per seed, the mean over the tasks it was evaluated on; then over seeds.
    pub average: Spread,
}

/// Table II from the evaluation rows of every policy but the paper's MLP
/// (`paper`: its name; the causal transformer and any other type).
pub fn table_ii(eval: &[EpisodeRow], paper: &str) -> Result<Vec<PolicyRow>> {
    let rows: Vec<EpisodeRow> = eval.iter().filter(|r| r.policy != paper).cloned().collect();
    let summary = crate::evaluate::episodes::summarize(&rows)?;
    type Condition = (String, String, String, Option<String>);
    // Per condition, per seed: task → success rate.
    let mut conditions: BTreeMap<Condition, BTreeMap<u64, BTreeMap<String, f64>>> = BTreeMap::new();
    for run in &summary.runs {
        let key = (
            run.policy.clone(),
            run.pvr.clone(),
            run.augmentation.clone(),
            run.chunk_execution.clone(),
        );
        conditions
            .entry(key)
            .or_default()
            .entry(run.seed)
            .or_default()
            .insert(run.task.clone(), run.success_rate);
    }
    conditions
        .into_iter()
        .map(|((policy, pvr, augmentation, chunk_execution), seeds)| {
            let tasks: BTreeSet<&String> = seeds.values().flat_map(|t| t.keys()).collect();
            let per_task = tasks
                .into_iter()
                .map(|task| {
                    let rates: Vec<f64> = seeds
                        .values()
                        .filter_map(|t| t.get(task))
                        .copied()
                        .collect();
                    (task.clone(), Spread::of(&rates))
                })
                .collect();
            let averages: Vec<f64> = seeds
                .values()
                .map(|tasks| crate::stats::mean(&tasks.values().copied().collect::<Vec<_>>()))
                .collect();
            Ok(PolicyRow {
                policy,
                pvr,
                augmentation: <Augmentation as clap::ValueEnum>::from_str(&augmentation, false)
                    .map_err(|_| {
                        Error::InvalidArgument(format!("unknown augmentation {augmentation:?}"))
                    })?,
                chunk_execution,
                per_task,
                average: Spread::of(&averages),
            })
        })
        .collect()
}

/// One row of a Fig. 3 summary: a task (over PVRs) or a PVR (over tasks).
#[derive(Clone, Debug)]
pub struct SummaryRow {
    pub name: String,
    /// Mean of the cells' IQM success, per augmentation present.
    pub success: BTreeMap<Augmentation, f64>,
    /// Mean over the cells that have both of (IQM aug − IQM none), per
    /// augmentation other than none.
    pub gain: BTreeMap<Augmentation, f64>,
}

/// Fig. 3: per task (`by_task`) or per PVR, sorted by TE success, best first.
pub fn summary(success: &Success, by_task: bool) -> Vec<SummaryRow> {
    let names = if by_task {
        &success.tasks
    } else {
        &success.pvrs
    };
    let others = if by_task {
        &success.pvrs
    } else {
        &success.tasks
    };
    let mut rows: Vec<SummaryRow> = names
        .iter()
        .map(|name| {
            let cell = |other: &String, augmentation| {
                let (pvr, task) = if by_task {
                    (other, name)
                } else {
                    (name, other)
                };
                success.cell(pvr, task, augmentation).map(|c| c.iqm)
            };
            let mut row = SummaryRow {
                name: name.clone(),
                success: BTreeMap::new(),
                gain: BTreeMap::new(),
            };
            for &augmentation in &success.augmentations {
                let values: Vec<f64> = others
                    .iter()
                    .filter_map(|o| cell(o, augmentation))
                    .collect();
                if !values.is_empty() {
                    row.success.insert(augmentation, mean(&values));
                }
                if augmentation == Augmentation::None {
                    continue;
                }
                let gains: Vec<f64> = others
                    .iter()
                    .filter_map(|o| Some(cell(o, augmentation)? - cell(o, Augmentation::None)?))
                    .collect();
                if !gains.is_empty() {
                    row.gain.insert(augmentation, mean(&gains));
                }
            }
            row
        })
        .collect();
    let sort_by = [Augmentation::Te, Augmentation::None]
        .into_iter()
        .find(|a| success.augmentations.contains(a))
        .or(success.augmentations.first().copied());
    if let Some(augmentation) = sort_by {
        let key = |row: &SummaryRow| row.success.get(&augmentation).copied().unwrap_or(f64::MIN);
        rows.sort_by(|a, b| key(b).total_cmp(&key(a)).then(a.name.cmp(&b.name)));
    }
    rows
}

fn mean(values: &[f64]) -> f64 {
    values.iter().sum::<f64>() / values.len() as f64
}

/// The three comparisons of the paper, as (a, b): differences a − b.
pub const COMPARISONS: [(Augmentation, Augmentation); 3] = [
    (Augmentation::Te, Augmentation::None),
    (Augmentation::Te, Augmentation::Flare),
    (Augmentation::Flare, Augmentation::None),
];

/// What one pair of a paired comparison is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PairUnit {
    /// One trained policy: the success rate of (PVR, task, seed) with a and
    /// with b, seeds paired by number. The default, since a trained policy is
    /// the unit that is drawn independently: n = PVRs × tasks × seeds (700 on
    /// the paper's design).
    Seed,
    /// One (PVR, task) cell: its IQM over seeds with a and with b.
    Cell,
}

impl PairUnit {
    pub fn label(self) -> &'static str {
        match self {
            PairUnit::Seed => "(PVR, task, seed)",
            PairUnit::Cell => "(PVR, task) IQM",
        }
    }
}

/// A paired test of two augmentations at one unit.
pub struct Comparison {
    pub a: Augmentation,
    pub b: Augmentation,
    pub unit: PairUnit,
    pub result: PairedComparison,
}

/// Seeded, so the report's intervals are the same on every run.
pub fn bootstrap() -> BootstrapConfig {
    BootstrapConfig::default()
}

/// The paired tests of [`COMPARISONS`]; a comparison without a pair is a note.
pub fn comparisons(success: &Success, notes: &mut Vec<String>) -> Result<Vec<Comparison>> {
    let mut out = Vec::new();
    for (a, b) in COMPARISONS {
        let missing: Vec<String> = [a, b]
            .into_iter()
            .filter(|x| !success.augmentations.contains(x))
            .map(|x| x.to_string())
            .collect();
        if !missing.is_empty() {
            notes.push(format!(
                "{a} vs {b}: not tested, no evaluated run with augmentation {}",
                missing.join(" or ")
            ));
            continue;
        }
        for unit in [PairUnit::Seed, PairUnit::Cell] {
            let (xs, ys) = pairs(success, a, b, unit);
            if xs.is_empty() {
                notes.push(format!(
                    "{a} vs {b}: not tested per {}, no pair was evaluated with both",
                    unit.label()
                ));
                continue;
            }
            let result = compare_paired(&xs, &ys, None, &bootstrap())?;
            for (test, outcome) in [
                ("Wilcoxon", result.wilcoxon.as_ref().err()),
                ("t-test", result.ttest.as_ref().err()),
            ] {
                if let Some(error) = outcome {
                    notes.push(format!(
                        "{a} vs {b} per {}, {test}: n/a ({error})",
                        unit.label()
                    ));
                }
            }
            out.push(Comparison { a, b, unit, result });
        }
    }
    Ok(out)
}

/// The headline against the paper (§V-B, Fig. 3): average success with each
/// augmentation, TE against none and against FLARE, and TE against none per
/// task, all at the default unit, over the Table I PVRs where the results
/// have any, else over the single-frame encoders they have.
pub struct Headline {
    /// The PVRs averaged and tested.
    pub pvrs: Vec<String>,
    /// Whether they are Table I's (else baselines).
    pub table_i: bool,
    /// Mean over cells of the IQM success, and the number of cells, per augmentation.
    pub average: BTreeMap<Augmentation, (f64, usize)>,
    /// TE vs none and TE vs FLARE where both were evaluated.
    pub tests: Vec<Comparison>,
    /// Per task, TE vs none over its (PVR, seed) pairs.
    pub per_task: Vec<(String, Comparison)>,
}

/// The comparisons of the headline, as (a, b).
pub const HEADLINE_TESTS: [(Augmentation, Augmentation); 2] = [
    (Augmentation::Te, Augmentation::None),
    (Augmentation::Te, Augmentation::Flare),
];

/// The headline of `success` (the single-frame PVRs' cells).
pub fn headline(success: &Success) -> Result<Headline> {
    let coverage = Coverage::of(&success.pvrs);
    let table_i = !coverage.table_i.is_empty();
    let over = if table_i {
        success.of_role(Role::TableI)
    } else {
        success.restricted(|_, _| true)
    };
    let over = over.ok_or_else(|| Error::InvalidArgument("no cell to report".into()))?;
    let test = |success: &Success, a, b| -> Result<Option<Comparison>> {
        let (xs, ys) = pairs(success, a, b, PairUnit::Seed);
        if xs.is_empty() {
            return Ok(None);
        }
        Ok(Some(Comparison {
            a,
            b,
            unit: PairUnit::Seed,
            result: compare_paired(&xs, &ys, None, &bootstrap())?,
        }))
    };
    let mut tests = Vec::new();
    for (a, b) in HEADLINE_TESTS {
        tests.extend(test(&over, a, b)?);
    }
    let mut per_task = Vec::new();
    for task in &over.tasks {
        if let Some(one) = over.restricted(|_, t| t == task) {
            if let Some(comparison) = test(&one, Augmentation::Te, Augmentation::None)? {
                per_task.push((task.clone(), comparison));
            }
        }
    }
    Ok(Headline {
        average: over
            .augmentations
            .iter()
            .filter_map(|&a| Some((a, over.average(a)?)))
            .collect(),
        pvrs: over.pvrs.clone(),
        table_i,
        tests,
        per_task,
    })
}

/// The paired values of `a` and `b` at `unit`, in (PVR, task, seed) order.
fn pairs(
    success: &Success,
    a: Augmentation,
    b: Augmentation,
    unit: PairUnit,
) -> (Vec<f64>, Vec<f64>) {
    let (mut xs, mut ys) = (Vec::new(), Vec::new());
    for pvr in &success.pvrs {
        for task in &success.tasks {
            let (Some(x), Some(y)) = (success.cell(pvr, task, a), success.cell(pvr, task, b))
            else {
                continue;
            };
            match unit {
                PairUnit::Cell => {
                    xs.push(x.iqm);
                    ys.push(y.iqm);
                }
                PairUnit::Seed => {
                    for (seed, rate, _) in &x.seeds {
                        if let Some((_, other, _)) = y.seeds.iter().find(|s| s.0 == *seed) {
                            xs.push(*rate);
                            ys.push(*other);
                        }
                    }
                }
            }
        }
    }
    (xs, ys)
}

/// One PVR's measures next to its average success.
#[derive(Clone, Debug)]
pub struct Measures {
    pub pvr: String,
    /// The paper's subgroup of the PVR (from the zoo), for the subgroup fits.
    pub subgroup: Option<Subgroup>,
    /// Mean over tasks of the IQM success with augmentation none, and the
    /// number of tasks it averages.
    pub average_success: Option<(f64, usize)>,
    pub short_range: Option<f64>,
    pub long_range: Option<f64>,
    pub progression_loss: Option<f64>,
}

/// The measures of the single-frame PVRs (a video PVR's are Table III's
/// experiment, not the correlations').
pub fn measures(results: &Results, success: Option<&Success>) -> Vec<Measures> {
    results
        .pvrs()
        .into_iter()
        .filter(|pvr| Role::of(pvr) != Role::Video)
        .map(|pvr| {
            let average_success = success.and_then(|success| {
                let values: Vec<f64> = success
                    .tasks
                    .iter()
                    .filter_map(|task| success.cell(&pvr, task, Augmentation::None))
                    .map(|c| c.iqm)
                    .collect();
                (!values.is_empty()).then(|| (mean(&values), values.len()))
            });
            let metrics = results.metrics.get(&pvr).map(|(_, m)| m);
            Measures {
                subgroup: crate::encoders::registry::entry(&pvr).and_then(|e| e.subgroup),
                average_success,
                short_range: metrics.map(|m| m.short_range),
                long_range: metrics.map(|m| m.long_range),
                progression_loss: results.probe.get(&pvr).map(|(_, p)| p.mean),
                pvr,
            }
        })
        .collect()
}

/// One per-PVR quantity of a correlation's axes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Measure {
    ShortRange,
    LongRange,
    /// Short- times long-range entanglement (Fig. 6 left).
    EntanglementProduct,
    ProgressionLoss,
    AverageSuccess,
}

impl Measure {
    pub fn label(self) -> &'static str {
        match self {
            Measure::ShortRange => "short-range entanglement",
            Measure::LongRange => "long-range entanglement",
            Measure::EntanglementProduct => "short- × long-range entanglement",
            Measure::ProgressionLoss => "task-progression loss (probe test MSE)",
            Measure::AverageSuccess => "average success (IQM, none)",
        }
    }

    fn of(self, m: &Measures) -> Option<f64> {
        match self {
            Measure::ShortRange => m.short_range,
            Measure::LongRange => m.long_range,
            Measure::EntanglementProduct => Some(m.short_range? * m.long_range?),
            Measure::ProgressionLoss => m.progression_loss,
            Measure::AverageSuccess => m.average_success.map(|(s, _)| s),
        }
    }
}

/// The correlations the paper draws, as (x, y): Fig. 4 left and right, Fig. 6
/// left and right.
pub const CORRELATIONS: [(Measure, Measure); 4] = [
    (Measure::ShortRange, Measure::AverageSuccess),
    (Measure::LongRange, Measure::AverageSuccess),
    (Measure::EntanglementProduct, Measure::ProgressionLoss),
    (Measure::ProgressionLoss, Measure::AverageSuccess),
];

/// A correlation over some PVRs, and its least-squares line.
#[derive(Clone, Debug)]
pub struct Fit {
    pub n: usize,
    /// Pearson's r and p, or why there is none.
    pub pearson: std::result::Result<CorrelationResult, String>,
    /// Spearman's rank correlation, beside it.
    pub spearman: std::result::Result<CorrelationResult, String>,
    /// Least-squares line y = intercept + slope · x, where Pearson's r is defined.
    pub line: Option<(f64, f64)>,
    /// The x range the fit covers (and its line is drawn over).
    pub x_range: (f64, f64),
}

impl Fit {
    fn of(x: &[f64], y: &[f64]) -> Fit {
        let pearson = pearson(x, y).map_err(|error| error.to_string());
        Fit {
            n: x.len(),
            line: pearson.as_ref().ok().map(|_| least_squares(x, y)),
            pearson,
            spearman: spearman(x, y).map_err(|error| error.to_string()),
            x_range: x
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
                    (lo.min(v), hi.max(v))
                }),
        }
    }
}

/// Measure `x` against measure `y` over the PVRs that have both: over all of
/// them, and within each of the paper's subgroups.
pub struct Correlation {
    pub x: Measure,
    pub y: Measure,
    /// (PVR, its subgroup, x, y).
    pub points: Vec<(String, Option<Subgroup>, f64, f64)>,
    pub all: Fit,
    /// One per subgroup with at least one point, in [`Subgroup::ALL`] order.
    pub subgroups: Vec<(Subgroup, Fit)>,
}

impl Correlation {
    pub fn label(&self) -> String {
        format!("{} vs {}", self.x.label(), self.y.label())
    }
}

pub fn correlations(measures: &[Measures], notes: &mut Vec<String>) -> Vec<Correlation> {
    CORRELATIONS
        .into_iter()
        .map(|(x, y)| {
            let points: Vec<(String, Option<Subgroup>, f64, f64)> = measures
                .iter()
                .filter_map(|m| Some((m.pvr.clone(), m.subgroup, x.of(m)?, y.of(m)?)))
                .collect();
            let fit = |keep: &dyn Fn(Option<Subgroup>) -> bool| {
                let (xs, ys): (Vec<f64>, Vec<f64>) = points
                    .iter()
                    .filter(|p| keep(p.1))
                    .map(|p| (p.2, p.3))
                    .unzip();
                Fit::of(&xs, &ys)
            };
            let all = fit(&|_| true);
            if let Err(reason) = &all.pearson {
                notes.push(format!(
                    "{} vs {}: no correlation over {} PVR(s) ({reason})",
                    x.label(),
                    y.label(),
                    points.len()
                ));
            }
            let subgroups = Subgroup::ALL
                .into_iter()
                .filter(|&group| points.iter().any(|p| p.1 == Some(group)))
                .map(|group| (group, fit(&|found| found == Some(group))))
                .collect();
            Correlation {
                x,
                y,
                points,
                all,
                subgroups,
            }
        })
        .collect()
}

/// (intercept, slope) of the least-squares line (x not constant: Pearson
/// has checked that).
fn least_squares(x: &[f64], y: &[f64]) -> (f64, f64) {
    let (mx, my) = (mean(x), mean(y));
    let sxy: f64 = x.iter().zip(y).map(|(a, b)| (a - mx) * (b - my)).sum();
    let sxx: f64 = x.iter().map(|a| (a - mx) * (a - mx)).sum();
    let slope = sxy / sxx;
    (my - slope * mx, slope)
}

/// One PVR's expert episode on its first two principal components.
pub struct PcaPanel {
    pub pvr: String,
    pub episode: String,
    /// (PC1, PC2) per frame, in step order.
    pub coords: Vec<[f32; 2]>,
    /// The cache's progress label per frame: the trajectory stage.
    pub progress: Vec<f32>,
    pub explained: [f64; 2],
    /// The step of the episode's first success (`None`: the expert failed).
    pub first_success: Option<usize>,
    /// The episode's task, and the IQM success over seeds (and the number of
    /// seeds) of the PVR's policies on it without augmentation: what the
    /// paper writes next to each PVR's name.
    pub task: String,
    pub policy_success: Option<(f64, usize)>,
}

/// The task Fig. 1 shows by default, as the paper does, when the results have it.
pub const PCA_TASK: &str = "bin-picking";

/// The PCA of `episode` in every cache (default: the first test episode of
/// bin-picking, the paper's Fig. 1, else of the first task).
pub fn pca(
    results: &Results,
    episode: Option<&EpisodeRef>,
    success: Option<&Success>,
    notes: &mut Vec<String>,
) -> Result<Vec<PcaPanel>> {
    let mut panels = Vec::new();
    for (pvr, cache) in &results.caches {
        let stored = cache.stored()?;
        let chosen = match episode {
            Some(wanted) => stored.iter().find(|e| {
                e.task == wanted.task && e.split == wanted.split && e.seed == wanted.seed
            }),
            // stored() is sorted by task, split, seed: the first test episode
            // of bin-picking, else of the first task that has one.
            None => stored
                .iter()
                .find(|e| e.split == "test" && e.task == PCA_TASK)
                .or_else(|| stored.iter().find(|e| e.split == "test")),
        };
        let Some(chosen) = chosen else {
            notes.push(format!(
                "PCA: cache/{pvr} has no episode {}; its panel is left out",
                episode
                    .map(|e| e.to_string())
                    .unwrap_or_else(|| "in the test split".into())
            ));
            continue;
        };
        let rows = read_episode_file(&chosen.path)?;
        let projection = match crate::pca::project(&rows.features, rows.dim, 2) {
            Ok(projection) => projection,
            Err(Error::InvalidArgument(reason)) => {
                notes.push(format!("PCA of {pvr}, {}: {reason}", rows.episode_id));
                continue;
            }
            Err(error) => return Err(error),
        };
        panels.push(PcaPanel {
            pvr: pvr.clone(),
            coords: (0..rows.len())
                .map(|n| [projection.row(n)[0], projection.row(n)[1]])
                .collect(),
            progress: (0..rows.len()).map(|n| rows.progress(n)).collect(),
            explained: [
                projection.explained_variance_ratio[0],
                projection.explained_variance_ratio[1],
            ],
            first_success: rows.success.iter().position(|&s| s),
            episode: rows.episode_id,
            policy_success: success
                .and_then(|s| s.cell(pvr, &chosen.task, Augmentation::None))
                .map(|cell| (cell.iqm, cell.seeds.len())),
            task: chosen.task.clone(),
        });
    }
    Ok(panels)
}

/// Table III: one video PVR, or the image ViT-B/16 the paper compares them with.
#[derive(Clone, Debug)]
pub struct VideoRow {
    pub pvr: String,
    /// N_f: frames per feature (1 for the image ViT).
    pub frames: usize,
    /// T_p: seconds of inference per step, as the encode run that made the cache measured it.
    pub timing: Option<crate::encode::EncodeTiming>,
    /// Mean success over tasks (of the per-task IQM), per augmentation evaluated.
    pub success: BTreeMap<Augmentation, f64>,
}

/// The image PVR Table III compares the video PVRs with: the vanilla ViT-B/16.
pub const TABLE_III_IMAGE_PVR: &str = "vit-vitb16";

/// Table III, when the results hold a video PVR: each video PVR found, and
/// the vanilla ViT-B/16 if found too. `by_pvr` is the per-PVR summary (Fig. 3's).
pub fn video_table(results: &Results, by_pvr: &[SummaryRow]) -> Vec<VideoRow> {
    let window = |pvr: &str| {
        crate::encoders::entry(pvr)
            .map(|entry| entry.arch.family().window())
            .unwrap_or(1)
    };
    let pvrs = results.pvrs();
    if !pvrs.iter().any(|pvr| window(pvr) > 1) {
        return Vec::new();
    }
    pvrs.iter()
        .filter(|pvr| window(pvr) > 1 || pvr.as_str() == TABLE_III_IMAGE_PVR)
        .map(|pvr| VideoRow {
            pvr: pvr.clone(),
            frames: window(pvr),
            timing: results
                .encode_timing
                .get(pvr)
                .map(|(_, timing)| timing.clone()),
            success: by_pvr
                .iter()
                .find(|row| &row.name == pvr)
                .map(|row| row.success.clone())
                .unwrap_or_default(),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One evaluation episode of a transformer run on `task`.
    fn ct_row(
        augmentation: &str,
        seed: u64,
        task: &str,
        episode_seed: u64,
        success: bool,
    ) -> EpisodeRow {
        EpisodeRow {
            run: format!("runs/r3m/a+b/ct-{augmentation}/seed{seed}"),
            policy_sha256: format!("sha{seed}{augmentation}"),
            pvr: "r3m".into(),
            task: task.into(),
            augmentation: augmentation.into(),
            seed,
            policy: "ct".into(),
            chunk_execution: Some("receding".into()),
            episode_seed,
            success,
            steps: 10,
            first_success_step: success.then_some(9),
            cache_key_hash: "k".into(),
            seconds: BTreeMap::new(),
        }
    }

    #[test]
    fn table_ii_is_the_mean_over_seeds_per_task_and_of_the_per_seed_task_means() {
        // Seed 0: task a 2/2, task b 0/2; seed 1: a 1/2, b 1/2 (TE); MLP rows are left out.
        let mut rows = Vec::new();
        for (seed, a, b) in [
            (0, [true, true], [false, false]),
            (1, [true, false], [true, false]),
        ] {
            for (k, (sa, sb)) in a.iter().zip(b).enumerate() {
                rows.push(ct_row("te", seed, "a", k as u64, *sa));
                rows.push(ct_row("te", seed, "b", k as u64, sb));
            }
        }
        let mut mlp = ct_row("none", 0, "a", 0, true);
        (mlp.policy, mlp.chunk_execution) = ("mlp".into(), None);
        rows.push(mlp);
        let table = table_ii(&rows, "mlp").unwrap();
        assert_eq!(table.len(), 1);
        let row = &table[0];
        assert_eq!(row.augmentation, Augmentation::Te);
        assert_eq!(row.per_task["a"].mean, 0.75);
        assert_eq!(row.per_task["b"].mean, 0.25);
        assert!((row.per_task["a"].std - 0.5f64.sqrt() * 0.5).abs() < 1e-12);
        // Per seed: (1 + 0) / 2 and (0.5 + 0.5) / 2, so the average is 0.5 with no spread.
        assert_eq!(
            (row.average.mean, row.average.std, row.average.seeds),
            (0.5, 0.0, 2)
        );
    }

    /// Success of 2 PVRs × 1 task × 3 seeds with none and TE.
    fn grid() -> Success {
        let mut cells = BTreeMap::new();
        for (p, pvr) in ["a", "b"].into_iter().enumerate() {
            for (augmentation, lift) in [(Augmentation::None, 0.0), (Augmentation::Te, 0.3)] {
                let seeds: Vec<(u64, f64, usize)> = (0..3)
                    .map(|s| {
                        (
                            s,
                            0.1 * (s as f64 + p as f64) + lift * (1.0 + s as f64 / 10.0),
                            10,
                        )
                    })
                    .collect();
                let iqm = seeds.iter().map(|s| s.1).sum::<f64>() / 3.0;
                cells.insert(
                    (pvr.to_string(), "t".to_string(), augmentation),
                    Cell { seeds, iqm },
                );
            }
        }
        Success {
            cells,
            pvrs: vec!["a".into(), "b".into()],
            tasks: vec!["t".into()],
            augmentations: vec![Augmentation::None, Augmentation::Te],
        }
    }

    #[test]
    fn comparisons_pair_seeds_by_default_and_cells_second() {
        let mut notes = Vec::new();
        let found = comparisons(&grid(), &mut notes).unwrap();
        let te_none: Vec<&Comparison> = found
            .iter()
            .filter(|c| (c.a, c.b) == (Augmentation::Te, Augmentation::None))
            .collect();
        assert_eq!(te_none.len(), 2);
        assert_eq!(te_none[0].unit, PairUnit::Seed, "the default comes first");
        assert_eq!(te_none[0].result.n, 2 * 3, "PVRs × tasks × seeds");
        assert_eq!(te_none[1].unit, PairUnit::Cell);
        assert_eq!(te_none[1].result.n, 2);
        // FLARE was not evaluated: its comparisons are notes.
        assert!(notes.iter().any(|n| n.contains("flare")), "{notes:?}");
    }
}
