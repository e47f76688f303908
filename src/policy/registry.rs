//! The policy types: their names (as `run.json`, study files and the CLI
//! write them), how each trains and how each is read back. A new type is
//! registered here.

use std::path::Path;

use super::device::Engine;
use super::mlp::{self, Mlp};
use super::mlp_engine::train_each_on;
use super::seam::Policy;
use super::training::{Dataset, Observer, TrainConfig, TrainedPolicy};
use super::transformer::config::TransformerShape;
use super::transformer::learn;
use super::transformer::network::{self, CausalTransformer};
use crate::Result;

/// The policy types, as `run.json` names them. Every type is registered here,
/// in [`PolicyKind::train_each`] and [`PolicyKind::load`]; a run.json without
/// the field predates it and holds the MLP.
#[derive(
    Clone,
    Copy,
    Debug,
    Default,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum PolicyKind {
    /// The paper's MLP (LayerNorm → 512 → 256 → 128 → tanh) on single steps.
    #[default]
    Mlp,
    /// The causal transformer over windows of steps, predicting action chunks (Table II).
    Ct,
}

impl std::fmt::Display for PolicyKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            PolicyKind::Mlp => "mlp",
            PolicyKind::Ct => "ct",
        })
    }
}

impl PolicyKind {
    pub fn is_mlp(&self) -> bool {
        *self == PolicyKind::Mlp
    }

    /// Trains one policy of this kind per config (typically one per seed) on
    /// `engine`, handing each to `finish` (with its config's index) as soon as
    /// it is trained.
    pub fn train_each<T: Send>(
        self,
        data: &Dataset,
        configs: &[TrainConfig],
        engine: Engine,
        observer: Observer,
        finish: &(dyn Fn(usize, TrainedPolicy) -> Result<T> + Sync),
    ) -> Result<Vec<T>> {
        match self {
            PolicyKind::Mlp => train_each_on(data, configs, engine, observer, &|index, trained| {
                let policy = Box::new(trained.mlp);
                finish(
                    index,
                    TrainedPolicy::new(policy, trained.curve, trained.seconds),
                )
            }),
            PolicyKind::Ct => {
                let shape = configs
                    .first()
                    .and_then(|config| config.transformer)
                    .unwrap_or_else(TransformerShape::paper);
                learn::train_each(data, configs, shape, engine, observer, finish)
            }
        }
    }

    /// Reads a weights file written by this kind's [`Policy::save`].
    pub fn load(self, path: &Path) -> Result<Box<dyn Policy>> {
        let others = self.others();
        match self {
            PolicyKind::Mlp => Ok(Box::new(Mlp::load_naming(path, &others)?.0)),
            PolicyKind::Ct => Ok(Box::new(CausalTransformer::load_naming(path, &others)?.0)),
        }
    }

    /// The header entry of this kind's weights files that holds its architecture.
    pub fn metadata_key(self) -> &'static str {
        match self {
            PolicyKind::Mlp => mlp::CONFIG_METADATA_KEY,
            PolicyKind::Ct => network::CONFIG_METADATA_KEY,
        }
    }

    fn describe(self) -> &'static str {
        match self {
            PolicyKind::Mlp => "an mlp policy",
            PolicyKind::Ct => "a ct (causal transformer) policy",
        }
    }

    /// What a weights file with another kind's header entry holds instead:
    /// (entry, "a … policy, not …"), for a clear error.
    fn others(self) -> Vec<(&'static str, String)> {
        <PolicyKind as clap::ValueEnum>::value_variants()
            .iter()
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_json_names_policy_and_engine_in_kebab_case() {
        assert_eq!(serde_json::to_string(&PolicyKind::Mlp).unwrap(), "\"mlp\"");
        assert_eq!(
            serde_json::to_string(&Engine::CandleCuda).unwrap(),
            "\"candle-cuda\""
        );
    }
}
