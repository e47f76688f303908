//! The registry of policy types: one file each (see `policy::kind::PolicyType`),
//! listed in [`ALL`]; a new type is its file and its line there. Also what
//! needs the list: looking a type up by name (run.json, study files,
//! `--policy`) and every type's CLI options ([`PolicyArgs`]).

pub mod ct;
pub mod mlp;
pub mod mlp_chunk;

use std::path::Path;

use super::kind::PolicyKind;
use super::seam::Policy;
use crate::{Error, Result};

/// Every policy type; the first is the default (`--policy`, run.json without a `policy`).
static ALL: [PolicyKind; 3] = [
    PolicyKind(&mlp::MlpType),
    PolicyKind(&ct::CtType),
    PolicyKind(&mlp_chunk::MlpChunkType),
];

impl PolicyKind {
    /// Every registered type, the default first.
    pub fn all() -> &'static [PolicyKind] {
        &ALL
    }

    /// The type named `name`.
    pub fn named(name: &str) -> Result<PolicyKind> {
        ALL.iter()
            .copied()
            .find(|kind| kind.name() == name)
            .ok_or_else(|| {
                Error::InvalidArgument(format!(
                    "no policy type {name:?} (there are: {})",
                    ALL.iter().map(|k| k.name()).collect::<Vec<_>>().join(", ")
                ))
            })
    }

    pub fn is_default(&self) -> bool {
        *self == PolicyKind::default()
    }

    /// Reads a weights file written by this type's [`Policy::save`].
    pub fn load(self, path: &Path) -> Result<Box<dyn Policy>> {
        self.read_weights(path, &self.others())
    }

    /// This type's settings from `pvrkit train`'s options, refusing the options of other types.
    pub fn settings_from(self, options: &PolicyArgs) -> Result<super::recipe::PolicySettings> {
        for other in ALL.iter().filter(|&&other| other != self) {
            let mut given = other.options_given(&options.0);
            given.retain(|option| !self.accepts_option(option));
            if !given.is_empty() {
                return Err(Error::InvalidArgument(format!(
                    "{} {} for --policy {}, not {}",
                    given.join(", "),
                    if given.len() == 1 { "is" } else { "are" },
                    other.name(),
                    self.name()
                )));
            }
        }
        self.settings_from_options(&options.0)
    }

    /// What a weights file with another type's header entry holds instead:
    /// (entry, "a … policy, not …"), for a clear error.
    fn others(self) -> Vec<(&'static str, String)> {
        ALL.iter()
            .filter(|&&other| other != self)
            .map(|&other| {
                (
                    other.metadata_key(),
                    format!("{}, not {}", other.describe(), self.describe()),
                )
            })
            .collect()
    }
}

impl Default for PolicyKind {
    fn default() -> Self {
        ALL[0]
    }
}

impl<'de> serde::Deserialize<'de> for PolicyKind {
    fn deserialize<D: serde::Deserializer<'de>>(
        deserializer: D,
    ) -> std::result::Result<Self, D::Error> {
        let name = String::deserialize(deserializer)?;
        PolicyKind::named(&name).map_err(serde::de::Error::custom)
    }
}

impl clap::ValueEnum for PolicyKind {
    fn value_variants<'a>() -> &'a [Self] {
        &ALL
    }

    fn to_possible_value(&self) -> Option<clap::builder::PossibleValue> {
        Some(clap::builder::PossibleValue::new(self.name()).help(self.help()))
    }
}

/// Every type's options of `pvrkit train` (each type adds and reads its own).
#[derive(Clone, Debug, Default)]
pub struct PolicyArgs(clap::ArgMatches);

impl clap::FromArgMatches for PolicyArgs {
    fn from_arg_matches(matches: &clap::ArgMatches) -> std::result::Result<Self, clap::Error> {
        Ok(PolicyArgs(matches.clone()))
    }

    fn update_from_arg_matches(
        &mut self,
        matches: &clap::ArgMatches,
    ) -> std::result::Result<(), clap::Error> {
        self.0 = matches.clone();
        Ok(())
    }
}

impl clap::Args for PolicyArgs {
    fn augment_args(command: clap::Command) -> clap::Command {
        ALL.iter()
            .fold(command, |command, kind| kind.add_options(command))
    }

    fn augment_args_for_update(command: clap::Command) -> clap::Command {
        Self::augment_args(command)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::device::Engine;

    #[test]
    fn run_json_names_policy_and_engine_in_kebab_case() {
        let ct = PolicyKind::named("ct").unwrap();
        assert_eq!(
            serde_json::to_string(&PolicyKind::default()).unwrap(),
            "\"mlp\""
        );
        assert_eq!(serde_json::from_str::<PolicyKind>("\"ct\"").unwrap(), ct);
        assert!(serde_json::from_str::<PolicyKind>("\"cnn\"").is_err());
        assert_eq!(
            serde_json::to_string(&Engine::CandleCuda).unwrap(),
            "\"candle-cuda\""
        );
    }

    #[test]
    fn names_are_unique_and_each_type_reads_its_own_defaults_back() {
        for (index, kind) in PolicyKind::all().iter().enumerate() {
            assert_eq!(PolicyKind::named(kind.name()).unwrap(), *kind);
            assert!(PolicyKind::all()[..index].iter().all(|k| k != kind));
            kind.check(&kind.defaults().settings).unwrap();
            let empty = kind.settings_from_table(toml::Table::new()).unwrap();
            assert_eq!(empty, kind.defaults().settings, "{kind}");
            let unknown = toml::Table::from_iter([("no_such_key".into(), 1.into())]);
            assert!(kind.settings_from_table(unknown).is_err(), "{kind}");
        }
    }
}
