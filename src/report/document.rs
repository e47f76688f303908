//! The report as a list of blocks, rendered once as Markdown and once as a
//! self-contained HTML page; and the Markdown table every text output uses.

use std::collections::BTreeMap;
use std::fmt::Write;

use base64::Engine;

/// A table: header and rows of cells, all text.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Table {
    pub header: Vec<String>,
    pub rows: Vec<Vec<String>>,
}

#[derive(Clone, Debug, PartialEq)]
pub enum Block {
    /// Level (1 = title) and text.
    Heading(u8, String),
    /// Text; `code` spans in backticks.
    Paragraph(String),
    Table(Table),
    /// A bulleted list.
    List(Vec<String>),
    /// A PNG, by its path relative to the report's directory.
    Figure {
        file: String,
        caption: String,
    },
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct Document {
    pub blocks: Vec<Block>,
}

impl Document {
    pub fn heading(&mut self, level: u8, text: impl Into<String>) {
        self.blocks.push(Block::Heading(level, text.into()));
    }
    pub fn paragraph(&mut self, text: impl Into<String>) {
        self.blocks.push(Block::Paragraph(text.into()));
    }
    pub fn table(&mut self, header: &[&str], rows: Vec<Vec<String>>) {
        self.blocks.push(Block::Table(Table {
            header: header.iter().map(|h| h.to_string()).collect(),
            rows,
        }));
    }
    pub fn list(&mut self, items: Vec<String>) {
        self.blocks.push(Block::List(items));
    }
    pub fn figure(&mut self, file: impl Into<String>, caption: impl Into<String>) {
        self.blocks.push(Block::Figure {
            file: file.into(),
            caption: caption.into(),
        });
    }

    /// The figures' files, in order.
    pub fn figure_files(&self) -> Vec<&str> {
        self.blocks
            .iter()
            .filter_map(|b| match b {
                Block::Figure { file, .. } => Some(file.as_str()),
                _ => None,
            })
            .collect()
    }
}

const STYLE: &str =
    "body{font-family:sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;color:#222}\
table{border-collapse:collapse;margin:1em 0;font-size:90%}\
th,td{border:1px solid #ccc;padding:.25em .6em;text-align:left}\
th{background:#f3f3f3}tr:nth-child(even) td{background:#fafafa}\
figure{margin:1.5em 0}img{max-width:100%;height:auto}\
figcaption{font-size:90%;color:#555}code{background:#f3f3f3;padding:0 .2em}";

/// The document as Markdown (tables by the shared helper).
pub fn markdown(document: &Document) -> String {
    let mut out = String::new();
    for block in &document.blocks {
        match block {
            Block::Heading(level, text) => {
                out += &format!("{} {text}\n\n", "#".repeat(*level as usize));
            }
            Block::Paragraph(text) => out += &format!("{text}\n\n"),
            Block::List(items) => {
                for item in items {
                    out += &format!("- {item}\n");
                }
                out += "\n";
            }
            Block::Table(table) => {
                let header: Vec<&str> = table.header.iter().map(String::as_str).collect();
                out += &markdown_table(&header, &table.rows);
                out += "\n";
            }
            Block::Figure { file, caption } => {
                out += &format!("![{caption}]({file})\n\n*{caption}*\n\n");
            }
        }
    }
    out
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

/// The page: every figure inline as a `data:` URI (`pngs` maps each
/// [`Block::Figure`] file to its bytes), no external references.
pub fn html(document: &Document, title: &str, pngs: &BTreeMap<String, Vec<u8>>) -> String {
    let mut out = String::new();
    let _ = write!(
        out,
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n\
         <title>{}</title>\n<style>{STYLE}</style>\n</head>\n<body>\n",
        escape(title)
    );
    for block in &document.blocks {
        match block {
            Block::Heading(level, text) => {
                let level = (*level).clamp(1, 6);
                let _ = writeln!(out, "<h{level}>{}</h{level}>", inline(text));
            }
            Block::Paragraph(text) => {
                let _ = writeln!(out, "<p>{}</p>", inline(text));
            }
            Block::List(items) => {
                out.push_str("<ul>\n");
                for item in items {
                    let _ = writeln!(out, "<li>{}</li>", inline(item));
                }
                out.push_str("</ul>\n");
            }
            Block::Table(table) => {
                out.push_str("<table>\n<thead><tr>");
                for cell in &table.header {
                    let _ = write!(out, "<th>{}</th>", escape(cell));
                }
                out.push_str("</tr></thead>\n<tbody>\n");
                for row in &table.rows {
                    out.push_str("<tr>");
                    for cell in row {
                        let _ = write!(out, "<td>{}</td>", escape(cell));
                    }
                    out.push_str("</tr>\n");
                }
                out.push_str("</tbody>\n</table>\n");
            }
            Block::Figure { file, caption } => {
                out.push_str("<figure>\n");
                match pngs.get(file) {
                    Some(bytes) => {
                        let data = base64::engine::general_purpose::STANDARD.encode(bytes);
                        let _ = writeln!(
                            out,
                            "<img src=\"data:image/png;base64,{data}\" alt=\"{}\">",
                            escape(caption)
                        );
                    }
                    None => {
                        let _ = writeln!(out, "<p>(figure {} was not drawn)</p>", escape(file));
                    }
                }
                let _ = writeln!(
                    out,
                    "<figcaption>{}</figcaption>\n</figure>",
                    inline(caption)
                );
            }
        }
    }
    out.push_str("</body>\n</html>\n");
    out
}

fn escape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

/// Escaped text with `code` spans (the Markdown subset the report writes).
fn inline(text: &str) -> String {
    text.split('`')
        .enumerate()
        .map(|(i, part)| {
            if i % 2 == 1 {
                format!("<code>{}</code>", escape(part))
            } else {
                escape(part)
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn html_escapes_text_and_inlines_figures() {
        let mut document = Document::default();
        document.paragraph("a <b> & `x<y`");
        document.figure("figures/a.png", "A");
        let pngs = BTreeMap::from([("figures/a.png".to_string(), vec![1u8, 2, 3])]);
        let page = html(&document, "t", &pngs);
        assert!(page.contains("<p>a &lt;b&gt; &amp; <code>x&lt;y</code></p>"));
        assert!(page.contains("src=\"data:image/png;base64,AQID\""));
        assert!(!page.contains("http"));
    }
}
