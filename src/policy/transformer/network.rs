//! A trained causal transformer: its weights file and acting step by step.

use std::collections::HashMap;
use std::path::Path;
use std::sync::OnceLock;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::acting::{self, Episode, Scratch, Weights};
use super::config::{window_count, TransformerConfig};
use super::fused::{self, Activations, Folded, Inputs, Offsets};
use crate::cache::ACTION_DIM;
use crate::policy::chunks::ChunkExecution;
use crate::policy::seam::Policy;
use crate::policy::weights_file::{self, bad_weights, WeightsFile};
use crate::{Error, Result};

/// The header entry of a weights file that holds the architecture.
pub const CONFIG_METADATA_KEY: &str = "pvrkit.transformer";

/// A trained causal transformer, acting step by step.
#[derive(Clone, Debug)]
pub struct CausalTransformer {
    pub(super) config: TransformerConfig,
    offsets: Offsets,
    /// Every parameter, flat, in `parameter_shapes` order.
    pub(super) params: Vec<f32>,
    /// The embedding as the forward pass uses it (computed once: acting does not change it).
    folded: Folded,
    /// The weights as acting reads them, made at the first step.
    acting_weights: OnceLock<Weights>,
    acting: ActingState,
}

/// What an acting transformer remembers of its episodes.
#[derive(Clone, Debug, Default)]
struct ActingState {
    /// `act`'s episode.
    episode: Episode,
    /// `act_batch`'s, one per index.
    batch: Vec<Episode>,
    /// The step's buffers, kept from step to step.
    scratch: Scratch,
}

impl CausalTransformer {
    /// A freshly initialised network from `seed` (stream 0 of the seed, as the MLP).
    pub fn seeded(config: TransformerConfig, seed: u64) -> Result<Self> {
        Self::initialised(config, &mut ChaCha8Rng::seed_from_u64(seed))
    }

    /// LayerNorms 1/0, zero biases, Xavier-uniform matrices (PyTorch's
    /// `MultiheadAttention` initialisation, used for every matrix here),
    /// position embeddings uniform with standard deviation 0.02.
    pub fn initialised(config: TransformerConfig, rng: &mut ChaCha8Rng) -> Result<Self> {
        config.check()?;
        let tensors = config.parameter_shapes().into_iter().map(|(name, shape)| {
            let n: usize = shape.iter().product();
            let values: Vec<f32> = if name == "position" {
                let a = 0.02 * 3f32.sqrt();
                (0..n).map(|_| rng.random_range(-a..a)).collect()
            } else if shape.len() == 2 {
                let a = (6.0 / (shape[0] + shape[1]) as f32).sqrt();
                (0..n).map(|_| rng.random_range(-a..a)).collect()
            } else if name.ends_with(".weight") {
                // The LayerNorms' scales.
                vec![1.0; n]
            } else {
                vec![0.0; n]
            };
            (name, shape, values)
        });
        Self::from_values(config, tensors)
    }

    /// A network of the given parameter values (row-major, PyTorch shapes).
    pub fn from_values(
        config: TransformerConfig,
        values: impl IntoIterator<Item = (String, Vec<usize>, Vec<f32>)>,
    ) -> Result<Self> {
        config.check()?;
        let mut given: HashMap<String, (Vec<usize>, Vec<f32>)> = values
            .into_iter()
            .map(|(name, shape, values)| (name, (shape, values)))
            .collect();
        let mut params = Vec::new();
        for (name, shape) in config.parameter_shapes() {
            let (got, values) = given.remove(&name).ok_or_else(|| {
                Error::InvalidArgument(format!("the transformer's {name} is missing"))
            })?;
            if got != shape || values.len() != shape.iter().product::<usize>() {
                return Err(Error::InvalidArgument(format!(
                    "the transformer's {name} is {got:?} with {} values, expected {shape:?}",
                    values.len()
                )));
            }
            params.extend(values);
        }
        if let Some(extra) = given.keys().next() {
            return Err(Error::InvalidArgument(format!(
                "the transformer has no parameter {extra}"
            )));
        }
        Ok(Self::from_flat(config, params))
    }

    /// A network of flat parameters in `parameter_shapes` order (checked length).
    pub(super) fn from_flat(config: TransformerConfig, params: Vec<f32>) -> Self {
        let offsets = Offsets::new(&config);
        debug_assert_eq!(params.len(), offsets.total);
        CausalTransformer {
            folded: Folded::new(&config, &offsets, &params),
            config,
            offsets,
            params,
            acting_weights: OnceLock::new(),
            acting: ActingState::default(),
        }
    }

    /// The flat parameters, in `parameter_shapes` order.
    pub fn params(&self) -> &[f32] {
        &self.params
    }

    pub fn config(&self) -> &TransformerConfig {
        &self.config
    }

    /// Every parameter's name, shape and values.
    pub fn parameter_values(&self) -> Vec<(String, Vec<usize>, Vec<f32>)> {
        let mut next = 0;
        self.config
            .parameter_shapes()
            .into_iter()
            .map(|(name, shape)| {
                let n: usize = shape.iter().product();
                next += n;
                let values = self.params[next - n..next].to_vec();
                (name, shape, values)
            })
            .collect()
    }

    /// The outputs (`samples × context × chunk × action_dim`) for windows of
    /// inputs (`samples × context × input_dim`) and their step mask
    /// (`samples × context`, padding first), without dropout.
    pub fn predict(&self, inputs: &[f32], mask: &[f32]) -> Result<Vec<f32>> {
        let mut scratch = Activations::default();
        self.predict_into(inputs, mask, &mut scratch)?;
        Ok(scratch.output)
    }

    fn predict_into(&self, inputs: &[f32], mask: &[f32], scratch: &mut Activations) -> Result<()> {
        window_count(&self.config, inputs, mask)?;
        fused::forward(
            &self.config,
            &self.offsets,
            &self.params,
            &self.folded,
            Inputs::Raw(inputs),
            mask,
            None,
            scratch,
            1,
        );
        Ok(())
    }

    /// Writes the weights as safetensors (the state-dict names), the
    /// architecture and `metadata` in the header, atomically.
    pub fn save(&self, path: &Path, metadata: &HashMap<String, String>) -> Result<()> {
        let values = self.parameter_values();
        let tensors = values
            .iter()
            .map(|(name, shape, values)| (name.clone(), shape.clone(), values.as_slice()));
        weights_file::write(path, CONFIG_METADATA_KEY, &self.config, metadata, tensors)
    }

    /// Reads weights written by [`CausalTransformer::save`], with the file's metadata.
    pub fn load(path: &Path) -> Result<(Self, HashMap<String, String>)> {
        Self::load_naming(path, &[])
    }

    /// [`CausalTransformer::load`]; a file whose header holds one of
    /// `others`' entries instead is said to hold what it names.
    pub fn load_naming(
        path: &Path,
        others: &[(&str, String)],
    ) -> Result<(Self, HashMap<String, String>)> {
        let file = WeightsFile::read(path, CONFIG_METADATA_KEY, others)?;
        let config: TransformerConfig = file.config(CONFIG_METADATA_KEY)?;
        config
            .check()
            .map_err(|e| bad_weights(path, format!("{CONFIG_METADATA_KEY}: {e}")))?;
        let values = config
            .parameter_shapes()
            .into_iter()
            .map(|(name, shape)| {
                let values = file.tensor(&name, &shape)?;
                Ok((name, shape, values))
            })
            .collect::<Result<Vec<_>>>()?;
        let network = Self::from_values(config, values).map_err(|e| bad_weights(path, e))?;
        Ok((network, file.metadata))
    }

    /// Refuses a row of the wrong width (or a network whose actions are not
    /// [`ACTION_DIM`]-d) before any episode's state moves on.
    fn check_row(&self, input: &[f32]) -> Result<()> {
        if input.len() != self.config.input_dim || self.config.action_dim != ACTION_DIM {
            return Err(Error::InvalidArgument(format!(
                "the transformer takes {}-d input rows and gives {}-d actions; got a row of {}",
                self.config.input_dim,
                self.config.action_dim,
                input.len()
            )));
        }
        Ok(())
    }
}

impl Policy for CausalTransformer {
    fn input_dim(&self) -> usize {
        self.config.input_dim
    }

    fn output_dim(&self) -> usize {
        self.config.action_dim
    }

    fn save(&self, path: &Path, metadata: &HashMap<String, String>) -> Result<()> {
        CausalTransformer::save(self, path, metadata)
    }

    fn reset(&mut self) {
        self.acting.episode.reset();
        self.acting.batch.clear();
    }

    fn chunk_execution(&self) -> Option<ChunkExecution> {
        Some(self.acting.episode.chunks.execution)
    }

    fn set_chunk_execution(&mut self, execution: ChunkExecution) {
        self.acting.episode.chunks.execution = execution;
        for episode in &mut self.acting.batch {
            episode.chunks.execution = execution;
        }
    }

    fn act(&mut self, input: &[f32]) -> Result<[f32; ACTION_DIM]> {
        self.check_row(input)?;
        let (context, chunk) = (self.config.shape.context, self.config.shape.chunk);
        let (config, acting) = (&self.config, &mut self.acting);
        let weights = self
            .acting_weights
            .get_or_init(|| Weights::new(config, &self.offsets, &self.params, &self.folded));
        acting.episode.push(input, context);
        let mut chunks = std::mem::take(&mut acting.episode.chunks);
        let action = chunks.act(chunk, || {
            let planned = acting::plan(
                config,
                weights,
                &mut [&mut acting.episode],
                &mut acting.scratch,
                false,
            );
            Ok(planned.to_vec())
        });
        acting.episode.chunks = chunks;
        action
    }

    /// One pass for every episode that plans at this step (all of them but
    /// open-loop chunks being executed), each episode's matmul rows side by
    /// side: the same bits as `act` one episode at a time.
    fn act_batch(&mut self, inputs: &[&[f32]]) -> Result<Vec<[f32; ACTION_DIM]>> {
        for input in inputs {
            self.check_row(input)?;
        }
        let (context, chunk) = (self.config.shape.context, self.config.shape.chunk);
        let outputs = self.config.head_outputs();
        let execution = self.acting.episode.chunks.execution;
        let (config, acting) = (&self.config, &mut self.acting);
        let weights = self
            .acting_weights
            .get_or_init(|| Weights::new(config, &self.offsets, &self.params, &self.folded));
        if acting.batch.len() < inputs.len() {
            acting
                .batch
                .resize_with(inputs.len(), || Episode::new(execution));
        }
        let episodes = &mut acting.batch[..inputs.len()];
        for (episode, input) in episodes.iter_mut().zip(inputs) {
            episode.push(input, context);
        }
        let planning: Vec<bool> = episodes.iter().map(|e| e.chunks.plans_next()).collect();
        let mut planners: Vec<&mut Episode> = episodes
            .iter_mut()
            .zip(&planning)
            .filter_map(|(episode, plans)| plans.then_some(episode))
            .collect();
        let planned = match planners.is_empty() {
            true => Vec::new(),
            false => {
                acting::plan(config, weights, &mut planners, &mut acting.scratch, true).to_vec()
            }
        };
        let mut plans = planned.chunks_exact(outputs);
        episodes
            .iter_mut()
            .zip(planning)
            .map(|(episode, plans_now)| {
                let plan = if plans_now { plans.next() } else { None };
                episode.chunks.act(chunk, || {
                    plan.map(<[f32]>::to_vec).ok_or_else(|| {
                        Error::InvalidArgument("a chunk was needed but not planned".into())
                    })
                })
            })
            .collect()
    }

    fn clone_box(&self) -> Box<dyn Policy> {
        Box::new(self.clone())
    }

    fn as_any(&self) -> &dyn std::any::Any {
        self
    }
}
