//! The paper's MLP policy (§III): LayerNorm → 512 → 256 → 128 → tanh on
//! single steps, trained by `mlp_engine` (fused CPU or candle).

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::policy::device::Engine;
use crate::policy::kind::{options_of, About, PolicyType};
use crate::policy::mlp::{Mlp, MlpShape, OutputActivation, CONFIG_METADATA_KEY};
use crate::policy::mlp_engine::train_each_on;
use crate::policy::recipe::{Hyperparameters, InputLayout, PolicySettings};
use crate::policy::seam::Policy;
use crate::policy::training::{Dataset, Observer, TrainConfig, TrainedPolicy};
use crate::Result;

pub struct MlpType;

const NAME: &str = "mlp";

static ABOUT: About = About {
    name: NAME,
    title: "MLP",
    help: "The paper's MLP on single steps",
    describe: "an mlp policy",
    metadata_key: CONFIG_METADATA_KEY,
};

/// The MLP's own settings (run.json's `hidden`, `output_activation`, `input_norm`;
/// a study's `[[policy]]` keys of the same names).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MlpSettings {
    /// Widths of the hidden layers.
    #[serde(default = "paper_hidden")]
    pub hidden: Vec<usize>,
    #[serde(default = "tanh")]
    pub output_activation: OutputActivation,
    /// What the input LayerNorm spans; absent: the whole row.
    #[serde(default, skip_serializing_if = "InputNorm::is_row")]
    pub input_norm: InputNorm,
}

fn paper_hidden() -> Vec<usize> {
    vec![512, 256, 128]
}

fn tanh() -> OutputActivation {
    OutputActivation::Tanh
}

impl MlpSettings {
    /// The paper's: 512 → 256 → 128 → tanh, the LayerNorm over the whole row.
    pub fn paper() -> Self {
        MlpSettings {
            hidden: paper_hidden(),
            output_activation: tanh(),
            input_norm: InputNorm::Row,
        }
    }

    /// The network asked for, on inputs of `layout`.
    pub fn shape(&self, layout: &InputLayout) -> MlpShape {
        MlpShape {
            hidden: self.hidden.clone(),
            output_activation: self.output_activation,
            norm_width: match self.input_norm {
                InputNorm::Row => None,
                InputNorm::Features => Some(layout.feature_dim),
            },
        }
    }
}

/// What the MLP's input LayerNorm spans (`--input-norm`).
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
pub enum InputNorm {
    /// The whole row [features, proprio, augmentation] (pvrkit's default).
    #[default]
    Row,
    /// The PVR's features only; proprio and augmentation enter as they are (PVM-Robotics).
    Features,
}

impl InputNorm {
    fn is_row(&self) -> bool {
        *self == InputNorm::Row
    }
}

/// The MLP's options of `pvrkit train`.
#[derive(clap::Args, Clone, Debug, Default)]
#[command(next_help_heading = "MLP (--policy mlp)")]
pub struct MlpArgs {
    /// What the MLP's input LayerNorm spans: the whole row [features, proprio,
    /// augmentation] (pvrkit's default), or the PVR's features only, with
    /// proprio and augmentation concatenated after it as they are (PVM-Robotics'
    /// policy). docs/DEVIATIONS.md says why the default is the row [default: row].
    #[arg(long, value_enum)]
    pub input_norm: Option<InputNorm>,
}

impl PolicyType for MlpType {
    fn about(&self) -> &'static About {
        &ABOUT
    }

    fn defaults(&self) -> Hyperparameters {
        Hyperparameters::shared(
            PolicySettings::of(&MlpSettings::paper()).expect("the MLP's settings are JSON fields"),
            "mse (fixed-std Gaussian, sigma 0.1: the NLL is the MSE up to constants)",
            "orthogonal weights, zero biases, LayerNorm 1/0 (PVM-Robotics)",
        )
    }

    fn add_options(&self, command: clap::Command) -> clap::Command {
        <MlpArgs as clap::Args>::augment_args(command)
    }

    fn settings_from_options(&self, matches: &clap::ArgMatches) -> Result<PolicySettings> {
        let options: MlpArgs = options_of(matches)?;
        PolicySettings::of(&MlpSettings {
            input_norm: options.input_norm.unwrap_or_default(),
            ..MlpSettings::paper()
        })
    }

    fn options_given(&self, matches: &clap::ArgMatches) -> Vec<&'static str> {
        let options: MlpArgs = options_of(matches).unwrap_or_default();
        options
            .input_norm
            .map(|_| "--input-norm")
            .into_iter()
            .collect()
    }

    fn settings_from_table(
        &self,
        table: toml::Table,
    ) -> std::result::Result<PolicySettings, String> {
        let own: MlpSettings = table.try_into().map_err(|e| e.to_string())?;
        PolicySettings::of(&own).map_err(|e| e.to_string())
    }

    fn check(&self, settings: &PolicySettings) -> Result<()> {
        let own: MlpSettings = settings.read(NAME)?;
        if own.hidden.contains(&0) {
            return Err(crate::Error::InvalidArgument(format!(
                "the MLP's hidden widths {:?} hold a zero",
                own.hidden
            )));
        }
        Ok(())
    }

    fn condition(&self, augmentation: crate::augment::Augmentation) -> String {
        // The paper's policy came first: its directories are the augmentation alone.
        augmentation.to_string()
    }

    fn train_each(
        &self,
        data: &Dataset,
        settings: &PolicySettings,
        layout: &InputLayout,
        configs: &[TrainConfig],
        engine: Engine,
        observer: Observer,
        finish: &(dyn Fn(usize, TrainedPolicy) -> Result<()> + Sync),
    ) -> Result<()> {
        let shape = settings.read::<MlpSettings>(NAME)?.shape(layout);
        train_each_on(
            data,
            &shape,
            configs,
            engine,
            observer,
            &|index, trained| {
                let policy = Box::new(trained.mlp);
                finish(
                    index,
                    TrainedPolicy::new(policy, trained.curve, trained.seconds),
                )
            },
        )?;
        Ok(())
    }

    fn read_weights(
        &self,
        path: &Path,
        others: &[(&'static str, String)],
    ) -> Result<Box<dyn Policy>> {
        Ok(Box::new(Mlp::load_naming(path, others)?.0))
    }
}
