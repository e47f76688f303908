//! One file per subcommand: argument definitions (clap) and the glue from
//! arguments to the library. Each `run` returns the process exit code.

pub mod archive;
pub mod cache;
pub mod encode;
pub mod evaluate;
pub mod inspect;
pub mod metrics;
pub mod probe;
mod progress;
pub mod pvr;
pub mod record;
pub mod report;
pub mod schema;
pub mod stats;
pub mod study;
pub mod train;

/// Writes `value` as pretty JSON to `path` (atomically).
pub fn write_json(path: &std::path::Path, value: &impl serde::Serialize) -> anyhow::Result<()> {
    Ok(pvrkit::atomic::write_json(path, value)?)
}

/// A Markdown table with columns padded to line up in a terminal.
pub fn markdown_table(header: &[&str], rows: &[Vec<String>]) -> String {
    let mut widths: Vec<usize> = header.iter().map(|h| h.len()).collect();
    for row in rows {
        for (width, cell) in widths.iter_mut().zip(row) {
            *width = (*width).max(cell.chars().count());
        }
    }
    let line = |cells: Vec<String>| {
        let padded: Vec<String> = cells
            .iter()
            .zip(&widths)
            .map(|(cell, width)| format!("{cell:<width$}"))
            .collect();
        format!("| {} |\n", padded.join(" | "))
    };
    let mut out = line(header.iter().map(|h| h.to_string()).collect());
    out.push_str(&line(widths.iter().map(|w| "-".repeat(*w)).collect()));
    for row in rows {
        out.push_str(&line(row.clone()));
    }
    out
}
