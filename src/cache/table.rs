//! One episode's rows in the cache, and their Arrow/Parquet form
//! (data/README.md, "Feature cache").

use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, RecordBatch, StringArray,
    UInt32Array, UInt64Array,
};
use arrow::datatypes::{DataType, Field, Schema};

/// Length of `proprio` and `action`.
pub const PROPRIO_DIM: usize = 4;
pub const ACTION_DIM: usize = 4;

/// The rows of one episode: one per frame, in step order.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeRows {
    pub episode_id: String,
    pub task: String,
    pub split: String,
    pub seed: u64,
    pub proprio: Vec<[f32; PROPRIO_DIM]>,
    pub action: Vec<[f32; ACTION_DIM]>,
    pub success: Vec<bool>,
    /// Row-major `len() × dim`.
    pub features: Vec<f32>,
    pub dim: usize,
}

impl EpisodeRows {
    /// Number of frames (rows).
    pub fn len(&self) -> usize {
        self.proprio.len()
    }

    pub fn is_empty(&self) -> bool {
        self.proprio.is_empty()
    }

    /// The progress label of step n: n / (L - 1) (0 for a one-frame episode).
    pub fn progress(&self, n: usize) -> f32 {
        match self.len() {
            0 | 1 => 0.0,
            length => n as f32 / (length - 1) as f32,
        }
    }
}

fn float_list(size: usize) -> DataType {
    DataType::FixedSizeList(
        Arc::new(Field::new("item", DataType::Float32, false)),
        size as i32,
    )
}

/// The Arrow schema of a cache file with `dim`-dimensional features.
pub fn schema(dim: usize) -> Schema {
    Schema::new(vec![
        Field::new("episode_id", DataType::Utf8, false),
        Field::new("task", DataType::Utf8, false),
        Field::new("split", DataType::Utf8, false),
        Field::new("seed", DataType::UInt64, false),
        Field::new("step", DataType::UInt32, false),
        Field::new("episode_length", DataType::UInt32, false),
        Field::new("progress", DataType::Float32, false),
        Field::new("proprio", float_list(PROPRIO_DIM), false),
        Field::new("action", float_list(ACTION_DIM), false),
        Field::new("success", DataType::Boolean, false),
        Field::new("feature", float_list(dim), false),
    ])
}

fn list_array(values: Vec<f32>, size: usize) -> Result<ArrayRef, arrow::error::ArrowError> {
    let field = Arc::new(Field::new("item", DataType::Float32, false));
    Ok(Arc::new(FixedSizeListArray::try_new(
        field,
        size as i32,
        Arc::new(Float32Array::from(values)),
        None,
    )?))
}

impl EpisodeRows {
    pub fn to_record_batch(&self) -> Result<RecordBatch, arrow::error::ArrowError> {
        let rows = self.len();
        let repeat = |text: &str| Arc::new(StringArray::from(vec![text; rows])) as ArrayRef;
        let columns: Vec<ArrayRef> = vec![
            repeat(&self.episode_id),
            repeat(&self.task),
            repeat(&self.split),
            Arc::new(UInt64Array::from(vec![self.seed; rows])),
            Arc::new(UInt32Array::from_iter_values(0..rows as u32)),
            Arc::new(UInt32Array::from(vec![rows as u32; rows])),
            Arc::new(Float32Array::from_iter_values(
                (0..rows).map(|n| self.progress(n)),
            )),
            list_array(self.proprio.concat(), PROPRIO_DIM)?,
            list_array(self.action.concat(), ACTION_DIM)?,
            Arc::new(BooleanArray::from(self.success.clone())),
            list_array(self.features.clone(), self.dim)?,
        ];
        RecordBatch::try_new(Arc::new(schema(self.dim)), columns)
    }
}

/// Reads the columns back by name, whatever their order in the file.
pub(crate) fn column<'a, T: 'static>(batch: &'a RecordBatch, name: &str) -> Result<&'a T, String> {
    batch
        .column_by_name(name)
        .ok_or_else(|| format!("no column '{name}'"))?
        .as_any()
        .downcast_ref::<T>()
        .ok_or_else(|| {
            format!(
                "column '{name}' has type {:?}",
                batch.column_by_name(name).map(|c| c.data_type().clone())
            )
        })
}

/// The flat values and width of a FixedSizeList<Float32> column.
pub(crate) fn float_list_column<'a>(
    batch: &'a RecordBatch,
    name: &str,
) -> Result<(&'a [f32], usize), String> {
    let list: &FixedSizeListArray = column(batch, name)?;
    let values = list
        .values()
        .as_any()
        .downcast_ref::<Float32Array>()
        .ok_or_else(|| format!("column '{name}' does not hold float32 values"))?;
    let width = list.value_length() as usize;
    let start = list.offset() * width;
    Ok((&values.values()[start..start + list.len() * width], width))
}
