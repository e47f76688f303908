//! Reading Parquet files that may be damaged: the feature cache's episode
//! files and `stats`' results tables.
//!
//! The parquet crate (60.2) panics on some damaged files, as tests/fuzz found:
//! it asserts that a column chunk's offset and size in the footer are not
//! negative, and its page decoders assume what a damaged page may not hold (a
//! dictionary page before dictionary-encoded data). [`open`] checks the
//! footer's column ranges against the file before anything reads them;
//! [`guarded`] turns a panic inside the crate into an error, which the caller
//! reports with its file like any other.

use std::fs::File;

use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::errors::ParquetError;
use parquet::file::metadata::ParquetMetaData;

/// Reads the footer of `file` and checks where it says the column chunks lie.
pub fn open(file: File) -> Result<ParquetRecordBatchReaderBuilder<File>, ParquetError> {
    let length = file
        .metadata()
        .map_err(|e| ParquetError::External(e.into()))?
        .len();
    let builder = guarded(|| ParquetRecordBatchReaderBuilder::try_new(file))??;
    check_column_ranges(builder.metadata(), length)?;
    Ok(builder)
}

/// Runs `read` (a call into the parquet crate); a panic becomes an error.
pub fn guarded<T>(read: impl FnOnce() -> T) -> Result<T, ParquetError> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(read)).map_err(|panic| {
        let message = panic
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| panic.downcast_ref::<String>().cloned())
            .unwrap_or_default();
        ParquetError::General(format!(
            "damaged data: the Parquet decoder gave up ({message})"
        ))
    })
}

/// Every column chunk lies inside the file's `length` bytes.
fn check_column_ranges(metadata: &ParquetMetaData, length: u64) -> Result<(), ParquetError> {
    for (group, row_group) in metadata.row_groups().iter().enumerate() {
        for column in row_group.columns() {
            let start = column
                .dictionary_page_offset()
                .unwrap_or(column.data_page_offset());
            let size = column.compressed_size();
            let inside = u64::try_from(start)
                .ok()
                .zip(u64::try_from(size).ok())
                .and_then(|(start, size)| start.checked_add(size))
                .is_some_and(|end| end <= length);
            if !inside {
                return Err(ParquetError::General(format!(
                    "row group {group}, column {}: the footer puts its {size} bytes at offset \
                     {start}, outside the {length}-byte file",
                    column.column_path()
                )));
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_panic_inside_the_reader_is_an_error_with_its_message() {
        let error = guarded(|| -> u32 { panic!("Decoder for dict should have been set") })
            .unwrap_err()
            .to_string();
        assert!(
            error.contains("damaged data") && error.contains("Decoder for dict"),
            "{error}"
        );
        assert_eq!(guarded(|| 7).unwrap(), 7);
    }
}
