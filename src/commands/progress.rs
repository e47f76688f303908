//! Progress bars shared by the subcommands (on stderr, hidden when it is not a terminal).

use indicatif::{ProgressBar, ProgressStyle};

/// A bar over `total` items of `unit` (e.g. "episodes", "frames").
pub fn bar(total: u64, unit: &str) -> ProgressBar {
    let bar = ProgressBar::new(total);
    let template =
        format!("{{prefix}} [{{bar:30}}] {{pos}}/{{len}} {unit} {{per_sec}} eta {{eta}} {{msg}}");
    bar.set_style(
        ProgressStyle::with_template(&template)
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar
}

/// Prints a warning on stderr above the bar. (`ProgressBar::println` prints
/// nothing when the bar is hidden, i.e. whenever stderr is not a terminal.)
pub fn warn(bar: &ProgressBar, message: String) {
    bar.suspend(|| eprintln!("{message}"));
}
