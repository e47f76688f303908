//! A trained causal transformer: its weights file and acting step by step.

use std::collections::{HashMap, VecDeque};
use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::config::{window_count, TransformerConfig};
use super::fused::{self, Activations, Folded, Inputs, Offsets};
use crate::cache::ACTION_DIM;
use crate::policy::chunks::{ChunkActor, ChunkExecution};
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
    acting: ActingState,
}

/// What an acting transformer remembers of its episode.
#[derive(Clone, Debug, Default)]
struct ActingState {
    /// The last `context` input rows, oldest first.
    window: VecDeque<Vec<f32>>,
    /// The chunks predicted so far, executed as its `execution` says.
    chunks: ChunkActor,
    /// The forward pass's buffers, kept from step to step.
    scratch: Activations,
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

    /// The chunk (`chunk × action_dim`) predicted at the newest step of the window.
    fn plan_chunk(&mut self) -> Result<Vec<f32>> {
        let (w, d) = (self.config.shape.context, self.config.input_dim);
        let pad = w - self.acting.window.len();
        let mut inputs = vec![0.0f32; w * d];
        let mut mask = vec![0.0f32; w];
        for (slot, row) in self.acting.window.iter().enumerate() {
            inputs[(pad + slot) * d..(pad + slot + 1) * d].copy_from_slice(row);
            mask[pad + slot] = 1.0;
        }
        let mut scratch = std::mem::take(&mut self.acting.scratch);
        let outcome = self.predict_into(&inputs, &mask, &mut scratch);
        let per_position = self.config.head_outputs();
        let chunk = scratch.output[(w - 1) * per_position..].to_vec();
        self.acting.scratch = scratch;
        outcome.map(|()| chunk)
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
        self.acting.window.clear();
        self.acting.chunks.reset();
    }

    fn chunk_execution(&self) -> Option<ChunkExecution> {
        Some(self.acting.chunks.execution)
    }

    fn set_chunk_execution(&mut self, execution: ChunkExecution) {
        self.acting.chunks.execution = execution;
    }

    fn act(&mut self, input: &[f32]) -> Result<[f32; ACTION_DIM]> {
        if input.len() != self.config.input_dim || self.config.action_dim != ACTION_DIM {
            return Err(Error::InvalidArgument(format!(
                "the transformer takes {}-d input rows and gives {}-d actions; got a row of {}",
                self.config.input_dim,
                self.config.action_dim,
                input.len()
            )));
        }
        if self.acting.window.len() == self.config.shape.context {
            self.acting.window.pop_front();
        }
        self.acting.window.push_back(input.to_vec());
        let chunk = self.config.shape.chunk;
        let mut chunks = std::mem::take(&mut self.acting.chunks);
        let action = chunks.act(chunk, || self.plan_chunk());
        self.acting.chunks = chunks;
        action
    }

    fn clone_box(&self) -> Box<dyn Policy> {
        Box::new(self.clone())
    }

    fn as_any(&self) -> &dyn std::any::Any {
        self
    }
}
