//! Which software made an episode: the versions and renderer in its
//! `pvrkit.episode` metadata (data/README.md, "Provenance"), the distinct
//! combinations an archive holds, and whether two of them may share an archive.
//!
//! The rule: two episodes are recorded with the same versions unless a
//! [`COMPARED_KEYS`] key is present in both with different values. A key an
//! episode lacks (recorded before pvrkit wrote it, or one only another suite
//! writes, like `gymnasium_robotics_version`) is "not recorded", never a
//! mismatch. `pvrkit_version` is shown but not compared: pvrkit neither
//! simulates nor renders, and the recorder writes the same episode for the same
//! seed whatever pvrkit started it.

use std::collections::BTreeMap;
use std::path::PathBuf;

use super::{Archive, EpisodeFile, EpisodeSummary};
use crate::Result;

/// The keys compared between episodes, with how messages and `archive info` name them.
pub const COMPARED_KEYS: &[(&str, &str)] = &[
    ("mujoco_version", "MuJoCo"),
    ("metaworld_version", "MetaWorld"),
    ("gymnasium_version", "gymnasium"),
    ("gymnasium_robotics_version", "gymnasium-robotics"),
    ("python_version", "Python"),
    ("gl_backend", "GL backend"),
    ("egl_vendor", "EGL vendor"),
    ("gl_vendor", "GL vendor"),
    ("gl_renderer", "GL renderer"),
    ("gl_version", "GL version"),
];

/// The version of the pvrkit that started the recorder: shown, not compared.
pub const PVRKIT_VERSION_KEY: &str = "pvrkit_version";

/// What a key an episode lacks shows as.
pub const NOT_RECORDED: &str = "not recorded";

/// An episode's provenance keys, those it has ([`COMPARED_KEYS`] and
/// [`PVRKIT_VERSION_KEY`]).
#[derive(Clone, Debug, Default, PartialEq, Eq, PartialOrd, Ord, serde::Serialize)]
pub struct Versions(pub BTreeMap<String, String>);

impl Versions {
    /// The provenance keys among `metadata` (an episode's, or what the
    /// recorder says it would write).
    pub fn from_metadata(metadata: &BTreeMap<String, String>) -> Self {
        let keys = COMPARED_KEYS
            .iter()
            .map(|(key, _)| *key)
            .chain([PVRKIT_VERSION_KEY]);
        Versions(
            keys.filter_map(|key| Some((key.to_string(), metadata.get(key)?.clone())))
                .collect(),
        )
    }

    /// The value of `key`, or "not recorded".
    pub fn get(&self, key: &str) -> &str {
        self.0.get(key).map_or(NOT_RECORDED, String::as_str)
    }

    /// The compared keys both have with different values, as
    /// `MuJoCo 3.3.0 (other: 4.0.0)`, `other` naming the second side.
    pub fn differences(&self, other: &Versions, other_name: &str) -> Vec<String> {
        COMPARED_KEYS
            .iter()
            .filter_map(|(key, title)| {
                let (mine, theirs) = (self.0.get(*key)?, other.0.get(*key)?);
                (mine != theirs).then(|| format!("{title} {mine} ({other_name}: {theirs})"))
            })
            .collect()
    }
}

/// One distinct combination of versions in an archive.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Combination {
    pub versions: Versions,
    pub episodes: u64,
    /// One episode recorded with it (`task/split/seed`).
    pub example: String,
}

/// Every episode's versions, read from its metadata (cheap: no steps are read).
pub fn read_all(archive: &Archive) -> Result<Vec<(&EpisodeFile, Versions)>> {
    archive
        .episodes
        .iter()
        .map(|file| {
            let summary = EpisodeSummary::read(&file.path)?;
            Ok((file, Versions::from_metadata(&summary.meta.all)))
        })
        .collect()
}

/// The distinct combinations (every provenance key, the pvrkit version
/// included), most episodes first.
pub fn combinations(episodes: &[(&EpisodeFile, Versions)]) -> Vec<Combination> {
    let mut found: BTreeMap<&Versions, Combination> = BTreeMap::new();
    for (file, versions) in episodes {
        found
            .entry(versions)
            .or_insert_with(|| Combination {
                versions: versions.clone(),
                episodes: 0,
                example: file.id(),
            })
            .episodes += 1;
    }
    let mut combinations: Vec<Combination> = found.into_values().collect();
    combinations.sort_by(|a, b| b.episodes.cmp(&a.episodes));
    combinations
}

/// The compared keys with more than one value among the episodes that
/// record them: per key, each value with its episode count and one episode,
/// as `MuJoCo: 3.3.0 (5 episodes, e.g. drawer-open/train/0), 4.0.0 (1, e.g. …)`.
/// Empty when the archive is not mixed.
pub fn mixed(episodes: &[(&EpisodeFile, Versions)]) -> Vec<String> {
    let mut lines = Vec::new();
    for (key, title) in COMPARED_KEYS {
        let mut values: BTreeMap<&str, (u64, String)> = BTreeMap::new();
        for (file, versions) in episodes {
            if let Some(value) = versions.0.get(*key) {
                values.entry(value).or_insert((0, file.id())).0 += 1;
            }
        }
        if values.len() > 1 {
            let listed: Vec<String> = values
                .iter()
                .map(|(value, (count, example))| {
                    let noun = if *count == 1 { "episode" } else { "episodes" };
                    format!("{value} ({count} {noun}, e.g. {example})")
                })
                .collect();
            lines.push(format!("{title}: {}", listed.join(", ")));
        }
    }
    lines
}

/// The first episode of `archive` whose versions differ from `new` (what the
/// recording about to start would write), with the differences.
pub fn first_other(
    episodes: &[(&EpisodeFile, Versions)],
    new: &Versions,
) -> Option<(PathBuf, Vec<String>)> {
    episodes.iter().find_map(|(file, versions)| {
        let differences = versions.differences(new, "this recording");
        (!differences.is_empty()).then(|| (file.path.clone(), differences))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn versions(pairs: &[(&str, &str)]) -> Versions {
        Versions::from_metadata(
            &pairs
                .iter()
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .collect(),
        )
    }

    #[test]
    fn a_key_one_side_lacks_is_no_difference_and_the_pvrkit_version_is_not_compared() {
        let old = versions(&[("mujoco_version", "3.3.0"), ("task", "drawer-open")]);
        let new = versions(&[
            ("mujoco_version", "3.3.0"),
            ("gl_renderer", "llvmpipe"),
            ("pvrkit_version", "0.2.0"),
        ]);
        assert!(old.differences(&new, "new").is_empty());
        assert_eq!(old.get("gl_renderer"), NOT_RECORDED);
        assert!(!old.0.contains_key("task"), "only provenance keys are kept");
        let upgraded = versions(&[("mujoco_version", "4.0.0"), ("pvrkit_version", "0.1.0")]);
        assert_eq!(
            new.differences(&upgraded, "new"),
            ["MuJoCo 3.3.0 (new: 4.0.0)"]
        );
    }
}
