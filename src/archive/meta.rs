//! The two metadata records of an episode file (data/README.md, "Metadata").

use std::collections::BTreeMap;
use std::path::Path;
use std::str::FromStr;

use crate::{Error, Result};

/// Name of the metadata record written before any message.
pub const EPISODE_RECORD: &str = "pvrkit.episode";
/// Name of the metadata record written after the last message.
pub const OUTCOME_RECORD: &str = "pvrkit.outcome";

/// How an episode was recorded (`pvrkit.episode`).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct EpisodeMeta {
    pub task: String,
    pub env_name: String,
    pub split: String,
    pub seed: u64,
    pub cameras: Vec<String>,
    pub image_width: u32,
    pub image_height: u32,
    pub max_steps: u32,
    pub post_success_steps: u32,
    pub render_quality: String,
    pub schema_version: u32,
    /// Every key of the record, the ones above included.
    pub all: BTreeMap<String, String>,
}

/// How an episode ended (`pvrkit.outcome`); absent from a cut-off file.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub struct Outcome {
    pub length: u32,
    pub success: bool,
    pub first_success_step: Option<u32>,
}

/// Keys `pvrkit.episode` must hold.
pub const REQUIRED_EPISODE_KEYS: &[&str] = &[
    "task",
    "env_name",
    "split",
    "seed",
    "cameras",
    "image_width",
    "image_height",
    "image_flip",
    "expert_policy",
    "max_steps",
    "post_success_steps",
    "render_quality",
    "render_settings",
    "env_dt",
    "metaworld_version",
    "mujoco_version",
    "recorder",
    "schema_version",
];

struct Fields<'a> {
    path: &'a Path,
    record: &'static str,
    map: &'a BTreeMap<String, String>,
}

impl Fields<'_> {
    fn text(&self, key: &str) -> Result<&str> {
        self.map
            .get(key)
            .map(String::as_str)
            .ok_or_else(|| Error::BadEpisode {
                path: self.path.to_path_buf(),
                reason: format!("metadata record {} lacks the key '{key}'", self.record),
            })
    }

    fn parsed<T: FromStr>(&self, key: &str) -> Result<T> {
        let text = self.text(key)?;
        text.parse().map_err(|_| Error::BadEpisode {
            path: self.path.to_path_buf(),
            reason: format!(
                "metadata record {}: '{key}' = '{text}' is not a valid {}",
                self.record,
                std::any::type_name::<T>()
            ),
        })
    }
}

impl EpisodeMeta {
    pub fn parse(path: &Path, map: &BTreeMap<String, String>) -> Result<Self> {
        let fields = Fields {
            path,
            record: EPISODE_RECORD,
            map,
        };
        let cameras: Vec<String> = fields
            .text("cameras")?
            .split(',')
            .map(str::trim)
            .filter(|name| !name.is_empty())
            .map(String::from)
            .collect();
        if cameras.is_empty() {
            return Err(Error::BadEpisode {
                path: path.to_path_buf(),
                reason: format!("metadata record {EPISODE_RECORD} names no camera"),
            });
        }
        Ok(EpisodeMeta {
            task: fields.text("task")?.to_string(),
            env_name: fields.text("env_name")?.to_string(),
            split: fields.text("split")?.to_string(),
            seed: fields.parsed("seed")?,
            cameras,
            image_width: fields.parsed("image_width")?,
            image_height: fields.parsed("image_height")?,
            max_steps: fields.parsed("max_steps")?,
            post_success_steps: fields.parsed("post_success_steps")?,
            render_quality: fields.text("render_quality")?.to_string(),
            schema_version: fields.parsed("schema_version")?,
            all: map.clone(),
        })
    }

    /// The topic that carries `camera`'s frames.
    pub fn camera_topic(camera: &str) -> String {
        format!("/camera/{camera}/image")
    }
}

impl Outcome {
    pub fn parse(path: &Path, map: &BTreeMap<String, String>) -> Result<Self> {
        let fields = Fields {
            path,
            record: OUTCOME_RECORD,
            map,
        };
        let first_success_step = match fields.text("first_success_step")? {
            "" => None,
            _ => Some(fields.parsed("first_success_step")?),
        };
        Ok(Outcome {
            length: fields.parsed("length")?,
            success: fields.parsed("success")?,
            first_success_step,
        })
    }
}
