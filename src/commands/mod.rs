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

/// Where a report's numbers came from: every JSON report of a cache starts with it.
#[derive(serde::Serialize)]
pub struct CacheProvenance<'a> {
    pub cache: &'a std::path::Path,
    pub key_hash: &'a str,
    pub pvr: &'a str,
    pub pvrkit_version: &'a str,
}

impl<'a> CacheProvenance<'a> {
    pub fn of(cache: &'a pvrkit::cache::Cache) -> Self {
        CacheProvenance {
            cache: &cache.dir,
            key_hash: &cache.manifest.key_hash,
            pvr: &cache.manifest.key.pvr,
            pvrkit_version: pvrkit::VERSION,
        }
    }
}

/// Writes `value` as pretty JSON to `path`.
pub fn write_json(path: &std::path::Path, value: &impl serde::Serialize) -> anyhow::Result<()> {
    let text = serde_json::to_string_pretty(value)?;
    std::fs::write(path, text + "\n").map_err(|source| pvrkit::Error::io(path, source))?;
    Ok(())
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
