//! The simulator suites an archive can be recorded in: MetaWorld (the paper's
//! main experiments) and the OpenAI Robotics Fetch tasks of gymnasium-robotics
//! (its Fig. 7). Both write the same archive format; an episode's metadata
//! names its suite (`suite`, absent before suites existed: MetaWorld). The
//! Python recorder (python/collect/pvrkit_collect/suites/) owns each suite's
//! tasks, cameras and experts; this side owns the defaults it is handed.

use serde::{Deserialize, Serialize};

use crate::defaults;

#[derive(
    Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum Suite {
    /// MetaWorld v3 (the paper's ten tasks by default).
    #[default]
    Metaworld,
    /// gymnasium-robotics' Fetch: push, pick-and-place, reach.
    Fetch,
}

impl Suite {
    pub fn name(self) -> &'static str {
        match self {
            Suite::Metaworld => "metaworld",
            Suite::Fetch => "fetch",
        }
    }

    /// The suite name an episode's metadata holds (none: MetaWorld's), known or not.
    pub fn name_in(meta: &crate::archive::EpisodeMeta) -> &str {
        meta.all
            .get("suite")
            .map_or(defaults::SUITE, String::as_str)
    }

    /// The suite an episode's metadata names, if this pvrkit knows it.
    pub fn of_metadata(meta: &crate::archive::EpisodeMeta) -> Option<Suite> {
        <Suite as clap::ValueEnum>::from_str(Suite::name_in(meta), false).ok()
    }

    pub fn default_tasks(self) -> Vec<String> {
        let tasks: &[&str] = match self {
            Suite::Metaworld => &defaults::TASKS,
            Suite::Fetch => &defaults::FETCH_TASKS,
        };
        tasks.iter().map(|t| t.to_string()).collect()
    }

    pub fn default_camera(self) -> &'static str {
        match self {
            Suite::Metaworld => defaults::CAMERA,
            Suite::Fetch => defaults::FETCH_CAMERA,
        }
    }

    pub fn default_max_steps(self) -> u32 {
        match self {
            Suite::Metaworld => defaults::MAX_STEPS,
            Suite::Fetch => defaults::FETCH_MAX_STEPS,
        }
    }
}

impl std::fmt::Display for Suite {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}
