//! The seam of policy types: what a type is ([`PolicyType`]) and the handle
//! the rest of pvrkit holds ([`PolicyKind`]: a type, named as `run.json`,
//! study files and `--policy` write it). The types themselves are in
//! `policy/types/`, one file each, registered in `policy/types/mod.rs`
//! (which also looks them up by name).

use std::path::Path;

use super::device::Engine;
use super::recipe::{Hyperparameters, InputLayout, PolicySettings};
use super::seam::Policy;
use super::training::{Dataset, Observer, TrainConfig, TrainedPolicy};
use crate::augment::Augmentation;
use crate::Result;

/// A policy type: its name, its settings (defaults, CLI options, study-file
/// keys, checks), how it trains and how its weights are read back. One file
/// per type in `policy/types/`; the shared code knows a type only through this.
pub trait PolicyType: Sync {
    /// Its name and descriptions.
    fn about(&self) -> &'static About;
    /// As run.json, study files and `--policy` name it.
    fn name(&self) -> &'static str {
        self.about().name
    }
    /// As tables title it.
    fn title(&self) -> &'static str {
        self.about().title
    }
    /// One line for `--policy`'s help.
    fn help(&self) -> &'static str {
        self.about().help
    }
    /// For errors: "an mlp policy".
    fn describe(&self) -> &'static str {
        self.about().describe
    }
    /// The header entry of its weights files that holds its architecture.
    fn metadata_key(&self) -> &'static str {
        self.about().metadata_key
    }
    /// Its recipe at its defaults.
    fn defaults(&self) -> Hyperparameters;
    /// Adds its options to `pvrkit train` (under a heading of its own).
    fn add_options(&self, command: clap::Command) -> clap::Command;
    /// Its own settings from its CLI options (those not given: its defaults).
    fn settings_from_options(&self, matches: &clap::ArgMatches) -> Result<PolicySettings>;
    /// Its CLI options that were given (`--context`, …), to refuse them for another type.
    fn options_given(&self, matches: &clap::ArgMatches) -> Vec<&'static str>;
    /// Whether it takes an option another type adds (e.g. `--chunk`).
    fn accepts_option(&self, _option: &str) -> bool {
        false
    }
    /// Its own settings from the keys of a study file's `[[policy]]` entry
    /// that are not the study's (an unknown key is an error).
    fn settings_from_table(
        &self,
        table: toml::Table,
    ) -> std::result::Result<PolicySettings, String>;
    /// Refuses settings it cannot train with.
    fn check(&self, settings: &PolicySettings) -> Result<()>;
    /// Refuses demonstrations it cannot train on (`longest`: the most steps
    /// of one, in the cache `source`).
    fn check_episodes(
        &self,
        _settings: &PolicySettings,
        _longest: usize,
        _source: &Path,
    ) -> Result<()> {
        Ok(())
    }
    /// The run directory's name for an augmentation: `<type>-<augmentation>`.
    fn condition(&self, augmentation: Augmentation) -> String {
        format!("{}-{augmentation}", self.name())
    }
    /// Whether it acts in chunks of actions (evaluation then says how it executes them).
    fn acts_in_chunks(&self) -> bool {
        false
    }
    /// The CPU cores one run's training keeps busy on the CPU (a Ray task
    /// of it asks for that many): one, unless the type splits a step's work.
    fn training_cores(&self, _hyperparameters: &Hyperparameters) -> u32 {
        1
    }
    /// Whether it trains on a GPU (`Engine::CandleCuda`); a study refuses
    /// `[device] train = "cuda"` for a type that does not.
    fn trains_on_gpu(&self) -> bool {
        true
    }
    /// Trains one policy per config (typically one per seed) on `engine`,
    /// handing each to `finish` (with its config's index) as soon as it is trained.
    #[allow(clippy::too_many_arguments)]
    fn train_each(
        &self,
        data: &Dataset,
        settings: &PolicySettings,
        layout: &InputLayout,
        configs: &[TrainConfig],
        engine: Engine,
        observer: Observer,
        finish: &(dyn Fn(usize, TrainedPolicy) -> Result<()> + Sync),
    ) -> Result<()>;
    /// Reads a weights file written by its [`Policy::save`]; `others`: the
    /// header entries of other types' files, with what such a file holds instead.
    fn read_weights(
        &self,
        path: &Path,
        others: &[(&'static str, String)],
    ) -> Result<Box<dyn Policy>>;
}

/// What names and describes a policy type.
pub struct About {
    pub name: &'static str,
    /// As tables title it (the paper's "CT").
    pub title: &'static str,
    pub help: &'static str,
    pub describe: &'static str,
    pub metadata_key: &'static str,
}

/// A policy type, as the rest of pvrkit holds it. Equal by name; run.json
/// writes it only for types other than the default (the MLP), and a run.json
/// without the field holds the MLP.
#[derive(Clone, Copy)]
pub struct PolicyKind(pub(super) &'static dyn PolicyType);

impl std::ops::Deref for PolicyKind {
    type Target = dyn PolicyType;

    fn deref(&self) -> &Self::Target {
        self.0
    }
}

impl PartialEq for PolicyKind {
    fn eq(&self, other: &Self) -> bool {
        self.name() == other.name()
    }
}

impl Eq for PolicyKind {}

impl std::fmt::Debug for PolicyKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::fmt::Display for PolicyKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl serde::Serialize for PolicyKind {
    fn serialize<S: serde::Serializer>(
        &self,
        serializer: S,
    ) -> std::result::Result<S::Ok, S::Error> {
        serializer.serialize_str(self.name())
    }
}

/// A type's own options (its `clap::Args` struct) from `pvrkit train`'s matches.
pub fn options_of<T: clap::FromArgMatches>(matches: &clap::ArgMatches) -> Result<T> {
    T::from_arg_matches(matches)
        .map_err(|e| crate::Error::InvalidArgument(format!("policy options: {e}")))
}
