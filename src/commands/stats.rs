//! `pvrkit stats`: paired tests of two conditions from a results file, so a
//! claim like "TE beats FLARE" can be checked from the evaluation results.
//!
//! The numbers come from `pvrkit::stats` (SciPy-matched); this file reads the
//! arguments, prints the Markdown table and writes the JSON.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use serde_json::{json, Value};

use pvrkit::stats::summary::{
    stratified_summary, wilson_summary, StratifiedSummary, WilsonSummary,
};
use pvrkit::stats::table::{
    read_pairs, read_results, Episodes, Layout, PairGroup, PairSpec, ResultSpec,
};
use pvrkit::stats::{compare_paired, BootstrapConfig, Interval, PairedComparison};

const EXAMPLES: &str = "\
Layouts:
  long  one row per result; --condition names the column that holds the
        condition, --value the number, --key the columns that make a pair:

          pvr,augment,task,seed,success
          r3m,te,assembly,0,0.84
          r3m,flare,assembly,0,0.72
          ...

        pvrkit stats --input results.csv --condition augment --value success \\
            --pair te,flare --key pvr,task,seed --by task

  wide  one row per pair, one column per condition:

          task,seed,te,flare
          assembly,0,0.84,0.72
          ...

        pvrkit stats --input results.parquet --pair te,flare --by task

Differences are A - B for --pair A,B. The first table row pools every pair;
with --by there is one more row per group. Rows are counted from 1 after the
header in error messages.

Columns: n pairs; means; IQM (25% trimmed mean, as rliable) of each condition
and IQM(A) - IQM(B), each with a percentile bootstrap interval (pairs
resampled, within each --by group for the pooled row); the Wilcoxon
signed-rank test (W = min(R+, R-), two-sided p; exact for small samples) and
the paired t-test (t, two-sided p). A test that is undefined for a row (say,
every difference zero) shows n/a, with the reason listed below the table.

Per-condition summaries (long layout; --pair optional):

        pvrkit stats --input results.csv --condition augment --value success \\
            --wilson --episodes 50 --by task --stratify-by task

  --wilson       per condition and --by group: successes pooled over every
                 row's episodes, the Wilson score interval of the rate, and
                 the episodes one policy needs for a Wilson interval of
                 +/- --half-width (default 0.05, 5 points) at that rate.
  --stratify-by  per condition (and --by group other than this column): the
                 IQM of all its results with rliable's stratified bootstrap
                 interval, each value of the column (e.g. task) resampled
                 within itself.

Summaries use every row of the file, all conditions.";

#[derive(Args)]
#[command(after_long_help = EXAMPLES)]
pub struct StatsArgs {
    /// Results file: .csv (with a header row) or .parquet.
    #[arg(long)]
    pub input: PathBuf,
    /// The two conditions to compare, as A,B (differences are A - B): values
    /// of --condition in the long layout, column names in the wide layout.
    /// Optional with --wilson or --stratify-by.
    #[arg(
        long,
        value_delimiter = ',',
        required_unless_present_any = ["wilson", "stratify_by"]
    )]
    pub pair: Vec<String>,
    /// Long layout: the column that holds each row's condition. Without it
    /// the file is read in the wide layout.
    #[arg(long, requires = "value")]
    pub condition: Option<String>,
    /// Long layout: the column with the number to compare (e.g. success).
    #[arg(long, requires = "condition")]
    pub value: Option<String>,
    /// Long layout: comma-separated columns that identify a pair, e.g.
    /// pvr,task,seed (the --by columns are added to them).
    #[arg(long, value_delimiter = ',', requires = "condition")]
    pub key: Vec<String>,
    /// Comma-separated columns to compare within as well, e.g. task.
    #[arg(long, value_delimiter = ',')]
    pub by: Vec<String>,
    /// Bootstrap resamples for the IQM intervals.
    #[arg(long, default_value_t = 10_000)]
    pub bootstrap: usize,
    /// Coverage of the bootstrap intervals.
    #[arg(long, default_value_t = 0.95)]
    pub confidence: f64,
    /// Seed of the bootstrap's random generator (same seed, same intervals).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Long layout: per condition (and --by group), the Wilson interval of
    /// success over all its episodes (--value is each row's success rate
    /// over --episodes or --episodes-column episodes), and the episodes one
    /// policy needs for a ±--half-width interval at that rate.
    #[arg(long, requires = "condition")]
    pub wilson: bool,
    /// With --wilson: every row's success rate is over this many episodes.
    #[arg(long, conflicts_with = "episodes_column")]
    pub episodes: Option<u64>,
    /// With --wilson: the column with each row's number of episodes.
    #[arg(long)]
    pub episodes_column: Option<String>,
    /// With --wilson: the half-width to plan episodes for (0.05 = ±5 points).
    #[arg(long, default_value_t = 0.05)]
    pub half_width: f64,
    /// Long layout: per condition (and --by group other than this column),
    /// the IQM of --value with rliable's stratified bootstrap interval, each
    /// value of this column (e.g. task) resampled within itself.
    #[arg(long, requires = "condition")]
    pub stratify_by: Option<String>,
    /// Also write every number as JSON to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// One table row: a group (or all pairs) and what was computed on it.
struct Row {
    /// `None` for the pooled row.
    label: Option<Vec<String>>,
    comparison: PairedComparison,
}

pub fn run(args: StatsArgs) -> anyhow::Result<ExitCode> {
    // Without --pair (summaries only) the pair is never read.
    let [a, b] = match args.pair.is_empty() {
        true => [String::new(), String::new()],
        false => <[String; 2]>::try_from(args.pair.clone()).map_err(|pair| {
            anyhow::anyhow!("--pair takes two conditions, A,B; got {}", pair.len())
        })?,
    };
    let layout = match (&args.condition, &args.value) {
        (Some(condition), Some(value)) => Layout::Long {
            condition: condition.clone(),
            value: value.clone(),
        },
        _ => Layout::Wide,
    };
    let spec = PairSpec {
        a: a.clone(),
        b: b.clone(),
        layout,
        key: args.key.clone(),
        by: args.by.clone(),
    };
    let bootstrap = BootstrapConfig {
        resamples: args.bootstrap,
        confidence: args.confidence,
        seed: args.seed,
    };

    let summaries = summarize(&args, &bootstrap)?;
    let mut report = match args.pair.is_empty() {
        true => summaries_only_report(&args, &bootstrap),
        false => {
            let table = read_pairs(&args.input, &spec)?;
            let rows = compare_groups(&table.groups, !spec.by.is_empty(), &bootstrap)?;
            print!("{}", markdown(&args, &a, &b, &rows, &bootstrap));
            json_report(&args, &a, &b, &rows, &bootstrap, table.rows)
        }
    };
    if let Some(summaries) = &summaries {
        if !args.pair.is_empty() {
            println!();
        }
        print!("{}", summaries.markdown(&args, &bootstrap));
        report["summaries"] = summaries.json(&args);
    }
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&report)? + "\n";
        std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(ExitCode::SUCCESS)
}

/// Per-condition summaries (--wilson, --stratify-by), `None` if neither asked.
struct Summaries {
    /// The group columns: --condition, then --by.
    wilson_columns: Vec<String>,
    wilson: Vec<WilsonSummary>,
    /// The group columns: --condition, then --by less --stratify-by.
    stratified_columns: Vec<String>,
    stratified: Vec<StratifiedSummary>,
}

fn summarize(args: &StatsArgs, bootstrap: &BootstrapConfig) -> anyhow::Result<Option<Summaries>> {
    if !args.wilson && args.stratify_by.is_none() {
        if args.episodes.is_some() || args.episodes_column.is_some() {
            anyhow::bail!("--episodes and --episodes-column go with --wilson");
        }
        return Ok(None);
    }
    // clap makes both flags require --condition, which requires --value.
    let (Some(condition), Some(value)) = (&args.condition, &args.value) else {
        anyhow::bail!("--wilson and --stratify-by need --condition and --value (long layout)");
    };
    let mut summaries = Summaries {
        wilson_columns: Vec::new(),
        wilson: Vec::new(),
        stratified_columns: Vec::new(),
        stratified: Vec::new(),
    };
    if args.wilson {
        let episodes = match (args.episodes, &args.episodes_column) {
            (Some(n), None) => Episodes::Each(n),
            (None, Some(column)) => Episodes::Column(column.clone()),
            _ => anyhow::bail!(
                "--wilson needs the episodes behind each success rate: --episodes N or \
                 --episodes-column COLUMN"
            ),
        };
        let mut group = vec![condition.clone()];
        group.extend(args.by.iter().filter(|c| *c != condition).cloned());
        let spec = ResultSpec {
            value: value.clone(),
            group: group.clone(),
            stratum: None,
            episodes: Some(episodes),
        };
        let table = read_results(&args.input, &spec)?;
        summaries.wilson = table
            .groups
            .iter()
            .map(|g| wilson_summary(g, args.confidence, args.half_width))
            .collect::<pvrkit::Result<_>>()?;
        summaries.wilson_columns = group;
    }
    if let Some(stratum) = &args.stratify_by {
        let mut group = vec![condition.clone()];
        group.extend(
            args.by
                .iter()
                .filter(|c| *c != condition && *c != stratum)
                .cloned(),
        );
        let spec = ResultSpec {
            value: value.clone(),
            group: group.clone(),
            stratum: Some(stratum.clone()),
            episodes: None,
        };
        let table = read_results(&args.input, &spec)?;
        summaries.stratified = table
            .groups
            .iter()
            .map(|g| stratified_summary(g, bootstrap))
            .collect::<pvrkit::Result<_>>()?;
        summaries.stratified_columns = group;
    }
    Ok(Some(summaries))
}

impl Summaries {
    fn markdown(&self, args: &StatsArgs, bootstrap: &BootstrapConfig) -> String {
        let measure = args.value.as_deref().unwrap_or("value");
        let level = format_percent(args.confidence);
        let mut out = String::new();
        if !self.wilson.is_empty() {
            let points = format_points(args.half_width);
            out += &format!(
                "## {measure} per {}: Wilson intervals over episodes ({})\n\n",
                self.wilson_columns.join(" / "),
                args.input.display()
            );
            out += &format!(
                "| {} | runs | successes / episodes | rate [{level} Wilson CI] | \
                 episodes for ±{points} |\n",
                self.wilson_columns.join(" / ")
            );
            out += "|---|--:|--:|--:|--:|\n";
            for w in &self.wilson {
                out += &format!(
                    "| {} | {} | {} / {} | {:.4} [{:.4}, {:.4}] | {} |\n",
                    w.label.join(" / "),
                    w.runs,
                    w.wilson.successes,
                    w.wilson.episodes,
                    w.wilson.rate,
                    w.wilson.interval.low,
                    w.wilson.interval.high,
                    w.episodes_needed
                );
            }
            out += &format!(
                "\nEpisodes for ±{points}: the fewest episodes whose {level} Wilson interval at \
                 the observed rate is at most {points} either side, for one policy.\n"
            );
        }
        if !self.stratified.is_empty() {
            if !out.is_empty() {
                out += "\n";
            }
            let stratum = args.stratify_by.as_deref().unwrap_or("stratum");
            out += &format!(
                "## {measure} per {}: IQM with a bootstrap stratified by {stratum} ({})\n\n",
                self.stratified_columns.join(" / "),
                args.input.display()
            );
            out += &format!(
                "| {} | runs | {stratum}s | IQM [{level} CI] |\n",
                self.stratified_columns.join(" / ")
            );
            out += "|---|--:|--:|--:|\n";
            for s in &self.stratified {
                out += &format!(
                    "| {} | {} | {} | {} |\n",
                    s.label.join(" / "),
                    s.runs,
                    s.strata.len(),
                    with_interval(s.iqm, &s.interval, false)
                );
            }
            out += &format!(
                "\nBootstrap: rliable's stratified bootstrap, percentile, {} resamples, each \
                 {stratum}'s results resampled within it, seed {}.\n",
                bootstrap.resamples, bootstrap.seed
            );
        }
        out
    }

    fn json(&self, args: &StatsArgs) -> Value {
        let mut out = serde_json::Map::new();
        if args.wilson {
            out.insert(
                "wilson".into(),
                json!({
                    "group_columns": self.wilson_columns,
                    "confidence": args.confidence,
                    "half_width": args.half_width,
                    "groups": self.wilson,
                }),
            );
        }
        if let Some(stratum) = &args.stratify_by {
            out.insert(
                "stratified_iqm".into(),
                json!({
                    "group_columns": self.stratified_columns,
                    "stratify_by": stratum,
                    "method": "rliable StratifiedBootstrap, percentile",
                    "groups": self.stratified,
                }),
            );
        }
        Value::Object(out)
    }
}

/// The JSON head when no pair is compared: the summaries go under it.
fn summaries_only_report(args: &StatsArgs, bootstrap: &BootstrapConfig) -> Value {
    json!({
        "pvrkit_version": pvrkit::VERSION,
        "input": args.input.display().to_string(),
        "condition": args.condition,
        "value": args.value,
        "by": args.by,
        "bootstrap": {
            "method": "percentile",
            "resamples": bootstrap.resamples,
            "confidence": bootstrap.confidence,
            "seed": bootstrap.seed,
            "rng": "ChaCha8Rng::seed_from_u64",
        },
    })
}

/// 0.05 → "5 points" (percentage points of success).
fn format_points(half_width: f64) -> String {
    let points = half_width * 100.0;
    if (points - points.round()).abs() < 1e-9 {
        format!("{points:.0} points")
    } else {
        format!("{points} points")
    }
}

/// The pooled row (bootstrap stratified by group), then one row per group.
fn compare_groups(
    groups: &[PairGroup],
    grouped: bool,
    bootstrap: &BootstrapConfig,
) -> anyhow::Result<Vec<Row>> {
    let mut all_a = Vec::new();
    let mut all_b = Vec::new();
    let mut strata = Vec::new();
    for (i, group) in groups.iter().enumerate() {
        all_a.extend_from_slice(&group.a);
        all_b.extend_from_slice(&group.b);
        strata.extend(std::iter::repeat_n(i, group.a.len()));
    }
    let mut rows = vec![Row {
        label: None,
        comparison: compare_paired(&all_a, &all_b, grouped.then_some(&strata[..]), bootstrap)?,
    }];
    if grouped {
        for group in groups {
            rows.push(Row {
                label: Some(group.label.clone()),
                comparison: compare_paired(&group.a, &group.b, None, bootstrap)?,
            });
        }
    }
    Ok(rows)
}

fn row_name(row: &Row) -> String {
    match &row.label {
        None => "all".to_string(),
        Some(label) => label.join(" / "),
    }
}

fn markdown(
    args: &StatsArgs,
    a: &str,
    b: &str,
    rows: &[Row],
    bootstrap: &BootstrapConfig,
) -> String {
    let measure = args.value.as_deref().unwrap_or("value");
    let level = format_percent(bootstrap.confidence);
    let mut out = format!(
        "## {a} vs {b}: {measure} ({}, differences {a} - {b})\n\n",
        args.input.display()
    );
    let group_header = if args.by.is_empty() {
        "group".to_string()
    } else {
        args.by.join(" / ")
    };
    out += &format!(
        "| {group_header} | n | mean {a} | mean {b} | mean diff | IQM {a} [{level} CI] | \
         IQM {b} [{level} CI] | IQM diff [{level} CI] | Wilcoxon W | p (Wilcoxon) | t | p (t-test) |\n"
    );
    out += "|---|--:|--:|--:|--:|--:|--:|--:|--:|--:|--:|--:|\n";
    let mut notes = Vec::new();
    for row in rows {
        out += &markdown_row(row, &mut notes);
    }
    let within = if args.by.is_empty() {
        String::new()
    } else {
        format!(" (within each {} for the pooled row)", args.by.join(" / "))
    };
    out += &format!(
        "\nBootstrap: percentile, {} resamples of pairs{within}, seed {}.\n",
        bootstrap.resamples, bootstrap.seed
    );
    if !notes.is_empty() {
        out += "\nn/a:\n";
        for note in notes {
            out += &format!("- {note}\n");
        }
    }
    out
}

/// One comparison's row; a test that is undefined for it becomes a note.
fn markdown_row(row: &Row, notes: &mut Vec<String>) -> String {
    let c = &row.comparison;
    let name = row_name(row);
    let (w, p_w) = match &c.wilcoxon {
        Ok(w) => (
            format_number(w.statistic),
            format!("{} ({})", format_p(w.pvalue), w.method.describe()),
        ),
        Err(e) => {
            notes.push(format!("{name}: {e}"));
            ("n/a".into(), "n/a".into())
        }
    };
    let (t, p_t) = match &c.ttest {
        Ok(t) => (format!("{:.3}", t.statistic), format_p(t.pvalue)),
        Err(e) => {
            notes.push(format!("{name}: {e}"));
            ("n/a".into(), "n/a".into())
        }
    };
    format!(
        "| {name} | {} | {:.4} | {:.4} | {:+.4} | {} | {} | {} | {w} | {p_w} | {t} | {p_t} |\n",
        c.n,
        c.mean_a,
        c.mean_b,
        c.mean_difference,
        with_interval(c.iqm_a, &c.intervals.iqm_a, false),
        with_interval(c.iqm_b, &c.intervals.iqm_b, false),
        with_interval(c.iqm_difference, &c.intervals.iqm_difference, true),
    )
}

fn with_interval(estimate: f64, interval: &Interval, signed: bool) -> String {
    if signed {
        format!(
            "{estimate:+.4} [{:+.4}, {:+.4}]",
            interval.low, interval.high
        )
    } else {
        format!("{estimate:.4} [{:.4}, {:.4}]", interval.low, interval.high)
    }
}

/// Rank sums are multiples of 1/2: print them without trailing zeros.
fn format_number(value: f64) -> String {
    format!("{value}")
}

fn format_p(p: f64) -> String {
    if p >= 1e-3 {
        format!("{p:.4}")
    } else {
        format!("{p:.2e}")
    }
}

fn format_percent(fraction: f64) -> String {
    let percent = fraction * 100.0;
    if (percent - percent.round()).abs() < 1e-9 {
        format!("{percent:.0}%")
    } else {
        format!("{percent}%")
    }
}

fn json_report(
    args: &StatsArgs,
    a: &str,
    b: &str,
    rows: &[Row],
    bootstrap: &BootstrapConfig,
    rows_read: usize,
) -> Value {
    let layout = match (&args.condition, &args.value) {
        (Some(condition), Some(value)) => {
            json!({"kind": "long", "condition": condition, "value": value, "key": args.key})
        }
        _ => json!({"kind": "wide"}),
    };
    let groups: Vec<Value> = rows.iter().map(|row| json_group(args, row)).collect();
    json!({
        "pvrkit_version": pvrkit::VERSION,
        "input": args.input.display().to_string(),
        "rows_read": rows_read,
        "a": a,
        "b": b,
        "difference": format!("{a} - {b}"),
        "layout": layout,
        "by": args.by,
        "bootstrap": {
            "method": "percentile",
            "resamples": bootstrap.resamples,
            "confidence": bootstrap.confidence,
            "seed": bootstrap.seed,
            "rng": "ChaCha8Rng::seed_from_u64",
            "resampled": if args.by.is_empty() { "pairs" } else { "pairs, within each group for the pooled row" },
        },
        "groups": groups,
    })
}

/// One comparison as JSON; a test that is undefined for it is `{"error": …}`.
fn json_group(args: &StatsArgs, row: &Row) -> Value {
    let c = &row.comparison;
    let group = match &row.label {
        None => Value::Null,
        Some(label) => Value::Object(
            args.by
                .iter()
                .cloned()
                .zip(label.iter().map(|v| Value::String(v.clone())))
                .collect(),
        ),
    };
    let outcome = |result: Result<Value, String>| match result {
        Ok(value) => value,
        Err(error) => json!({"error": error}),
    };
    json!({
        "label": row_name(row),
        "group": group,
        "n": c.n,
        "mean_a": c.mean_a,
        "mean_b": c.mean_b,
        "mean_difference": c.mean_difference,
        "iqm_a": c.iqm_a,
        "iqm_b": c.iqm_b,
        "iqm_difference": c.iqm_difference,
        "bootstrap_intervals": c.intervals,
        "wilcoxon": outcome(c.wilcoxon.as_ref().map(|w| json!(w)).map_err(|e| e.to_string())),
        "ttest_rel": outcome(c.ttest.as_ref().map(|t| json!(t)).map_err(|e| e.to_string())),
    })
}
