//! The causal transformer policy (§V-C, Table II: "CT") over windows of steps,
//! predicting action chunks; the network and its training are in
//! `policy/transformer/`.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::defaults;
use crate::policy::chunks::check_fits;
use crate::policy::device::Engine;
use crate::policy::kind::{options_of, About, PolicyType};
use crate::policy::mlp::OutputActivation;
use crate::policy::recipe::{Hyperparameters, InputLayout, PolicySettings};
use crate::policy::seam::Policy;
use crate::policy::training::{Dataset, Observer, TrainConfig, TrainedPolicy};
use crate::policy::transformer::config::TransformerShape;
use crate::policy::transformer::learn;
use crate::policy::transformer::network::{CausalTransformer, CONFIG_METADATA_KEY};
use crate::Result;

pub struct CtType;

const NAME: &str = "ct";

static ABOUT: About = About {
    name: NAME,
    title: "CT",
    help: "The causal transformer over windows of steps, predicting action chunks (Table II)",
    describe: "a ct (causal transformer) policy",
    metadata_key: CONFIG_METADATA_KEY,
};

/// The CT's own settings, as run.json records them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CtSettings {
    /// Recorded as every CT run.json has them (no hidden MLP layers; the head
    /// ends in tanh), so older runs read as the same training.
    #[serde(default)]
    pub hidden: Vec<usize>,
    #[serde(default = "tanh")]
    pub output_activation: OutputActivation,
    pub transformer: TransformerShape,
}

fn tanh() -> OutputActivation {
    OutputActivation::Tanh
}

impl CtSettings {
    fn of(shape: TransformerShape) -> Self {
        CtSettings {
            hidden: Vec::new(),
            output_activation: tanh(),
            transformer: shape,
        }
    }
}

/// The CT's sizes, as `pvrkit train` options and a study's `[[policy]]` keys
/// (`context`, `chunk`, …). The paper states context and chunk (12); width,
/// heads, MLP ratio and dropout it leaves open: the defaults are pvrkit's
/// (docs/DEVIATIONS.md).
#[derive(clap::Args, Clone, Debug, Default, Deserialize)]
#[command(next_help_heading = "Causal transformer (--policy ct)")]
#[serde(deny_unknown_fields)]
pub struct CtArgs {
    #[arg(long, value_name = "STEPS", help = format!("Steps per window: the current one and the ones before it [default: {}, the paper's]", defaults::CT_CONTEXT))]
    pub context: Option<usize>,
    #[arg(long, value_name = "ACTIONS", help = format!("Actions predicted at every position, the step's own first [default: {}, the paper's]", defaults::CT_CHUNK))]
    pub chunk: Option<usize>,
    #[arg(long, help = format!("Token width [default: {}; the paper does not say]", defaults::CT_WIDTH))]
    pub width: Option<usize>,
    #[arg(long, help = format!("Attention heads [default: {}; the paper does not say]", defaults::CT_HEADS))]
    pub heads: Option<usize>,
    #[arg(long, help = format!("Hidden width of the block's MLP over the token width [default: {}; the paper does not say]", defaults::CT_MLP_RATIO))]
    pub mlp_ratio: Option<usize>,
    #[arg(long, help = format!("Dropout on the residual branches while training [default: {}; the paper does not say]", defaults::CT_DROPOUT))]
    pub dropout: Option<f32>,
}

impl CtArgs {
    fn shape(&self) -> TransformerShape {
        TransformerShape::paper_with(
            self.context,
            self.chunk,
            self.width,
            self.heads,
            self.mlp_ratio,
            self.dropout,
        )
    }
}

impl PolicyType for CtType {
    fn about(&self) -> &'static About {
        &ABOUT
    }

    /// The paper's (§V-C): Adam 1e-4, batch 128 windows, 0.8M steps, context
    /// and chunk 12; the sizes it leaves open are pvrkit's.
    fn defaults(&self) -> Hyperparameters {
        let settings = PolicySettings::of(&CtSettings::of(TransformerShape::paper()))
            .expect("the CT's settings are JSON fields");
        Hyperparameters {
            steps: defaults::CT_STEPS,
            ..Hyperparameters::shared(
                settings,
                "mse over every real position and every chunk element inside the episode",
                "xavier-uniform matrices, zero biases, LayerNorm 1/0, positions uniform \
                 (std 0.02)",
            )
        }
    }

    fn add_options(&self, command: clap::Command) -> clap::Command {
        <CtArgs as clap::Args>::augment_args(command)
    }

    fn settings_from_options(&self, matches: &clap::ArgMatches) -> Result<PolicySettings> {
        let options: CtArgs = options_of(matches)?;
        PolicySettings::of(&CtSettings::of(options.shape()))
    }

    fn options_given(&self, matches: &clap::ArgMatches) -> Vec<&'static str> {
        let a: CtArgs = options_of(matches).unwrap_or_default();
        [
            (a.context.is_some(), "--context"),
            (a.chunk.is_some(), "--chunk"),
            (a.width.is_some(), "--width"),
            (a.heads.is_some(), "--heads"),
            (a.mlp_ratio.is_some(), "--mlp-ratio"),
            (a.dropout.is_some(), "--dropout"),
        ]
        .into_iter()
        .filter_map(|(given, name)| given.then_some(name))
        .collect()
    }

    fn settings_from_table(
        &self,
        table: toml::Table,
    ) -> std::result::Result<PolicySettings, String> {
        let sizes: CtArgs = table.try_into().map_err(|e| e.to_string())?;
        PolicySettings::of(&CtSettings::of(sizes.shape())).map_err(|e| e.to_string())
    }

    fn check(&self, settings: &PolicySettings) -> Result<()> {
        settings.read::<CtSettings>(NAME)?.transformer.check()
    }

    /// Refuses a chunk or context longer than every demonstration: no
    /// training window or target could be filled.
    fn check_episodes(
        &self,
        settings: &PolicySettings,
        longest: usize,
        source: &Path,
    ) -> Result<()> {
        let shape = settings.read::<CtSettings>(NAME)?.transformer;
        check_fits("--chunk", shape.chunk, longest, source)?;
        check_fits("--context", shape.context, longest, source)
    }

    fn acts_in_chunks(&self) -> bool {
        true
    }

    /// A step's batch is cut into shards of 64 windows, one core each.
    fn training_cores(&self, hyperparameters: &Hyperparameters) -> u32 {
        hyperparameters
            .batch
            .div_ceil(crate::policy::transformer::fused::SHARD_WINDOWS)
            .max(1) as u32
    }

    fn train_each(
        &self,
        data: &Dataset,
        settings: &PolicySettings,
        _layout: &InputLayout,
        configs: &[TrainConfig],
        engine: Engine,
        observer: Observer,
        finish: &(dyn Fn(usize, TrainedPolicy) -> Result<()> + Sync),
    ) -> Result<()> {
        let shape = settings.read::<CtSettings>(NAME)?.transformer;
        learn::train_each(data, configs, shape, engine, observer, finish)?;
        Ok(())
    }

    fn read_weights(
        &self,
        path: &Path,
        others: &[(&'static str, String)],
    ) -> Result<Box<dyn Policy>> {
        Ok(Box::new(CausalTransformer::load_naming(path, others)?.0))
    }
}
