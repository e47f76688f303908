//! `pvrkit archive validate`: every check an episode file must pass, each
//! failure reported as a problem with its file rather than stopping at the first.

use std::path::PathBuf;

use super::provenance::{self, Versions};
use super::{Archive, Episode, EpisodeFile, EpisodeSummary, EPISODE_RECORD, REQUIRED_EPISODE_KEYS};

/// Length of the MetaWorld observation vector.
pub const OBSERVATION_DIM: usize = 39;
/// Proprioception is `observation[0:4]`.
pub const PROPRIO_DIM: usize = 4;
/// Sawyer end-effector xyz + gripper.
pub const ACTION_DIM: usize = 4;

/// One thing wrong with one file.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Problem {
    pub path: PathBuf,
    pub message: String,
}

impl std::fmt::Display for Problem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.path.display(), self.message)
    }
}

/// Checks one episode file; an unreadable file is one problem.
pub fn check_file(file: &EpisodeFile) -> Vec<Problem> {
    match Episode::read(&file.path) {
        Ok(episode) => check_episode(file, &episode),
        Err(error) => vec![Problem {
            path: file.path.clone(),
            message: error.to_string(),
        }],
    }
}

/// Checks a read episode against its place in the archive and against itself.
pub fn check_episode(file: &EpisodeFile, episode: &Episode) -> Vec<Problem> {
    let mut messages: Vec<String> = Vec::new();
    let meta = &episode.meta;

    for key in REQUIRED_EPISODE_KEYS {
        if !meta.all.contains_key(*key) {
            messages.push(format!("metadata record {EPISODE_RECORD} lacks '{key}'"));
        }
    }
    if meta.task != file.task || meta.split != file.split || meta.seed != file.seed {
        messages.push(format!(
            "metadata says {}/{}/{} but the file lies at {}",
            meta.task,
            meta.split,
            meta.seed,
            file.id()
        ));
    }
    if let Some(truncation) = &episode.truncation {
        messages.push(format!(
            "truncated at byte {}: no footer; {} complete step(s) recovered",
            truncation.offset, truncation.steps_recovered
        ));
    }
    messages.extend(episode.anomalies.iter().cloned());

    if episode.steps.is_empty() {
        messages.push("no complete step".into());
    }
    if episode.steps.len() > meta.max_steps as usize {
        messages.push(format!(
            "{} steps, more than max_steps = {}",
            episode.steps.len(),
            meta.max_steps
        ));
    }
    let mut previous_time = None;
    for (n, record) in episode.steps.iter().enumerate() {
        let step = &record.step;
        let mut wrong = |what: String| messages.push(format!("step {n}: {what}"));
        if step.observation.len() != OBSERVATION_DIM {
            wrong(format!(
                "observation has {} values, expected {OBSERVATION_DIM}",
                step.observation.len()
            ));
        } else if step.proprio[..] != step.observation[..PROPRIO_DIM] {
            wrong(format!("proprio is not observation[0:{PROPRIO_DIM}]"));
        }
        if step.action.len() != ACTION_DIM {
            wrong(format!(
                "action has {} values, expected {ACTION_DIM}",
                step.action.len()
            ));
        }
        let values = step.observation.iter().chain(&step.action);
        if values.clone().any(|value| !value.is_finite()) || !step.reward.is_finite() {
            wrong("non-finite observation, action or reward".into());
        }
        if previous_time.is_some_and(|previous| record.log_time_ns <= previous) {
            wrong("log time does not increase".into());
        }
        previous_time = Some(record.log_time_ns);
        for (camera, frame) in meta.cameras.iter().zip(&record.frames) {
            if frame.width != meta.image_width || frame.height != meta.image_height {
                wrong(format!(
                    "camera {camera}: {}x{} frame, metadata says {}x{}",
                    frame.width, frame.height, meta.image_width, meta.image_height
                ));
            }
        }
    }

    if let Some(outcome) = &episode.outcome {
        if outcome.length as usize != episode.steps.len() {
            messages.push(format!(
                "outcome says {} steps, the file holds {}",
                outcome.length,
                episode.steps.len()
            ));
        }
        let first_success = episode.steps.iter().position(|r| r.step.success);
        if outcome.first_success_step.map(|s| s as usize) != first_success
            || outcome.success != first_success.is_some()
        {
            messages.push(format!(
                "outcome says success = {}, first success step {:?}; the steps say {:?}",
                outcome.success, outcome.first_success_step, first_success
            ));
        }
        if file.split == "failed" && outcome.success {
            messages.push("a successful episode in failed/".into());
        }
    }

    messages
        .into_iter()
        .map(|message| Problem {
            path: file.path.clone(),
            message,
        })
        .collect()
}

/// Every problem of every episode of the archive, plus leftover partial
/// files and a mix of software versions among the episodes (one problem,
/// naming the archive: `provenance::mixed`).
pub fn check_archive(archive: &Archive, on_file: &mut dyn FnMut(&EpisodeFile)) -> Vec<Problem> {
    let mut problems = Vec::new();
    let mut versions = Vec::new();
    for file in &archive.episodes {
        problems.extend(check_file(file));
        // An unreadable file is a problem of its own above.
        if let Ok(summary) = EpisodeSummary::read(&file.path) {
            versions.push((file, Versions::from_metadata(&summary.meta.all)));
        }
        on_file(file);
    }
    let mixed = provenance::mixed(&versions);
    if !mixed.is_empty() {
        problems.push(Problem {
            path: archive.root.clone(),
            message: format!(
                "mixed versions: its episodes were recorded with different software or \
                 renderers ({}); `pvrkit archive info` lists each combination",
                mixed.join("; ")
            ),
        });
    }
    for path in &archive.ignored {
        problems.push(Problem {
            path: path.clone(),
            message: "not an episode file (an interrupted recording leaves *.mcap.partial; \
                      re-run `pvrkit record` to finish it)"
                .into(),
        });
    }
    problems
}
