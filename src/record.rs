//! The record stage's Rust side (`pvrkit record`): the simulator lives in
//! Python, so a [`RecordRequest`] becomes the command line of `python -m
//! pvrkit_collect record`, handed the schemas compiled into this binary. The
//! recorder checks tasks and cameras against MetaWorld and records only the
//! episodes still missing.

use std::collections::BTreeMap;
use std::path::PathBuf;

use crate::archive::provenance::{self, Versions};
use crate::suite::Suite;
use crate::{defaults, Error, Result};

/// What to record, where.
#[derive(Clone, Debug, PartialEq)]
pub struct RecordRequest {
    pub out: PathBuf,
    /// The simulator suite the tasks are of.
    pub suite: Suite,
    /// The suite's task names (MetaWorld: v3 names without `-v3`).
    pub tasks: Vec<String>,
    pub train_episodes: u32,
    pub test_episodes: u32,
    pub cameras: Vec<String>,
    pub image_size: u32,
    pub max_steps: u32,
    pub post_success_steps: u32,
    /// Put failed expert episodes in `train` instead of `failed`.
    pub keep_failed: bool,
    /// `default` (MetaWorld's own rendering) or `fast`.
    pub render: String,
    /// Worker processes; `None`: one per core.
    pub workers: Option<u32>,
    /// Record even into an archive whose episodes were made with other
    /// software versions or another renderer (`archive::provenance`).
    pub allow_mixed_versions: bool,
}

impl RecordRequest {
    /// The paper's archive (src/defaults.rs) into `out`.
    pub fn new(out: PathBuf) -> Self {
        RecordRequest {
            out,
            suite: Suite::Metaworld,
            tasks: defaults::TASKS.iter().map(|t| t.to_string()).collect(),
            train_episodes: defaults::TRAIN_EPISODES,
            test_episodes: defaults::TEST_EPISODES,
            cameras: vec![defaults::CAMERA.to_string()],
            image_size: defaults::IMAGE_SIZE,
            max_steps: defaults::MAX_STEPS,
            post_success_steps: defaults::POST_SUCCESS_STEPS,
            keep_failed: false,
            render: defaults::RENDER.to_string(),
            workers: None,
            allow_mixed_versions: false,
        }
    }

    /// The recorder's command line (every setting spelled out: it has no defaults).
    pub fn collect_args(&self, descriptor_set: &std::path::Path) -> Vec<String> {
        let mut args = vec![
            "record".to_string(),
            "--out".into(),
            self.out.display().to_string(),
            "--suite".into(),
            self.suite.to_string(),
            "--tasks".into(),
            self.tasks.join(","),
            "--train-episodes".into(),
            self.train_episodes.to_string(),
            "--test-episodes".into(),
            self.test_episodes.to_string(),
            "--cameras".into(),
            self.cameras.join(","),
            "--image-size".into(),
            self.image_size.to_string(),
            "--max-steps".into(),
            self.max_steps.to_string(),
            "--post-success-steps".into(),
            self.post_success_steps.to_string(),
            "--render".into(),
            self.render.clone(),
            "--descriptor-set".into(),
            descriptor_set.display().to_string(),
        ];
        if self.keep_failed {
            args.push("--keep-failed".into());
        }
        if let Some(workers) = self.workers {
            args.push("--workers".into());
            args.push(workers.to_string());
        }
        args
    }
}

/// Complete episodes the archive holds towards the request and how many it
/// asks for: per task, train successes up to `train_episodes` (failed seeds do
/// not count) and test episodes up to `test_episodes`. The first episode of
/// each task is checked against the request's settings (the recorder checks
/// every file when it runs): a difference is an error listing each one.
pub fn coverage(request: &RecordRequest) -> Result<(usize, usize)> {
    let wanted = (request.train_episodes + request.test_episodes) as usize;
    let total = request.tasks.len() * wanted;
    let archive = match crate::archive::Archive::open(&request.out) {
        Ok(archive) => archive,
        Err(_) => return Ok((0, total)),
    };
    let mut done = 0;
    for task in &request.tasks {
        let of_task: Vec<_> = archive
            .episodes
            .iter()
            .filter(|e| &e.task == task)
            .collect();
        let count = |split: &str| of_task.iter().filter(|e| e.split == split).count();
        done += count("train").min(request.train_episodes as usize)
            + count("test").min(request.test_episodes as usize);
        if let Some(first) = of_task.first() {
            let summary = crate::archive::EpisodeSummary::read(&first.path)?;
            let differences = request.differences(&summary.meta);
            if !differences.is_empty() {
                return Err(Error::BadEpisode {
                    path: first.path.clone(),
                    reason: format!(
                        "recorded with other settings: {}; record into another archive or \
                         delete the old episodes",
                        differences.join(", ")
                    ),
                });
            }
        }
    }
    Ok((done, total))
}

/// Refuses unless the archive holds every episode the request asks for:
/// what a study with `record = false` checks instead of recording.
pub fn require(request: &RecordRequest) -> Result<()> {
    let mut missing = Vec::new();
    for task in &request.tasks {
        let one = RecordRequest {
            tasks: vec![task.clone()],
            ..request.clone()
        };
        let (done, total) = coverage(&one)?;
        if done < total {
            missing.push(format!("{task} ({done} of {total} episodes)"));
        }
    }
    if missing.is_empty() {
        return Ok(());
    }
    Err(Error::NotAnArchive {
        path: request.out.clone(),
        reason: format!(
            "it lacks episodes of {}, and the study says record = false (set record = true \
             to record them into it)",
            missing.join(", ")
        ),
    })
}

impl RecordRequest {
    /// The recording settings in which an episode's metadata differs from
    /// the request, as `name: episode's (requested)`.
    pub fn differences(&self, meta: &crate::archive::EpisodeMeta) -> Vec<String> {
        let mut differences = Vec::new();
        let mut compare = |name: &str, found: String, wanted: String| {
            if found != wanted {
                differences.push(format!("{name} {found} (asked: {wanted})"));
            }
        };
        compare("cameras", meta.cameras.join(","), self.cameras.join(","));
        compare(
            "image size",
            format!("{}x{}", meta.image_width, meta.image_height),
            format!("{0}x{0}", self.image_size),
        );
        compare(
            "max_steps",
            meta.max_steps.to_string(),
            self.max_steps.to_string(),
        );
        compare(
            "post_success_steps",
            meta.post_success_steps.to_string(),
            self.post_success_steps.to_string(),
        );
        compare("render", meta.render_quality.clone(), self.render.clone());
        compare(
            "suite",
            Suite::name_in(meta).to_string(),
            self.suite.to_string(),
        );
        differences
    }
}

/// The versions and renderer a recording of `suite` would write into its
/// episodes, as the recorder reports them (`python -m pvrkit_collect versions`).
pub fn recorder_versions(suite: Suite) -> Result<Versions> {
    let answer = crate::python::ask_collect(
        &["versions".into(), "--suite".into(), suite.to_string()],
        "the versions a recording would have",
    )?;
    let metadata: BTreeMap<String, String> =
        serde_json::from_value(answer).map_err(|error| Error::External {
            program: "python -m pvrkit_collect versions".into(),
            reason: format!("its answer is not a map of names to strings: {error}"),
        })?;
    Ok(Versions::from_metadata(&metadata))
}

/// Refuses to record into an archive one of whose episodes was made with
/// other versions than the recorder's (the first such episode is named),
/// unless the request allows mixing. An archive with nothing left to record
/// for the request is not checked: nothing new would join it.
pub fn check_versions(request: &RecordRequest) -> Result<()> {
    if request.allow_mixed_versions {
        return Ok(());
    }
    let Ok(archive) = crate::archive::Archive::open(&request.out) else {
        return Ok(()); // a new archive
    };
    // A settings difference is left to the recorder, which names every file.
    if matches!(coverage(request), Ok((done, total)) if done >= total) {
        return Ok(());
    }
    let existing = provenance::read_all(&archive)?;
    let new = recorder_versions(request.suite)?;
    match provenance::first_other(&existing, &new) {
        None => Ok(()),
        Some((episode, differences)) => Err(Error::MixedVersions {
            archive: request.out.clone(),
            episode,
            differences: differences.join(", "),
        }),
    }
}

/// Runs the recorder (its progress on the inherited terminal); returns its exit code.
pub fn run(request: &RecordRequest) -> Result<u8> {
    check_versions(request)?;
    // Every archive pvrkit records into has an identity, which its caches name.
    crate::archive::identity::ensure(&request.out)?;
    let descriptor_file = crate::proto::descriptor_set_file()?;
    let status = crate::python::run_collect(&request.collect_args(descriptor_file.path()), &[])?;
    crate::python::exit_code(status, "the Python recorder")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_recorder_is_handed_every_setting() {
        let mut request = RecordRequest::new("archive".into());
        request.workers = Some(3);
        let args = request.collect_args(std::path::Path::new("s.fds"));
        let value = |flag: &str| {
            let at = args.iter().position(|a| a == flag).unwrap();
            args[at + 1].clone()
        };
        assert_eq!(value("--tasks").split(',').count(), 10);
        assert_eq!(value("--image-size"), "224");
        assert_eq!(value("--max-steps"), "175");
        assert_eq!(value("--render"), "default");
        assert_eq!(value("--workers"), "3");
        assert_eq!(value("--suite"), "metaworld");
        assert!(!args.contains(&"--keep-failed".to_string()));
    }

    #[test]
    fn an_archive_of_another_suite_is_a_difference_and_none_named_is_metaworld() {
        let mut map = std::collections::BTreeMap::new();
        for (key, value) in [
            ("task", "reach"),
            ("env_name", "FetchReach-v4"),
            ("split", "train"),
            ("seed", "0"),
            ("cameras", "overview"),
            ("image_width", "64"),
            ("image_height", "64"),
            ("max_steps", "50"),
            ("post_success_steps", "0"),
            ("render_quality", "default"),
            ("schema_version", "1"),
        ] {
            map.insert(key.to_string(), value.to_string());
        }
        let path = std::path::Path::new("reach/train/0.mcap");
        let mut request = RecordRequest {
            cameras: vec!["overview".into()],
            image_size: 64,
            max_steps: 50,
            ..RecordRequest::new("archive".into())
        };
        // No `suite` key: an archive from before suites, MetaWorld's.
        let meta = crate::archive::EpisodeMeta::parse(path, &map).unwrap();
        assert!(request.differences(&meta).is_empty());
        request.suite = Suite::Fetch;
        assert_eq!(
            request.differences(&meta),
            ["suite metaworld (asked: fetch)"]
        );
        map.insert("suite".into(), "fetch".into());
        let meta = crate::archive::EpisodeMeta::parse(path, &map).unwrap();
        assert!(request.differences(&meta).is_empty());
        assert_eq!(Suite::of_metadata(&meta), Some(Suite::Fetch));
    }
}
