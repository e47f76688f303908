//! Paired results from a CSV or Parquet file, for `pvrkit stats`.
//!
//! Two layouts:
//!
//! - **long**: one row per result. A condition column says which condition
//!   the row belongs to (e.g. `augment` = `te` or `flare`), a value column
//!   holds the number (e.g. `success`), and key columns say which results
//!   form a pair (e.g. `pvr,task,seed`). Rows of other conditions are ignored.
//! - **wide**: one row per pair, one column per condition.
//!
//! Rows are counted from 1, after the header. CSV cells are read as text and
//! parsed here, so a bad number is reported with its file, row and column;
//! `true`/`false` read as 1/0, like Parquet booleans.
//!
//! [`read_results`] reads one number per row instead, grouped by label
//! columns, for per-condition summaries (Wilson intervals, the stratified
//! IQM interval).

use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray};
use arrow::datatypes::{DataType, Field, Float64Type, Schema};
use arrow::record_batch::RecordBatch;
use arrow::util::display::{ArrayFormatter, FormatOptions};

use crate::{Error, Result};

/// How the file lays out the two conditions.
#[derive(Clone, Debug)]
pub enum Layout {
    /// One row per pair; the two conditions are columns.
    Wide,
    /// One row per result: `condition` is the column naming the condition,
    /// `value` the column with the number.
    Long { condition: String, value: String },
}

/// What to pair.
#[derive(Clone, Debug)]
pub struct PairSpec {
    /// The two conditions (wide: column names; long: values of the condition column).
    pub a: String,
    pub b: String,
    pub layout: Layout,
    /// Long layout: columns that, with `by`, identify a pair.
    pub key: Vec<String>,
    /// Columns whose values split the pairs into groups (e.g. `task`).
    pub by: Vec<String>,
}

/// The pairs of one group, in file order.
#[derive(Clone, Debug, PartialEq)]
pub struct PairGroup {
    /// The `by` values of this group (empty without `by`).
    pub label: Vec<String>,
    pub a: Vec<f64>,
    pub b: Vec<f64>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct PairedTable {
    /// Groups in order of first appearance in the file.
    pub groups: Vec<PairGroup>,
    /// Data rows in the file.
    pub rows: usize,
}

/// Reads `path` (`.csv` or `.parquet`) and pairs its results as `spec` says.
pub fn read_pairs(path: &Path, spec: &PairSpec) -> Result<PairedTable> {
    let needed = needed_columns(spec)?;
    let columns = read_columns(path, &needed)?;
    let table = Columns {
        path: path.to_path_buf(),
        columns,
    };
    let rows = table.rows();
    let groups = match &spec.layout {
        Layout::Wide => pair_wide(&table, spec)?,
        Layout::Long { condition, value } => pair_long(&table, spec, condition, value)?,
    };
    Ok(PairedTable { groups, rows })
}

fn needed_columns(spec: &PairSpec) -> Result<Vec<String>> {
    if spec.a == spec.b {
        return Err(Error::InvalidArgument(format!(
            "the pair names the same condition twice ({})",
            spec.a
        )));
    }
    let mut needed: Vec<String> = spec.by.clone();
    match &spec.layout {
        Layout::Wide => {
            if !spec.key.is_empty() {
                return Err(Error::InvalidArgument(
                    "--key pairs rows of the long layout; in the wide layout each row is a pair \
                     (give --condition and --value for the long layout)"
                        .into(),
                ));
            }
            needed.extend([spec.a.clone(), spec.b.clone()]);
        }
        Layout::Long { condition, value } => {
            if spec.key.is_empty() {
                return Err(Error::InvalidArgument(
                    "the long layout needs --key: the columns that identify a pair \
                     (e.g. --key pvr,task,seed)"
                        .into(),
                ));
            }
            needed.extend(spec.key.iter().cloned());
            needed.extend([condition.clone(), value.clone()]);
        }
    }
    let mut unique = Vec::new();
    for name in needed {
        if !unique.contains(&name) {
            unique.push(name);
        }
    }
    Ok(unique)
}

/// The needed columns, each as one array over all rows.
fn read_columns(path: &Path, needed: &[String]) -> Result<HashMap<String, ArrayRef>> {
    let extension = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    let (schema, batches) = match extension.as_deref() {
        Some("csv") => read_csv(path)?,
        Some("parquet") | Some("pq") => read_parquet(path, needed)?,
        _ => {
            return Err(Error::BadTable {
                path: path.to_path_buf(),
                reason: "expected a .csv or .parquet file".into(),
            })
        }
    };
    let mut columns = HashMap::new();
    for name in needed {
        let Ok(index) = schema.index_of(name) else {
            let present: Vec<&str> = schema.fields().iter().map(|f| f.name().as_str()).collect();
            return Err(Error::BadColumn {
                path: path.to_path_buf(),
                column: name.clone(),
                reason: format!("no such column (the file has: {})", present.join(", ")),
            });
        };
        let pieces: Vec<&dyn Array> = batches.iter().map(|b| b.column(index).as_ref()).collect();
        let array = if pieces.is_empty() {
            arrow::array::new_empty_array(schema.field(index).data_type())
        } else {
            arrow::compute::concat(&pieces).map_err(|e| table_error(path, e))?
        };
        columns.insert(name.clone(), array);
    }
    Ok(columns)
}

fn table_error(path: &Path, error: impl std::fmt::Display) -> Error {
    Error::BadTable {
        path: path.to_path_buf(),
        reason: error.to_string(),
    }
}

/// Every CSV column as text: the header gives the names, this module parses.
fn read_csv(path: &Path) -> Result<(Arc<Schema>, Vec<RecordBatch>)> {
    use arrow::csv::reader::{Format, ReaderBuilder};
    let open = || File::open(path).map_err(|e| Error::io(path, e));
    let format = Format::default().with_header(true);
    let (header, _) = format
        .infer_schema(open()?, Some(0))
        .map_err(|e| table_error(path, e))?;
    let fields: Vec<Field> = header
        .fields()
        .iter()
        .map(|f| Field::new(f.name(), DataType::Utf8, true))
        .collect();
    let schema = Arc::new(Schema::new(fields));
    let reader = ReaderBuilder::new(schema.clone())
        .with_format(format)
        .build(open()?)
        .map_err(|e| table_error(path, e))?;
    let batches = reader
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|e| table_error(path, e))?;
    Ok((schema, batches))
}

/// The needed top-level columns of a Parquet file.
fn read_parquet(path: &Path, needed: &[String]) -> Result<(Arc<Schema>, Vec<RecordBatch>)> {
    use parquet::arrow::ProjectionMask;
    let file = File::open(path).map_err(|e| Error::io(path, e))?;
    let builder = crate::parquet_read::open(file).map_err(|e| table_error(path, e))?;
    let full = builder.schema().clone();
    // Read only what is asked for (results may sit beside large columns);
    // a missing column is reported from the full schema below.
    let roots: Vec<usize> = needed
        .iter()
        .filter_map(|name| full.index_of(name).ok())
        .collect();
    if roots.len() < needed.len() {
        return Ok((full, Vec::new()));
    }
    let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
    // Decoding runs guarded, building the reader (and each batch) may fail too.
    let batches = crate::parquet_read::guarded(|| {
        let reader = builder.with_projection(mask).build()?;
        Ok(reader.collect::<std::result::Result<Vec<_>, _>>())
    })
    .and_then(|built: parquet::errors::Result<_>| built)
    .map_err(|e| table_error(path, e))?
    .map_err(|e| table_error(path, e))?;
    match batches.first() {
        // Projected batches: their schema holds just the needed columns.
        Some(first) => Ok((first.schema(), batches)),
        // No rows: the full schema still serves the column checks.
        None => Ok((full, batches)),
    }
}

/// The needed columns of one file, with cell access that names file, row
/// and column in its errors.
struct Columns {
    path: PathBuf,
    columns: HashMap<String, ArrayRef>,
}

impl Columns {
    fn rows(&self) -> usize {
        self.columns.values().next().map_or(0, |c| c.len())
    }

    fn cell_error(&self, row: usize, column: &str, reason: impl Into<String>) -> Error {
        Error::BadCell {
            path: self.path.clone(),
            row: row + 1,
            column: column.to_string(),
            reason: reason.into(),
        }
    }

    /// A column's cells as text (`None` for an empty cell).
    fn labels(&self, column: &str) -> Result<Vec<Option<String>>> {
        let array = &self.columns[column];
        let options = FormatOptions::default();
        let formatter =
            ArrayFormatter::try_new(array.as_ref(), &options).map_err(|e| Error::BadColumn {
                path: self.path.clone(),
                column: column.to_string(),
                reason: e.to_string(),
            })?;
        Ok((0..array.len())
            .map(|i| {
                let text = array.is_valid(i).then(|| formatter.value(i).to_string());
                text.filter(|t| !t.is_empty())
            })
            .collect())
    }

    /// A label that must be present.
    fn label<'a>(&self, labels: &'a [Option<String>], row: usize, column: &str) -> Result<&'a str> {
        labels[row]
            .as_deref()
            .ok_or_else(|| self.cell_error(row, column, "empty cell"))
    }

    /// A column's cells as numbers, checked only where asked (rows of other
    /// conditions may hold anything).
    fn numbers(&self, column: &str) -> Result<Numbers> {
        let array = &self.columns[column];
        match array.data_type() {
            DataType::Utf8 | DataType::LargeUtf8 | DataType::Utf8View => {
                let text =
                    arrow::compute::cast(array, &DataType::Utf8).map_err(|e| Error::BadColumn {
                        path: self.path.clone(),
                        column: column.to_string(),
                        reason: e.to_string(),
                    })?;
                Ok(Numbers::Text(text))
            }
            t if t.is_numeric() || *t == DataType::Boolean => {
                let numbers = arrow::compute::cast(array, &DataType::Float64).map_err(|e| {
                    Error::BadColumn {
                        path: self.path.clone(),
                        column: column.to_string(),
                        reason: e.to_string(),
                    }
                })?;
                Ok(Numbers::Float(numbers))
            }
            other => Err(Error::BadColumn {
                path: self.path.clone(),
                column: column.to_string(),
                reason: format!("holds {other}, not numbers"),
            }),
        }
    }

    fn number(&self, numbers: &Numbers, row: usize, column: &str) -> Result<f64> {
        let value = match numbers {
            Numbers::Float(array) => {
                if array.is_null(row) {
                    return Err(self.cell_error(row, column, "empty cell"));
                }
                array.as_primitive::<Float64Type>().value(row)
            }
            Numbers::Text(array) => {
                if array.is_null(row) {
                    return Err(self.cell_error(row, column, "empty cell"));
                }
                let text = array.as_string::<i32>().value(row).trim();
                match text.to_ascii_lowercase().as_str() {
                    "true" => 1.0,
                    "false" => 0.0,
                    _ => text.parse::<f64>().map_err(|_| {
                        self.cell_error(row, column, format!("{text:?} is not a number"))
                    })?,
                }
            }
        };
        if !value.is_finite() {
            return Err(self.cell_error(row, column, format!("{value} is not a finite number")));
        }
        Ok(value)
    }
}

enum Numbers {
    Float(ArrayRef),
    Text(ArrayRef),
}

/// Groups in order of first appearance.
#[derive(Default)]
struct Grouper {
    index: HashMap<Vec<String>, usize>,
    groups: Vec<PairGroup>,
}

impl Grouper {
    fn push(&mut self, label: Vec<String>, a: f64, b: f64) {
        let next = self.groups.len();
        let i = *self.index.entry(label.clone()).or_insert(next);
        if i == next {
            self.groups.push(PairGroup {
                label,
                a: Vec::new(),
                b: Vec::new(),
            });
        }
        self.groups[i].a.push(a);
        self.groups[i].b.push(b);
    }
}

fn by_labels(table: &Columns, spec: &PairSpec) -> Result<Vec<Vec<Option<String>>>> {
    spec.by.iter().map(|c| table.labels(c)).collect()
}

fn group_label(
    table: &Columns,
    spec: &PairSpec,
    by: &[Vec<Option<String>>],
    row: usize,
) -> Result<Vec<String>> {
    spec.by
        .iter()
        .zip(by)
        .map(|(column, labels)| table.label(labels, row, column).map(str::to_string))
        .collect()
}

fn pair_wide(table: &Columns, spec: &PairSpec) -> Result<Vec<PairGroup>> {
    let by = by_labels(table, spec)?;
    let a = table.numbers(&spec.a)?;
    let b = table.numbers(&spec.b)?;
    let mut grouper = Grouper::default();
    for row in 0..table.rows() {
        let label = group_label(table, spec, &by, row)?;
        let x = table.number(&a, row, &spec.a)?;
        let y = table.number(&b, row, &spec.b)?;
        grouper.push(label, x, y);
    }
    if grouper.groups.is_empty() {
        return Err(table_error(&table.path, "no data rows"));
    }
    Ok(grouper.groups)
}

/// One condition's result for one pair identity.
#[derive(Clone, Copy)]
struct Seen {
    row: usize,
    value: f64,
}

fn pair_long(
    table: &Columns,
    spec: &PairSpec,
    condition: &str,
    value: &str,
) -> Result<Vec<PairGroup>> {
    // The pair identity: the `by` columns, then the key columns not among them.
    let identity_columns: Vec<&String> = spec
        .by
        .iter()
        .chain(spec.key.iter().filter(|k| !spec.by.contains(k)))
        .collect();
    let identity_labels: Vec<Vec<Option<String>>> = identity_columns
        .iter()
        .map(|c| table.labels(c))
        .collect::<Result<_>>()?;
    let conditions = table.labels(condition)?;
    let values = table.numbers(value)?;

    // identity -> (result of a, result of b), in order of first appearance.
    let mut slots: HashMap<Vec<String>, usize> = HashMap::new();
    let mut pairs: Vec<(Vec<String>, [Option<Seen>; 2])> = Vec::new();
    // For the error message when a condition is missing.
    let mut conditions_seen: Vec<String> = Vec::new();
    for row in 0..table.rows() {
        let Some(name) = conditions[row].as_deref() else {
            return Err(table.cell_error(row, condition, "empty cell"));
        };
        if conditions_seen.len() < 20 && !conditions_seen.iter().any(|c| c == name) {
            conditions_seen.push(name.to_string());
        }
        let side = if name == spec.a {
            0
        } else if name == spec.b {
            1
        } else {
            continue;
        };
        let identity: Vec<String> = identity_columns
            .iter()
            .zip(&identity_labels)
            .map(|(column, labels)| table.label(labels, row, column).map(str::to_string))
            .collect::<Result<_>>()?;
        let seen = Seen {
            row,
            value: table.number(&values, row, value)?,
        };
        let next = pairs.len();
        let slot = *slots.entry(identity.clone()).or_insert(next);
        if slot == next {
            pairs.push((identity, [None, None]));
        }
        let entry = &mut pairs[slot].1[side];
        if let Some(first) = entry {
            return Err(table_error(
                &table.path,
                format!(
                    "rows {} and {} both hold {condition}={name} for {}; each pair needs one \
                     result per condition (average repeated results first, or add the column \
                     that tells them apart to --key)",
                    first.row + 1,
                    row + 1,
                    describe(&identity_columns, &pairs[slot].0),
                ),
            ));
        }
        *entry = Some(seen);
    }

    for (side, name) in [(0, &spec.a), (1, &spec.b)] {
        if !pairs.iter().any(|(_, seen)| seen[side].is_some()) {
            let seen = if conditions_seen.is_empty() {
                "the file has no data rows".to_string()
            } else {
                format!("values present: {}", conditions_seen.join(", "))
            };
            return Err(Error::BadColumn {
                path: table.path.clone(),
                column: condition.to_string(),
                reason: format!("no row has the condition {name:?} ({seen})"),
            });
        }
    }

    let mut grouper = Grouper::default();
    let mut unpaired = pairs
        .iter()
        .filter(|(_, seen)| seen[0].is_none() || seen[1].is_none());
    if let Some((identity, seen)) = unpaired.next() {
        let (have, missing, row) = match seen {
            [Some(s), None] => (&spec.a, &spec.b, s.row),
            [None, Some(s)] => (&spec.b, &spec.a, s.row),
            _ => unreachable!("filtered for exactly one side"),
        };
        let more = unpaired.count();
        return Err(table_error(
            &table.path,
            format!(
                "row {} ({condition}={have}, {}) has no {condition}={missing} partner{}",
                row + 1,
                describe(&identity_columns, identity),
                if more > 0 {
                    format!("; {more} more results are unpaired")
                } else {
                    String::new()
                },
            ),
        ));
    }
    for (identity, seen) in &pairs {
        if let [Some(a), Some(b)] = seen {
            grouper.push(identity[..spec.by.len()].to_vec(), a.value, b.value);
        }
    }
    Ok(grouper.groups)
}

/// `task=assembly, seed=3`
fn describe(columns: &[&String], values: &[String]) -> String {
    columns
        .iter()
        .zip(values)
        .map(|(c, v)| format!("{c}={v}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// How many episodes each result's success rate is over.
#[derive(Clone, Debug)]
pub enum Episodes {
    /// The same number for every row.
    Each(u64),
    /// A column with each row's number.
    Column(String),
}

/// What to read for per-condition summaries (`pvrkit stats --wilson` or
/// `--stratify-by`): one number per row, rows grouped by label columns.
#[derive(Clone, Debug)]
pub struct ResultSpec {
    /// The column with the number (e.g. success).
    pub value: String,
    /// Columns whose values make a row's group (e.g. augment, task).
    pub group: Vec<String>,
    /// A column whose values are strata within a group (e.g. task).
    pub stratum: Option<String>,
    /// With episodes, each value is a success rate and is turned into a whole
    /// number of successes (an error if rate × episodes is not one).
    pub episodes: Option<Episodes>,
}

/// The results of one group, in file order.
#[derive(Clone, Debug, PartialEq)]
pub struct ResultGroup {
    /// The `group` values of this group.
    pub label: Vec<String>,
    pub values: Vec<f64>,
    /// Each value's stratum label (empty without a stratum column).
    pub strata: Vec<String>,
    /// Each value's successes and episodes (empty without episodes).
    pub successes: Vec<u64>,
    pub episodes: Vec<u64>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct ResultTable {
    /// Groups in order of first appearance in the file.
    pub groups: Vec<ResultGroup>,
    /// Data rows in the file.
    pub rows: usize,
}

/// Reads `path` (`.csv` or `.parquet`) and groups its results as `spec` says.
pub fn read_results(path: &Path, spec: &ResultSpec) -> Result<ResultTable> {
    let mut needed: Vec<String> = spec.group.clone();
    needed.push(spec.value.clone());
    needed.extend(spec.stratum.iter().cloned());
    if let Some(Episodes::Column(column)) = &spec.episodes {
        needed.push(column.clone());
    }
    let mut unique: Vec<String> = Vec::new();
    for name in needed {
        if !unique.contains(&name) {
            unique.push(name);
        }
    }
    let needed = unique;
    let table = Columns {
        path: path.to_path_buf(),
        columns: read_columns(path, &needed)?,
    };
    let group_labels: Vec<Vec<Option<String>>> = spec
        .group
        .iter()
        .map(|c| table.labels(c))
        .collect::<Result<_>>()?;
    let strata = spec.stratum.as_ref().map(|c| table.labels(c)).transpose()?;
    let values = table.numbers(&spec.value)?;
    let episode_numbers = match &spec.episodes {
        Some(Episodes::Column(column)) => Some(table.numbers(column)?),
        _ => None,
    };
    let mut index: HashMap<Vec<String>, usize> = HashMap::new();
    let mut groups: Vec<ResultGroup> = Vec::new();
    for row in 0..table.rows() {
        let label: Vec<String> = spec
            .group
            .iter()
            .zip(&group_labels)
            .map(|(column, labels)| table.label(labels, row, column).map(str::to_string))
            .collect::<Result<_>>()?;
        let value = table.number(&values, row, &spec.value)?;
        let next = groups.len();
        let i = *index.entry(label.clone()).or_insert(next);
        if i == next {
            groups.push(ResultGroup {
                label,
                values: Vec::new(),
                strata: Vec::new(),
                successes: Vec::new(),
                episodes: Vec::new(),
            });
        }
        let group = &mut groups[i];
        group.values.push(value);
        if let (Some(labels), Some(column)) = (&strata, &spec.stratum) {
            group
                .strata
                .push(table.label(labels, row, column)?.to_string());
        }
        if let Some(episodes) = &spec.episodes {
            let n = match (episodes, &episode_numbers) {
                (Episodes::Column(column), Some(numbers)) => {
                    let n = table.number(numbers, row, column)?;
                    if n < 1.0 || n.fract() != 0.0 {
                        return Err(table.cell_error(
                            row,
                            column,
                            format!("{n} is not a positive whole number of episodes"),
                        ));
                    }
                    n as u64
                }
                (Episodes::Each(n), _) => *n,
                (Episodes::Column(_), None) => unreachable!("episode column read above"),
            };
            if n == 0 {
                return Err(Error::InvalidArgument(
                    "the number of episodes must be at least 1".into(),
                ));
            }
            // A success rate over n episodes is k/n; allow for its rounding in the
            // file (4 decimals), but never so much that k would be ambiguous.
            let k = (value * n as f64).round();
            let tolerance = (0.25 / n as f64).min(1e-4);
            if !(0.0..=n as f64).contains(&k) || (value - k / n as f64).abs() > tolerance {
                return Err(table.cell_error(
                    row,
                    &spec.value,
                    format!("{value} is not a success rate over {n} episodes (k/{n})"),
                ));
            }
            group.successes.push(k as u64);
            group.episodes.push(n);
        }
    }
    if groups.is_empty() {
        return Err(table_error(&table.path, "no data rows"));
    }
    Ok(ResultTable {
        groups,
        rows: table.rows(),
    })
}
