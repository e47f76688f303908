//! The report's text: its sections and tables, from the computed [`Report`].

use std::collections::BTreeMap;

use crate::augment::Augmentation;
use crate::stats::{CorrelationResult, Interval};

use super::analysis::{bootstrap, Coverage, SummaryRow};
use super::document::Document;
use super::figures::Figure;
use super::{load, Report, FIGURES_DIR};
use crate::encoders::registry::Role;
use crate::policy::PolicyKind;

fn rate(value: f64) -> String {
    format!("{value:.4}")
}

fn signed(value: f64) -> String {
    format!("{value:+.4}")
}

fn p_value(p: f64) -> String {
    if p >= 1e-3 {
        format!("{p:.4}")
    } else {
        format!("{p:.2e}")
    }
}

fn or_dash(value: Option<String>) -> String {
    value.unwrap_or_else(|| "–".into())
}

fn interval(estimate: f64, interval: &Interval) -> String {
    format!(
        "{estimate:+.4} [{:+.4}, {:+.4}]",
        interval.low, interval.high
    )
}

/// The paper's Table II: (task, CT, CT + TE) success in percent.
const PAPER_TABLE_II: [(&str, f64, f64); 4] = [
    ("peg-insert-side", 42.0, 62.0),
    ("bin-picking", 80.0, 90.0),
    ("disassemble", 54.0, 93.0),
    ("coffee-pull", 96.0, 100.0),
];

/// The paper's Table III: (PVR, N_f, T_p in seconds, VPVR, VPVR + TE in percent).
const PAPER_TABLE_III: [(&str, usize, f64, Option<(f64, f64)>); 4] = [
    ("vit-vitb16", 1, 0.025, None),
    ("timesformer-k400", 8, 0.145, Some((56.9, 62.4))),
    ("videomae-k400", 16, 0.265, Some((45.5, 44.8))),
    ("vivit-k400", 32, 0.550, Some((18.8, 24.9))),
];

/// The paper's average success over its 14 PVRs and 10 tasks (§V-B), in percent.
const PAPER_AVERAGE: [(Augmentation, f64); 3] = [
    (Augmentation::None, 56.11),
    (Augmentation::Flare, 58.34),
    (Augmentation::Te, 63.35),
];

/// The paper's p-values (§V-B) of the headline tests: (a, b, Wilcoxon, t-test).
const PAPER_TESTS: [(Augmentation, Augmentation, &str, &str); 2] = [
    (Augmentation::Te, Augmentation::None, "< 1e-30", "< 1e-26"),
    (
        Augmentation::Te,
        Augmentation::Flare,
        "≈ 4.38e-5",
        "≈ 1.47e-4",
    ),
];

/// "apart from the 'Pick and Place' and 'Shelf Place' tasks, TE significantly
/// enhances the average task performance" (§V-B): the ten tasks, and whether
/// the paper finds TE's gain significant on each.
const PAPER_TASK_GAINS: [(&str, bool); 10] = [
    ("assembly", true),
    ("coffee-pull", true),
    ("button-press-wall", true),
    ("pick-place-wall", false),
    ("bin-picking", true),
    ("drawer-open", true),
    ("peg-insert-side", true),
    ("shelf-place", false),
    ("disassemble", true),
    ("box-close", true),
];

/// The augmentations of the paper's headline, in its order.
const ORDER_HEADLINE: [Augmentation; 3] =
    [Augmentation::None, Augmentation::Flare, Augmentation::Te];

/// The level at which the report calls a per-task gain significant.
const SIGNIFICANCE: f64 = 0.05;

/// Augmentation names as the paper writes them.
fn name(augmentation: Augmentation) -> String {
    match augmentation {
        Augmentation::None => "none".into(),
        Augmentation::Flare => "FLARE".into(),
        Augmentation::Te => "TE".into(),
        Augmentation::TePaperEq => "TE (paper eq.)".into(),
    }
}

impl Report {
    /// The report as blocks; `figures` are those drawn (referenced under
    /// `figures/`).
    pub fn document(&self, figures: &[Figure]) -> Document {
        let mut doc = Document::default();
        let figure = |doc: &mut Document, file: &str| {
            if let Some(figure) = figures.iter().find(|f| f.file == file) {
                doc.figure(
                    format!("{FIGURES_DIR}/{}", figure.file),
                    figure.caption.clone(),
                );
            }
        };
        doc.heading(1, "pvrkit report");
        doc.paragraph(format!(
            "Results directory `{}`, reported by pvrkit {}. Provenance and notes on what is \
             missing are at the end. Every place where pvrkit fills in what the paper leaves \
             open or differs from it (MetaWorld v3, camera, success rule, statistics unit, the \
             transformer's sizes, …) is listed, with the reason, in `docs/DEVIATIONS.md` of \
             pvrkit's source tree.",
            self.results.dir.display(),
            crate::VERSION
        ));

        self.headline_section(&mut doc);

        doc.heading(2, "Success");
        match &self.success {
            None if !self.table_ii.is_empty() => doc.paragraph(
                "No MLP run was evaluated, so no success per cell, gains or tests; the causal \
                 transformer's success is in its own section (Table II).",
            ),
            None => doc.paragraph(format!(
                "No evaluation episodes ({} is missing or empty), so no success, gains or \
                 tests.",
                load::EVAL_FILE
            )),
            Some(success) => {
                doc.paragraph(format!(
                    "{} Success of a run (one training seed) is the mean success over its \
                     evaluation episodes. Each cell is the IQM over seeds (interquartile mean, \
                     `scipy.stats.trim_mean(x, 0.25)`), with the number of seeds in brackets; \
                     a gain is the IQM with the augmentation minus the IQM with none, of the \
                     same PVR and task.",
                    self.coverage_sentence()
                ));
                let augmentations = &success.augmentations;
                let gains: Vec<Augmentation> = augmentations
                    .iter()
                    .copied()
                    .filter(|a| *a != Augmentation::None)
                    .collect();
                let mut header: Vec<String> = vec!["PVR".into(), "task".into()];
                header.extend(augmentations.iter().map(|a| name(*a)));
                header.extend(gains.iter().map(|a| format!("{} − none", name(*a))));
                let mut rows = Vec::new();
                for pvr in &success.pvrs {
                    for task in &success.tasks {
                        let mut row = vec![pvr.clone(), task.clone()];
                        for &a in augmentations {
                            row.push(or_dash(
                                success
                                    .cell(pvr, task, a)
                                    .map(|c| format!("{} ({})", rate(c.iqm), c.seeds.len())),
                            ));
                        }
                        let none = success.cell(pvr, task, Augmentation::None);
                        for &a in &gains {
                            let gain = none
                                .zip(success.cell(pvr, task, a))
                                .map(|(n, c)| signed(c.iqm - n.iqm));
                            row.push(or_dash(gain));
                        }
                        rows.push(row);
                    }
                }
                let header: Vec<&str> = header.iter().map(String::as_str).collect();
                doc.table(&header, rows);

                doc.heading(3, "Gains per task and per PVR (Fig. 3)");
                doc.paragraph(format!(
                    "Per task: the mean over the {} of the cells' IQM success; per {}: the \
                     mean over tasks. A gain is the mean, over the cells that have both, of IQM \
                     with the augmentation minus IQM with none. Rows sorted by TE success, best \
                     first.",
                    self.coverage.describe(),
                    self.coverage.noun().trim_end_matches('s')
                ));
                summary_table(&mut doc, "task", &self.by_task, augmentations, &gains);
                summary_table(&mut doc, "PVR", &self.by_pvr, augmentations, &gains);
                figure(&mut doc, super::figures::SUCCESS_FIGURE);

                if self.results.suite == crate::suite::Suite::Fetch {
                    doc.heading(3, "The Fetch tasks (Fig. 7)");
                    doc.paragraph(format!(
                        "The archive is of the Fetch suite (gymnasium-robotics; the paper's \
                         Fig. 7: TE more than doubles success on Push and Pick and Place): per \
                         task, the mean over the {} of the IQM success without augmentation \
                         and with TE, as in the table above.",
                        self.coverage.describe()
                    ));
                    figure(&mut doc, super::figures::FETCH_FIGURE);
                }

                self.tests(&mut doc);
            }
        }

        self.transformer_section(&mut doc);
        self.video_section(&mut doc);
        self.pvr_table(&mut doc);
        self.measures_section(&mut doc, &figure);
        self.augmented_entanglement(&mut doc);
        self.pca_section(&mut doc, &figure);
        self.provenance(&mut doc);

        doc.heading(2, "Notes");
        if self.notes.is_empty() {
            doc.paragraph("Nothing is missing.");
        } else {
            doc.list(self.notes.clone());
        }
        doc
    }

    /// Table I: what each PVR of the results is, and which checkpoint its cache came from.
    fn pvr_table(&self, doc: &mut Document) {
        if self.results.caches.is_empty() {
            return;
        }
        doc.heading(2, "The PVRs (Table I)");
        doc.paragraph(
            "Each PVR whose cache is in the results: its method, Table I's training objective, \
             the data of the checkpoint pvrkit loads (and Table I's where it differs), the \
             architecture, where the checkpoint is published, and the SHA-256 of the file the \
             cache was encoded with (from its cache key).",
        );
        let rows = self
            .results
            .caches
            .iter()
            .map(|(pvr, cache)| {
                let entry = crate::encoders::registry::entry(&cache.manifest.key.pvr);
                let text = |f: fn(&crate::encoders::registry::Entry) -> String| {
                    entry.as_ref().map_or("–".to_string(), f)
                };
                vec![
                    pvr.clone(),
                    text(|e| e.method.to_string()),
                    text(|e| e.objective.to_string()),
                    text(|e| e.data.to_string()),
                    text(|e| e.arch.family().describe()),
                    text(|e| match &e.weights {
                        crate::encoders::registry::Weights::None => "none".into(),
                        crate::encoders::registry::Weights::Seeded { seed } => {
                            format!("built in (seed {seed})")
                        }
                        crate::encoders::registry::Weights::File { published } => {
                            published.to_string()
                        }
                    }),
                    or_dash(
                        cache
                            .manifest
                            .key
                            .weights_sha256
                            .as_ref()
                            .map(|sha| format!("`{sha}`")),
                    ),
                ]
            })
            .collect();
        doc.table(
            &[
                "PVR",
                "method",
                "objective",
                "data",
                "architecture",
                "checkpoint",
                "SHA-256",
            ],
            rows,
        );
    }

    /// Table III: the video PVRs' frame buffers, inference time and success.
    fn video_section(&self, doc: &mut Document) {
        if self.video.is_empty() {
            return;
        }
        doc.heading(2, "Video PVRs (Table III)");
        doc.paragraph(
            "Each video PVR sees a buffer of its N_f newest frames, padded at the episode start \
             by repeating the first. T_p is the inference time per step (preprocessing and \
             forward pass, batched as `encode` ran it) measured by the encode run that made the \
             cache, on the machine named; the paper measured Hugging Face transformers on an \
             RTX 4090 GPU with batches of 25. Success is the mean over tasks of the per-task \
             IQM over seeds.",
        );
        let header = [
            "PVR",
            "N_f",
            "T_p",
            "measured on",
            "VPVR",
            "VPVR + TE",
            "the paper: T_p",
            "VPVR",
            "VPVR + TE",
        ];
        let rows: Vec<Vec<String>> = self
            .video
            .iter()
            .map(|row| {
                let paper = PAPER_TABLE_III.iter().find(|p| p.0 == row.pvr);
                let success = |a| or_dash(row.success.get(&a).map(|s| rate(*s)));
                vec![
                    row.pvr.clone(),
                    row.frames.to_string(),
                    or_dash(
                        row.timing
                            .as_ref()
                            .map(|t| format!("{:.3} s", t.seconds_per_step())),
                    ),
                    or_dash(row.timing.as_ref().map(|t| {
                        let matmul = match t.matmul.as_str() {
                            "" => String::new(),
                            m => format!(", {m}"),
                        };
                        format!(
                            "{} ({} threads{matmul}), {}, {} window(s) a pass",
                            t.device, t.threads, t.host, t.batch_windows
                        )
                    })),
                    success(Augmentation::None),
                    success(Augmentation::Te),
                    or_dash(paper.map(|p| format!("≈ {:.3} s", p.2))),
                    or_dash(paper.and_then(|p| p.3).map(|(v, _)| format!("{v:.1} %"))),
                    or_dash(paper.and_then(|p| p.3).map(|(_, v)| format!("{v:.1} %"))),
                ]
            })
            .collect();
        doc.table(&header, rows);
        if self.video.iter().any(|row| row.timing.is_none()) {
            doc.paragraph(
                "T_p is missing where this study's encode found the cache already made \
                 (e.g. by another study sharing it): `timing/encode/<pvr>.json` is written \
                 only by a run that encodes.",
            );
        }
    }

    /// Table II: the multi-task causal transformer with and without TE.
    fn transformer_section(&self, doc: &mut Document) {
        if self.table_ii.is_empty() {
            return;
        }
        doc.heading(2, "Causal transformer (Table II)");
        doc.paragraph(
            "One causal-transformer policy per (PVR, augmentation, seed), trained on the union \
             of its tasks' demonstrations and rolled out on each task. A cell is the mean \
             success over seeds ± its standard deviation, with the number of seeds in \
             brackets; the average is, per seed, the mean over tasks, then over seeds. The \
             paper (R3M, four tasks): CT 68.0 %, CT + TE 86.3 % on average; its per-task \
             cells are shown where this study's tasks are the paper's four.",
        );
        let title = |policy: &str| {
            PolicyKind::named(policy).map_or(policy.to_string(), |kind| kind.title().to_string())
        };
        let policies: std::collections::BTreeSet<&str> = self
            .table_ii
            .iter()
            .map(|row| row.policy.as_str())
            .collect();
        if policies.len() > 1 {
            let titles: Vec<String> = policies.iter().map(|p| title(p)).collect();
            doc.paragraph(format!(
                "The table holds the runs of {} policy types, each trained and evaluated as \
                 the CT's are (`pvrkit train --help` describes them): {}.",
                policies.len(),
                titles.join(", ")
            ));
        }
        let tasks: std::collections::BTreeSet<&String> = self
            .table_ii
            .iter()
            .flat_map(|row| row.per_task.keys())
            .collect();
        let mut header: Vec<String> = vec!["PVR".into(), "policy".into()];
        header.extend(tasks.iter().map(|t| t.to_string()));
        header.push("average".into());
        let spread = |s: &super::analysis::Spread| {
            format!(
                "{:.1} ± {:.1} % ({})",
                100.0 * s.mean,
                100.0 * s.std,
                s.seeds
            )
        };
        let mut rows: Vec<Vec<String>> = self
            .table_ii
            .iter()
            .map(|row| {
                let mut policy = match row.augmentation {
                    Augmentation::None => title(&row.policy),
                    other => format!("{} + {}", title(&row.policy), name(other)),
                };
                if let Some(mode) = &row.chunk_execution {
                    policy.push_str(&format!(" ({mode})"));
                }
                let mut cells = vec![row.pvr.clone(), policy];
                cells.extend(
                    tasks
                        .iter()
                        .map(|task| or_dash(row.per_task.get(*task).map(spread))),
                );
                cells.push(spread(&row.average));
                cells
            })
            .collect();
        // The paper's Table II, on the tasks it names.
        let four: Vec<&str> = PAPER_TABLE_II.iter().map(|(task, _, _)| *task).collect();
        let same_tasks =
            tasks.len() == four.len() && tasks.iter().all(|t| four.contains(&t.as_str()));
        for (label, column, average) in [("CT", 0, 68.0), ("CT + TE", 1, 86.3)] {
            let mut cells = vec!["the paper (R3M)".to_string(), label.to_string()];
            cells.extend(tasks.iter().map(|task| {
                or_dash(
                    PAPER_TABLE_II
                        .iter()
                        .find(|(t, _, _)| same_tasks && t == task)
                        .map(|row| format!("{:.0} %", [row.1, row.2][column])),
                )
            }));
            cells.push(format!("{average:.1} %"));
            rows.push(cells);
        }
        let header: Vec<&str> = header.iter().map(String::as_str).collect();
        doc.table(&header, rows);
    }

    /// Which PVRs the main analyses cover, and where the video PVRs are.
    fn coverage_sentence(&self) -> String {
        let coverage = &self.coverage;
        let mut text = format!(
            "The main analyses (this section, the tests, the correlations and §V-B) are over \
             the {}",
            coverage.listed()
        );
        text.push('.');
        if !coverage.video.is_empty() {
            text.push_str(&format!(
                " The video PVRs ({}) are Table III's experiment and enter none of them.",
                coverage.video.join(", ")
            ));
        }
        text
    }

    /// The paper's headline numbers beside this study's (§V-B).
    fn headline_section(&self, doc: &mut Document) {
        let Some(headline) = &self.headline else {
            return;
        };
        doc.heading(2, "Against the paper");
        let over = Coverage::of(&headline.pvrs).listed();
        doc.paragraph(format!(
            "The paper's headline numbers (§V-B) beside this study's, over its {over}{}. Average success is the mean over (PVR, task) cells of the IQM success \
             over seeds; the paper's is over its 14 PVRs and 10 tasks. The tests pair one \
             trained policy's success rate with each augmentation, per (PVR, task, seed).",
            if headline.table_i {
                ""
            } else {
                ": the study has no Table I PVR, so these are not the paper's quantities"
            }
        ));
        let rows = ORDER_HEADLINE
            .iter()
            .map(|&a| {
                let paper = PAPER_AVERAGE.iter().find(|p| p.0 == a).map(|p| p.1);
                let ours = headline.average.get(&a);
                vec![
                    name(a),
                    or_dash(ours.map(|(v, _)| format!("{:.2} %", 100.0 * v))),
                    or_dash(ours.map(|(_, n)| n.to_string())),
                    or_dash(paper.map(|v| format!("{v:.2} %"))),
                ]
            })
            .collect();
        doc.table(
            &["augmentation", "average success", "cells", "the paper"],
            rows,
        );
        let p_of = |c: &super::Comparison| {
            (
                c.result
                    .wilcoxon
                    .as_ref()
                    .map_or("n/a".into(), |w| p_value(w.pvalue)),
                c.result
                    .ttest
                    .as_ref()
                    .map_or("n/a".into(), |t| p_value(t.pvalue)),
            )
        };
        let rows = PAPER_TESTS
            .iter()
            .map(|&(a, b, paper_w, paper_t)| {
                let found = headline.tests.iter().find(|c| (c.a, c.b) == (a, b));
                let (w, t) = found.map(p_of).unzip();
                vec![
                    format!("{} vs {}", name(a), name(b)),
                    or_dash(found.map(|c| c.result.n.to_string())),
                    or_dash(found.map(|c| signed(c.result.mean_difference))),
                    or_dash(w),
                    or_dash(t),
                    paper_w.to_string(),
                    paper_t.to_string(),
                ]
            })
            .collect();
        doc.table(
            &[
                "a vs b",
                "n",
                "mean a − b",
                "p (Wilcoxon)",
                "p (t-test)",
                "the paper: p (Wilcoxon)",
                "p (t-test)",
            ],
            rows,
        );
        if headline.per_task.is_empty() {
            return;
        }
        doc.paragraph(format!(
            "TE against none per task, over its (PVR, seed) pairs: a gain is called \
             significant where TE's mean is higher and both tests give p < {SIGNIFICANCE}. The \
             paper: \"apart from the 'Pick and Place' and 'Shelf Place' tasks, TE \
             significantly enhances the average task performance\" (pvrkit's pick-place-wall \
             is its Pick and Place)."
        ));
        let rows = headline
            .per_task
            .iter()
            .map(|(task, c)| {
                let (w, t) = p_of(c);
                let significant = c.result.mean_difference > 0.0
                    && [
                        c.result.wilcoxon.as_ref().map(|w| w.pvalue).ok(),
                        c.result.ttest.as_ref().map(|t| t.pvalue).ok(),
                    ]
                    .iter()
                    .all(|p| p.is_some_and(|p| p < SIGNIFICANCE));
                let paper = PAPER_TASK_GAINS.iter().find(|(t, _)| t == task);
                vec![
                    task.clone(),
                    c.result.n.to_string(),
                    rate(c.result.mean_b),
                    rate(c.result.mean_a),
                    signed(c.result.mean_difference),
                    w,
                    t,
                    if significant { "yes" } else { "no" }.into(),
                    or_dash(paper.map(|(_, yes)| {
                        if *yes {
                            "significant"
                        } else {
                            "not significant"
                        }
                        .to_string()
                    })),
                ]
            })
            .collect();
        doc.table(
            &[
                "task",
                "n",
                "mean none",
                "mean TE",
                "TE − none",
                "p (Wilcoxon)",
                "p (t-test)",
                "significant gain",
                "the paper",
            ],
            rows,
        );
    }

    fn tests(&self, doc: &mut Document) {
        doc.heading(3, "Paired tests");
        let config = bootstrap();
        doc.paragraph(format!(
            "Each comparison is tested at two units. Per (PVR, task, seed), the default: a pair is \
             one trained policy's success rate with augmentation a and with augmentation b, seeds \
             paired by number. Per (PVR, task) IQM: a pair is one cell's IQM over seeds. n is the \
             number of pairs evaluated with both. Differences are a − b; Wilcoxon signed-rank \
             test and paired t-test, two-sided. The IQM difference's interval is a {:.0}% \
             percentile bootstrap over pairs ({} resamples, seed {}).",
            config.confidence * 100.0,
            config.resamples,
            config.seed
        ));
        if self.comparisons.is_empty() {
            doc.paragraph("No comparison has pairs (see the notes).");
            return;
        }
        let rows = self
            .comparisons
            .iter()
            .map(|c| {
                let r = &c.result;
                let (w, p_w) = match &r.wilcoxon {
                    Ok(w) => (format!("{}", w.statistic), p_value(w.pvalue)),
                    Err(_) => ("n/a".into(), "n/a".into()),
                };
                let (t, df, p_t) = match &r.ttest {
                    Ok(t) => (
                        format!("{:.3}", t.statistic),
                        format!("{}", t.df),
                        p_value(t.pvalue),
                    ),
                    Err(_) => ("n/a".into(), "n/a".into(), "n/a".into()),
                };
                vec![
                    format!("{} vs {}", name(c.a), name(c.b)),
                    c.unit.label().to_string(),
                    r.n.to_string(),
                    rate(r.mean_a),
                    rate(r.mean_b),
                    signed(r.mean_difference),
                    interval(r.iqm_difference, &r.intervals.iqm_difference),
                    w,
                    p_w,
                    t,
                    df,
                    p_t,
                ]
            })
            .collect();
        doc.table(
            &[
                "a vs b",
                "unit",
                "n",
                "mean a",
                "mean b",
                "mean a − b",
                "IQM a − IQM b [95% CI]",
                "Wilcoxon W",
                "p (Wilcoxon)",
                "t",
                "df",
                "p (t-test)",
            ],
            rows,
        );
    }

    fn measures_section(&self, doc: &mut Document, figure: &dyn Fn(&mut Document, &str)) {
        doc.heading(
            2,
            "Temporal entanglement, task progression and success (Figs. 4, 6)",
        );
        doc.paragraph(
            "Average success of a PVR is the mean over tasks of its IQM success with \
             augmentation none (the number of tasks in brackets). Short- and long-range \
             entanglement are from `metrics/<pvr>.json`, the task-progression loss is the \
             probe's test MSE (mean over its seeds) from `probe/<pvr>.json`, on the episodes \
             whose expert succeeded (a failed demo's progress label reaches 1 without the task \
             being done; `pvrkit probe --include-failed` keeps them). Each correlation \
             is over PVRs, Pearson's r beside Spearman's rank ρ, both p-values as scipy.stats \
             computes them (Spearman's from the t approximation: 0 for a perfect rank order, \
             and unreliable below about 10 PVRs). Each is fitted over all PVRs and within each \
             of the paper's subgroups (ViT-based, ResNet-based, and the temporal ResNets R3M, \
             VIP and VFS; the weight-free baselines belong to none). Fig. 6 left is the \
             progression loss against the product of short- and long-range entanglement.",
        );
        let rows = self
            .measures
            .iter()
            .map(|m| {
                vec![
                    m.pvr.clone(),
                    or_dash(m.subgroup.map(|g| g.label().to_string())),
                    or_dash(m.average_success.map(|(s, n)| format!("{} ({n})", rate(s)))),
                    or_dash(m.short_range.map(rate)),
                    or_dash(m.long_range.map(rate)),
                    or_dash(m.short_range.zip(m.long_range).map(|(s, l)| rate(s * l))),
                    or_dash(m.progression_loss.map(|l| format!("{l:.6}"))),
                ]
            })
            .collect();
        doc.table(
            &[
                "PVR",
                "subgroup",
                "average success",
                "short-range",
                "long-range",
                "short × long",
                "progression loss",
            ],
            rows,
        );
        let fit_row = |what: String, over: &str, fit: &super::analysis::Fit| {
            let statistic = |result: &std::result::Result<CorrelationResult, String>| match result {
                Ok(result) => (format!("{:.4}", result.statistic), p_value(result.pvalue)),
                Err(_) => ("n/a".into(), "n/a".into()),
            };
            let (r, p) = statistic(&fit.pearson);
            let (rho, p_rho) = statistic(&fit.spearman);
            vec![
                what,
                over.to_string(),
                fit.n.to_string(),
                r,
                p,
                rho,
                p_rho,
                or_dash(
                    fit.line
                        .map(|(intercept, slope)| format!("{intercept:.4} {slope:+.4} · x")),
                ),
            ]
        };
        let rows = self
            .correlations
            .iter()
            .flat_map(|c| {
                std::iter::once(fit_row(c.label(), "all PVRs", &c.all)).chain(
                    c.subgroups
                        .iter()
                        .map(|(group, fit)| fit_row(String::new(), group.label(), fit)),
                )
            })
            .collect();
        doc.table(
            &[
                "correlation (x vs y)",
                "over",
                "n PVRs",
                "Pearson r",
                "p (Pearson)",
                "Spearman ρ",
                "p (Spearman)",
                "least-squares line y =",
            ],
            rows,
        );
        figure(doc, super::figures::ENTANGLEMENT_FIGURE);
        figure(doc, super::figures::PROGRESSION_FIGURE);
    }

    /// §V-B: entanglement of the policy's inputs with each augmentation.
    fn augmented_entanglement(&self, doc: &mut Document) {
        let augmented = &self.results.augmented_metrics;
        if augmented.is_empty() {
            return;
        }
        doc.heading(3, "Entanglement with the augmentations (§V-B)");
        doc.paragraph(
            "Short- and long-range entanglement of what the policy is given (without its 4 \
             proprio values): a PVR's features (PVR), the features with FLARE's two latest \
             differences appended (PVR+FLARE: [z_t, z_t − z_{t−1}, z_{t−1} − z_{t−2}]), the \
             features with the 64-d timestep encoding appended (PVR+TE), and the encoding \
             alone (TE alone, the same for every PVR). Rows of the first table are means over \
             the single-frame PVRs that have each (never a video PVR), beside the paper's \
             averages (§V-B); cosines with a zero vector (FLARE's differences at step 0) are \
             left out and counted. The paper's PVR+TE pair (0.9334, 0.1520) stands beside TE \
             alone, which reproduces it: appended to a PVR's features, the 64-d encoding \
             (squared norm 32) barely moves the cosines of features whose squared norms are \
             in the hundreds, so features ⊕ TE keeps about the PVR's own long-range \
             similarity, and its row has no paper numbers beside it.",
        );
        // (label, definition) of each kind of input, in the paper's order.
        let kind = |m: &load::MetricsFile| -> (String, &'static str) {
            match (m.augment, m.only_augmentation) {
                (Augmentation::None, _) => ("PVR".into(), "features"),
                (a, false) => (
                    format!("PVR+{}", name(a)),
                    if a == Augmentation::Flare {
                        "features ⊕ FLARE differences"
                    } else {
                        "features ⊕ timestep encoding"
                    },
                ),
                (a, true) => (format!("{} alone", name(a)), "the augmentation vector only"),
            }
        };
        // The paper's pairs, beside the input that reproduces each: its PVR+TE
        // numbers are those of the encoding alone (docs/DEVIATIONS.md).
        let paper = |label: &str| match label {
            "PVR" => ("PVR", "0.9686", "0.9426"),
            "PVR+FLARE" => ("PVR+FLARE", "0.8904", "0.9377"),
            "TE alone" | "TE (paper eq.) alone" => ("PVR+TE", "0.9334", "0.1520"),
            _ => ("–", "–", "–"),
        };
        let single_frame =
            |m: &&load::MetricsFile| m.only_augmentation || Role::of(&m.pvr) != Role::Video;
        let mut groups: Vec<(String, &'static str, Vec<&load::MetricsFile>)> = Vec::new();
        let plain = self.results.metrics.values().map(|(_, m)| m);
        for m in plain
            .chain(augmented.iter().map(|(_, m)| m))
            .filter(single_frame)
        {
            let (label, definition) = kind(m);
            match groups.iter_mut().find(|g| g.0 == label) {
                Some(group) => group.2.push(m),
                None => groups.push((label, definition, vec![m])),
            }
        }
        let mean = |values: &[&load::MetricsFile], f: fn(&load::MetricsFile) -> f64| {
            values.iter().map(|m| f(m)).sum::<f64>() / values.len() as f64
        };
        let rows = groups
            .iter()
            .map(|(label, definition, values)| {
                let (paper_row, paper_short, paper_long) = paper(label);
                vec![
                    label.clone(),
                    definition.to_string(),
                    values.len().to_string(),
                    rate(mean(values, |m| m.short_range)),
                    rate(mean(values, |m| m.long_range)),
                    paper_row.into(),
                    paper_short.into(),
                    paper_long.into(),
                ]
            })
            .collect();
        doc.table(
            &[
                "input",
                "definition",
                "PVRs",
                "short-range",
                "long-range",
                "the paper's row",
                "paper short-range",
                "paper long-range",
            ],
            rows,
        );
        let rows = augmented
            .iter()
            .filter(|(_, m)| single_frame(&m))
            .map(|(path, m)| {
                vec![
                    kind(m).0,
                    if m.only_augmentation {
                        "–".into()
                    } else {
                        m.pvr.clone()
                    },
                    rate(m.short_range),
                    rate(m.long_range),
                    format!("`{}`", self.results.show(path)),
                ]
            })
            .collect();
        doc.table(&["input", "PVR", "short-range", "long-range", "file"], rows);
    }

    fn pca_section(&self, doc: &mut Document, figure: &dyn Fn(&mut Document, &str)) {
        doc.heading(2, "Feature trajectories (Fig. 1)");
        let which = match &self.pca_episode {
            Some(episode) => format!("episode `{episode}`"),
            None => format!(
                "the first test-split episode of {} (the paper's Fig. 1; else of the first \
                 task, sorted)",
                super::analysis::PCA_TASK
            ),
        };
        doc.paragraph(format!(
            "The features of {which} in each PVR's cache, on their first two principal \
             components (`pvrkit::pca`), coloured by the cache's progress label n / (L − 1). \
             Beside each PVR, as in the paper, the success of its policies on the episode's \
             task: the IQM over seeds without augmentation (seeds in brackets)."
        ));
        if self.pca.is_empty() {
            doc.paragraph("No cache holds the episode (see the notes).");
            return;
        }
        let rows = self
            .pca
            .iter()
            .map(|p| {
                vec![
                    p.pvr.clone(),
                    or_dash(
                        p.policy_success
                            .map(|(iqm, seeds)| format!("{} ({seeds})", rate(iqm))),
                    ),
                    p.episode.clone(),
                    p.coords.len().to_string(),
                    match p.first_success {
                        Some(step) => format!("success at step {step}"),
                        None => "failed".into(),
                    },
                    format!("{:.4}", p.explained[0]),
                    format!("{:.4}", p.explained[1]),
                ]
            })
            .collect();
        doc.table(
            &[
                "PVR",
                "policy success (none)",
                "episode",
                "frames",
                "expert",
                "PC1 variance share",
                "PC2 variance share",
            ],
            rows,
        );
        figure(doc, super::figures::PCA_FIGURE);
    }

    fn provenance(&self, doc: &mut Document) {
        let results = &self.results;
        doc.heading(2, "Provenance");
        let eval = match &results.eval {
            Some(eval) => {
                let runs: std::collections::BTreeSet<&str> =
                    eval.iter().map(|e| e.run.as_str()).collect();
                format!(
                    "evaluation: `{}`, {} episodes of {} runs",
                    load::EVAL_FILE,
                    eval.len(),
                    runs.len()
                )
            }
            None => format!("evaluation: none (no `{}`)", load::EVAL_FILE),
        };
        doc.list(vec![
            format!("pvrkit version: {}", crate::VERSION),
            format!("results directory: `{}`", results.dir.display()),
            match &results.archive {
                Some(archive) => match &results.archive_id {
                    Some(id) => format!("archive: `{}` (identity {id})", results.show(archive)),
                    None => format!("archive: `{}`", results.show(archive)),
                },
                None => "archive: none in the results directory".into(),
            },
            format!(
                "training runs: `runs/`, {} finished (with run.json)",
                results.runs.len()
            ),
            eval,
        ]);
        let mut runs_per_pvr: BTreeMap<&str, usize> = BTreeMap::new();
        for run in &results.runs {
            *runs_per_pvr.entry(run.info.pvr.as_str()).or_default() += 1;
        }
        let rows = results
            .pvrs()
            .iter()
            .map(|pvr| {
                let cache = results.caches.get(pvr);
                vec![
                    pvr.clone(),
                    or_dash(cache.map(|c| c.manifest.key_hash.clone())),
                    or_dash(cache.map(|c| format!("`{}`", results.show(&c.dir)))),
                    or_dash(cache.map(|c| c.manifest.feature_dim.to_string())),
                    or_dash(cache.map(|c| match &c.manifest.source_archive_id {
                        Some(id) => format!("{} ({id})", c.manifest.source_archive.display()),
                        None => c.manifest.source_archive.display().to_string(),
                    })),
                    or_dash(cache.map(|c| c.manifest.pvrkit_version.clone())),
                    or_dash(results.metrics.get(pvr).map(|(_, m)| m.key_hash.clone())),
                    or_dash(results.probe.get(pvr).map(|(_, p)| p.key_hash.clone())),
                    runs_per_pvr
                        .get(pvr.as_str())
                        .copied()
                        .unwrap_or(0)
                        .to_string(),
                ]
            })
            .collect();
        doc.table(
            &[
                "PVR",
                "cache key",
                "cache",
                "dim",
                "source archive",
                "encoded by",
                "metrics key",
                "probe key",
                "runs",
            ],
            rows,
        );
    }
}

fn summary_table(
    doc: &mut Document,
    what: &str,
    rows: &[SummaryRow],
    augmentations: &[Augmentation],
    gains: &[Augmentation],
) {
    let mut header: Vec<String> = vec![what.into()];
    header.extend(augmentations.iter().map(|a| name(*a)));
    header.extend(gains.iter().map(|a| format!("{} gain", name(*a))));
    let rows = rows
        .iter()
        .map(|row| {
            let mut cells = vec![row.name.clone()];
            cells.extend(
                augmentations
                    .iter()
                    .map(|a| or_dash(row.success.get(a).map(|v| rate(*v)))),
            );
            cells.extend(
                gains
                    .iter()
                    .map(|a| or_dash(row.gain.get(a).map(|v| signed(*v)))),
            );
            cells
        })
        .collect();
    let header: Vec<&str> = header.iter().map(String::as_str).collect();
    doc.table(&header, rows);
}
