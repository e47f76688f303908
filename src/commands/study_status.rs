//! `pvrkit study status STUDY.toml`: what is done, running and left, from
//! the items' done-checks and the running executor's own status.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;
use pvrkit::cache::live_holder;
use pvrkit::study::{Located, StageStatus, Study};

use super::markdown_table;

#[derive(Args)]
pub struct StudyStatusArgs {
    /// The study file.
    pub study: PathBuf,
    /// Also list every work item with its id and progress.
    #[arg(long)]
    pub items: bool,
    /// Print the stages and every item (id, stage, needs, progress; a
    /// training's policy, steps and tasks) as one JSON object instead.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: StudyStatusArgs) -> anyhow::Result<ExitCode> {
    let study = Study::load(&args.study)?;
    for note in &study.notes {
        eprintln!("note: {note}");
    }
    let stages = study.status()?;
    if args.json {
        let located = study.locate(false)?;
        let disk = pvrkit::study::DiskState::default();
        let items = study
            .work_items(&located, None)
            .iter()
            .map(|item| item.listing(&disk))
            .collect::<pvrkit::Result<Vec<_>>>()?;
        let listing = serde_json::json!({
            "study": study.name,
            "file": study.file,
            "out": study.out,
            "stages": stages,
            "items": items,
        });
        println!("{}", serde_json::to_string_pretty(&listing)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "study {} ({}) -> {}\n",
        study.name,
        study.file.display(),
        study.out.display()
    );
    print!("{}", stage_table(&stages));
    let located = study.locate(false)?;
    if !located.without_weights.is_empty() {
        let pvrs: Vec<&str> = located.without_weights.keys().map(String::as_str).collect();
        println!(
            "\nnote: no checkpoint found for {}, so none of their work is done yet: set \
             $PVRKIT_WEIGHTS to a directory of <id>.pth files or give each [[pvr]] a weights \
             path (`pvrkit pvr list` says where each is published)",
            pvrs.join(", ")
        );
    }
    if args.items {
        println!();
        print!("{}", item_table(&study, &located)?);
    }
    print_running(&study, &stages);
    Ok(ExitCode::SUCCESS)
}

/// A row per stage and item group: progress, and whether it is done, reused or left.
fn stage_table(stages: &[StageStatus]) -> String {
    let rows: Vec<Vec<String>> = stages
        .iter()
        .map(|s| {
            vec![
                s.stage.to_string(),
                s.item.clone(),
                format!(
                    "{}/{} {}",
                    s.progress.done, s.progress.total, s.progress.unit
                ),
                match (s.progress.finished(), s.shared) {
                    (true, true) => "reused",
                    (true, false) => "done",
                    (false, _) => "left",
                }
                .to_string(),
            ]
        })
        .collect();
    markdown_table(&["stage", "item", "progress", "state"], &rows)
}

/// A row per work item, with its id.
fn item_table(study: &Study, located: &Located) -> anyhow::Result<String> {
    let disk = pvrkit::study::DiskState::default();
    let mut rows = Vec::new();
    for item in study.work_items(located, None) {
        let progress = item.progress(&disk)?;
        rows.push(vec![
            item.id.clone(),
            format!("{}/{} {}", progress.done, progress.total, progress.unit),
            if progress.finished() { "done" } else { "left" }.to_string(),
        ]);
    }
    Ok(markdown_table(&["item", "progress", "state"], &rows))
}

/// Whether a run holds the study now (and what its executor says), else what is left.
fn print_running(study: &Study, stages: &[StageStatus]) {
    match live_holder(&study.layout().lock_file()) {
        Some(holder) => {
            if let Some(live) = pvrkit::executor::live_status(&study.out) {
                print!("\n{live}");
            }
            let stage = std::fs::read_to_string(study.layout().stage_file()).unwrap_or_default();
            println!(
                "\nrunning: {} ({holder})",
                if stage.is_empty() { "starting" } else { &stage }
            );
        }
        None => {
            let left = stages.iter().filter(|s| !s.progress.finished()).count();
            if left == 0 {
                println!("\nfinished");
            } else {
                println!(
                    "\nnot running; {left} stage item(s) left: pvrkit study run {}",
                    study.file.display()
                );
            }
        }
    }
}
