//! What a policy trains with: the recipe every policy type shares (steps,
//! batch, learning rate, Adam, …) around the type's own settings, which the
//! shared code carries without knowing their fields, and the layout of the
//! input rows it trains on.

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use super::training::Sampling;
use crate::augment::Augmentation;
use crate::cache::PROPRIO_DIM;
use crate::{Error, Result};

/// The recipe of a run, as `run.json` records it: the shared settings, with
/// the policy type's own ([`PolicySettings`]) written among them (after `lr`,
/// where the MLP's `hidden` and `output_activation` always were).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Hyperparameters {
    pub steps: usize,
    pub batch: usize,
    pub lr: f32,
    /// The policy type's own settings (its architecture, …), as its file in
    /// `policy/types/` defines them.
    #[serde(flatten)]
    pub settings: PolicySettings,
    pub sampling: Sampling,
    /// Fixed; recorded so a reader of run.json needs no source code.
    pub optimizer: String,
    pub adam_betas: (f32, f32),
    pub adam_eps: f32,
    pub weight_decay: f32,
    /// The policy type's loss and initialisation, in words.
    pub loss: String,
    pub init: String,
    pub log_every: usize,
}

impl Hyperparameters {
    /// The recipe the paper's policies share (Adam 1e-4, batch 128, src/defaults.rs)
    /// around a type's settings, loss and initialisation.
    pub fn shared(settings: PolicySettings, loss: &str, init: &str) -> Self {
        Hyperparameters {
            steps: crate::defaults::TRAIN_STEPS,
            batch: crate::defaults::TRAIN_BATCH,
            lr: crate::defaults::TRAIN_LR,
            settings,
            sampling: Sampling::Uniform,
            optimizer: "adam".into(),
            adam_betas: (0.9, 0.999),
            adam_eps: 1e-8,
            weight_decay: 0.0,
            loss: loss.into(),
            init: init.into(),
            log_every: crate::defaults::TRAIN_LOG_EVERY,
        }
    }

    /// The settings that change the weights (the loss-curve interval does not).
    pub fn without_logging(&self) -> Hyperparameters {
        Hyperparameters {
            log_every: 0,
            ..self.clone()
        }
    }
}

/// A policy type's own settings, as JSON fields: the type reads and writes
/// them as its typed value ([`PolicySettings::of`], [`PolicySettings::read`]).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct PolicySettings(serde_json::Map<String, serde_json::Value>);

impl PolicySettings {
    /// The fields of a type's typed settings. Through JSON text, so an `f32`
    /// is written as its shortest decimal (as a typed field would be), not as
    /// the wider `f64` a direct conversion makes of it.
    pub fn of<T: Serialize>(typed: &T) -> Result<Self> {
        let text = serde_json::to_string(typed)
            .map_err(|e| Error::InvalidArgument(format!("policy settings: {e}")))?;
        serde_json::from_str(&text)
            .map_err(|e| Error::InvalidArgument(format!("policy settings are not fields: {e}")))
    }

    /// The typed settings of the policy type `kind`.
    pub fn read<T: DeserializeOwned>(&self, kind: &str) -> Result<T> {
        serde_json::from_value(serde_json::Value::Object(self.0.clone()))
            .map_err(|e| Error::InvalidArgument(format!("the settings of a {kind} policy: {e}")))
    }
}

/// What the policy's input is made of, in order: `[features, proprio, extra]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct InputLayout {
    pub feature_dim: usize,
    pub proprio_dim: usize,
    /// The augmentation vector (TE 64, FLARE 2 × feature_dim, none 0).
    pub extra_dim: usize,
    /// A one-hot of the task, after the augmentation (`--task-conditioning
    /// onehot`); absent (0) otherwise.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub task_dim: usize,
    pub input_dim: usize,
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

impl InputLayout {
    pub fn new(feature_dim: usize, augmentation: Augmentation) -> Self {
        Self::with_tasks(feature_dim, augmentation, 0)
    }

    /// The layout with a one-hot of `task_dim` tasks at the end.
    pub fn with_tasks(feature_dim: usize, augmentation: Augmentation, task_dim: usize) -> Self {
        let extra_dim = augmentation.extra_dim(feature_dim);
        InputLayout {
            feature_dim,
            proprio_dim: PROPRIO_DIM,
            extra_dim,
            task_dim,
            input_dim: feature_dim + PROPRIO_DIM + extra_dim + task_dim,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Serialize, Deserialize, PartialEq, Debug)]
    struct Own {
        dropout: f32,
        hidden: Vec<usize>,
    }

    #[test]
    fn a_types_settings_round_trip_and_keep_f32_decimals() {
        let own = Own {
            dropout: 0.1,
            hidden: vec![8],
        };
        let settings = PolicySettings::of(&own).unwrap();
        let recipe = Hyperparameters::shared(settings.clone(), "mse", "zeros");
        let text = serde_json::to_string(&recipe).unwrap();
        assert!(text.starts_with(
            r#"{"steps":80000,"batch":128,"lr":0.0001,"dropout":0.1,"hidden":[8],"sampling""#
        ));
        let back: Hyperparameters = serde_json::from_str(&text).unwrap();
        assert_eq!(back, recipe);
        assert_eq!(back.settings.read::<Own>("test").unwrap(), own);
    }
}
