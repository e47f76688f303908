//! The causal transformer policy (paper §V-C, Table II: "CT"): one pre-LayerNorm
//! causal self-attention block over a window of the last `context` steps, which
//! predicts the next `chunk` actions at every position. Built and trained with
//! candle (autograd and `AdamW` with weight decay 0, i.e. Adam) on any candle
//! device.
//!
//! One step's token is its policy input row `[features, proprio, augmentation]`
//! (`train::push_input`, the MLP's row):
//!
//! ```text
//! t_p  = embed(LayerNorm(x_p)) + position[p]        p = slot inside the window
//! h    = t + SelfAttention(norm1(t))                 causal, 4 heads
//! h    = h + linear2(GELU(linear1(norm2(h))))
//! y_p  = tanh(head(final_norm(h_p)))                 chunk × 4 actions
//! ```
//!
//! This is `nn.TransformerEncoderLayer(norm_first=True, activation="gelu")` between
//! an input LayerNorm + embedding and a final LayerNorm + head; the tensors carry
//! that module's state-dict names (`block.self_attn.in_proj_weight`, …), and
//! `scripts/fixtures/make_transformer_fixture.py` checks the definition against
//! PyTorch (see the tests). The position embedding is over the slot inside the
//! window only, so TE stays the one signal of where a step is in its episode.
//!
//! Windows shorter than `context` (the first steps of an episode) sit at the end
//! of their slots after zero padding (`engine::Batch`); a query attends to the
//! keys at or before it that are real steps, and always to itself (so a padded
//! slot's softmax is defined; its outputs are never used).
//!
//! Training targets ([`chunk_targets`]): at step t, the actions of steps
//! t … t + chunk − 1 and which of them lie inside the episode. The loss is the
//! mean squared error over every real position and every chunk element inside
//! the episode.
//!
//! Acting keeps a rolling window of the last `context` input rows and executes
//! the chunks as [`ChunkExecution`] says.

use std::collections::{HashMap, VecDeque};
use std::ops::Range;
use std::path::Path;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::candle_transformer::CandleTransformer;
use super::engine::{run_steps, Batch, Dataset, Observer, TrainConfig};
use super::transformer_fused::{
    self, Activations, DropoutMasks, Folded, FusedTrainer, Inputs, Offsets,
};
use super::weights_file::{self, bad_weights, WeightsFile};
use super::{Engine, Learner, Policy, PolicyKind, TrainedPolicy};
use crate::cache::ACTION_DIM;
use crate::{defaults, Error, Result};

/// The header entry of a weights file that holds the architecture.
pub const CONFIG_METADATA_KEY: &str = "pvrkit.transformer";

/// What the paper leaves unstated about the CT, with pvrkit's choices as
/// defaults (src/defaults.rs; docs/DEVIATIONS.md).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TransformerShape {
    /// Token width.
    pub width: usize,
    pub heads: usize,
    /// Hidden width of the block's MLP, as a multiple of `width`.
    pub mlp_ratio: usize,
    /// Dropout on the two residual branches while training (0: none).
    pub dropout: f32,
    /// Steps per window (the paper: 12).
    pub context: usize,
    /// Actions predicted per position (the paper: 12).
    pub chunk: usize,
}

impl TransformerShape {
    /// The paper's context and chunk (12, 12) with pvrkit's width 256, 4 heads, MLP ×4, no dropout.
    pub fn paper() -> Self {
        TransformerShape {
            width: defaults::CT_WIDTH,
            heads: defaults::CT_HEADS,
            mlp_ratio: defaults::CT_MLP_RATIO,
            dropout: defaults::CT_DROPOUT,
            context: defaults::CT_CONTEXT,
            chunk: defaults::CT_CHUNK,
        }
    }

    /// [`TransformerShape::paper`] with the sizes given (a CLI's or a study file's options).
    pub fn paper_with(
        context: Option<usize>,
        chunk: Option<usize>,
        width: Option<usize>,
        heads: Option<usize>,
        mlp_ratio: Option<usize>,
        dropout: Option<f32>,
    ) -> Self {
        let paper = Self::paper();
        TransformerShape {
            context: context.unwrap_or(paper.context),
            chunk: chunk.unwrap_or(paper.chunk),
            width: width.unwrap_or(paper.width),
            heads: heads.unwrap_or(paper.heads),
            mlp_ratio: mlp_ratio.unwrap_or(paper.mlp_ratio),
            dropout: dropout.unwrap_or(paper.dropout),
        }
    }

    pub fn check(&self) -> Result<()> {
        let bad = |what: String| Err(Error::InvalidArgument(what));
        if self.width == 0 || self.heads == 0 || self.mlp_ratio == 0 {
            return bad(format!(
                "--width ({}), --heads ({}) and --mlp-ratio ({}) must be at least 1",
                self.width, self.heads, self.mlp_ratio
            ));
        }
        if self.width % self.heads != 0 {
            return bad(format!(
                "--width {} is not a multiple of --heads {}",
                self.width, self.heads
            ));
        }
        if self.context == 0 || self.chunk == 0 {
            return bad(format!(
                "--context ({}) and --chunk ({}) must be at least 1",
                self.context, self.chunk
            ));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return bad(format!("--dropout {} is not in [0, 1)", self.dropout));
        }
        Ok(())
    }
}

/// The whole architecture: the shape and the sizes of the data.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TransformerConfig {
    pub input_dim: usize,
    pub action_dim: usize,
    #[serde(flatten)]
    pub shape: TransformerShape,
}

impl TransformerConfig {
    fn check(&self) -> Result<()> {
        if self.input_dim == 0 || self.action_dim == 0 {
            return Err(Error::InvalidArgument(format!(
                "a transformer of {} inputs and {} outputs per step",
                self.input_dim, self.action_dim
            )));
        }
        self.shape.check()
    }

    pub(super) fn head_outputs(&self) -> usize {
        self.shape.chunk * self.action_dim
    }

    /// Every parameter's name and shape, in a fixed order (the order the
    /// seeded initialisation draws them in).
    pub fn parameter_shapes(&self) -> Vec<(String, Vec<usize>)> {
        let (d, e) = (self.input_dim, self.shape.width);
        let hidden = e * self.shape.mlp_ratio;
        let mut shapes = vec![
            ("input_norm.weight", vec![d]),
            ("input_norm.bias", vec![d]),
            ("embed.weight", vec![e, d]),
            ("embed.bias", vec![e]),
            ("position", vec![self.shape.context, e]),
            ("block.norm1.weight", vec![e]),
            ("block.norm1.bias", vec![e]),
            ("block.self_attn.in_proj_weight", vec![3 * e, e]),
            ("block.self_attn.in_proj_bias", vec![3 * e]),
            ("block.self_attn.out_proj.weight", vec![e, e]),
            ("block.self_attn.out_proj.bias", vec![e]),
            ("block.norm2.weight", vec![e]),
            ("block.norm2.bias", vec![e]),
            ("block.linear1.weight", vec![hidden, e]),
            ("block.linear1.bias", vec![hidden]),
            ("block.linear2.weight", vec![e, hidden]),
            ("block.linear2.bias", vec![e]),
            ("final_norm.weight", vec![e]),
            ("final_norm.bias", vec![e]),
            ("head.weight", vec![self.head_outputs(), e]),
            ("head.bias", vec![self.head_outputs()]),
        ];
        shapes
            .drain(..)
            .map(|(name, shape)| (name.to_string(), shape))
            .collect()
    }
}

/// How an acting transformer turns its chunks into one action per step.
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
pub enum ChunkExecution {
    /// Re-plan at every step and take the first action of the newest chunk.
    #[default]
    Receding,
    /// Execute a whole chunk, then re-plan.
    OpenLoop,
    /// Re-plan at every step; average every chunk that covers the step, with
    /// exponential weights exp(−0.01·i), i = 0 for the oldest (ACT).
    TemporalEnsemble,
}

impl std::fmt::Display for ChunkExecution {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            ChunkExecution::Receding => "receding",
            ChunkExecution::OpenLoop => "open-loop",
            ChunkExecution::TemporalEnsemble => "temporal-ensemble",
        })
    }
}

/// A trained causal transformer, acting step by step.
#[derive(Clone, Debug)]
pub struct CausalTransformer {
    config: TransformerConfig,
    offsets: Offsets,
    /// Every parameter, flat, in `parameter_shapes` order.
    params: Vec<f32>,
    /// The embedding as the forward pass uses it (computed once: acting does not change it).
    folded: Folded,
    execution: ChunkExecution,
    acting: ActingState,
}

/// What an acting transformer remembers of its episode.
#[derive(Clone, Debug, Default)]
struct ActingState {
    /// The last `context` input rows, oldest first.
    window: VecDeque<Vec<f32>>,
    /// Open loop: the rest of the chunk being executed.
    queued: VecDeque<[f32; ACTION_DIM]>,
    /// Temporal ensemble: the chunks that still cover a coming step, oldest
    /// first, each with the step it was predicted at.
    chunks: VecDeque<(usize, Vec<f32>)>,
    step: usize,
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
            execution: ChunkExecution::default(),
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
        transformer_fused::forward(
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
        let other = [(
            super::mlp::CONFIG_METADATA_KEY,
            "an mlp policy, not a causal transformer",
        )];
        let file = WeightsFile::read(path, CONFIG_METADATA_KEY, &other)?;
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

    fn action_of(chunk: &[f32], k: usize) -> [f32; ACTION_DIM] {
        let mut action = [0.0; ACTION_DIM];
        action.copy_from_slice(&chunk[k * ACTION_DIM..(k + 1) * ACTION_DIM]);
        action
    }
}

impl Policy for CausalTransformer {
    fn kind(&self) -> PolicyKind {
        PolicyKind::Ct
    }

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
        let scratch = std::mem::take(&mut self.acting.scratch);
        self.acting = ActingState {
            scratch,
            ..ActingState::default()
        };
    }

    fn chunk_execution(&self) -> Option<ChunkExecution> {
        Some(self.execution)
    }

    fn set_chunk_execution(&mut self, execution: ChunkExecution) {
        self.execution = execution;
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
        let step = self.acting.step;
        self.acting.step += 1;
        let chunk = self.config.shape.chunk;
        match self.execution {
            ChunkExecution::Receding => Ok(Self::action_of(&self.plan_chunk()?, 0)),
            ChunkExecution::OpenLoop => {
                if self.acting.queued.is_empty() {
                    let planned = self.plan_chunk()?;
                    self.acting
                        .queued
                        .extend((0..chunk).map(|k| Self::action_of(&planned, k)));
                }
                self.acting.queued.pop_front().ok_or_else(|| {
                    Error::InvalidArgument("the transformer planned an empty chunk".into())
                })
            }
            ChunkExecution::TemporalEnsemble => {
                let planned = self.plan_chunk()?;
                self.acting.chunks.push_back((step, planned));
                while self
                    .acting
                    .chunks
                    .front()
                    .is_some_and(|(made, _)| made + chunk <= step)
                {
                    self.acting.chunks.pop_front();
                }
                let mut action = [0.0f32; ACTION_DIM];
                let mut total = 0.0f32;
                for (i, (made, planned)) in self.acting.chunks.iter().enumerate() {
                    let weight = (-defaults::CT_ENSEMBLE_WEIGHT * i as f32).exp();
                    let own = Self::action_of(planned, step - made);
                    action
                        .iter_mut()
                        .zip(own)
                        .for_each(|(a, o)| *a += weight * o);
                    total += weight;
                }
                action.iter_mut().for_each(|a| *a /= total);
                Ok(action)
            }
        }
    }

    fn clone_box(&self) -> Box<dyn Policy> {
        Box::new(self.clone())
    }

    fn as_any(&self) -> &dyn std::any::Any {
        self
    }
}

/// Samples in `inputs` and `mask`, checked against the config.
/// [`window_count`], and targets laid out as [`chunk_targets`] makes them for every step.
pub(super) fn check_windows(
    config: &TransformerConfig,
    inputs: &[f32],
    targets: &[f32],
    mask: &[f32],
) -> Result<usize> {
    let samples = window_count(config, inputs, mask)?;
    let (w, c, a) = (config.shape.context, config.shape.chunk, config.action_dim);
    if targets.len() != samples * w * c * (a + 1) {
        return Err(Error::InvalidArgument(format!(
            "{} target values for {samples} windows of {w} steps; expected {} \
             (a chunk of {c} actions and their {c} flags per step)",
            targets.len(),
            samples * w * c * (a + 1)
        )));
    }
    Ok(samples)
}

pub(super) fn window_count(
    config: &TransformerConfig,
    inputs: &[f32],
    mask: &[f32],
) -> Result<usize> {
    let (w, d) = (config.shape.context, config.input_dim);
    let samples = mask.len() / w;
    if samples == 0 || mask.len() % w != 0 || inputs.len() != samples * w * d {
        return Err(Error::InvalidArgument(format!(
            "windows of {} input values and {} mask values; the transformer takes \
             windows of {w} steps of {d} values",
            inputs.len(),
            mask.len()
        )));
    }
    Ok(samples)
}

/// The training targets of every row: the actions of the next `chunk` steps
/// from the row's own (row-major `chunk × action_dim`), then `chunk` flags
/// of which lie inside the row's episode (zero actions past its end).
pub fn chunk_targets(
    actions: &[f32],
    action_dim: usize,
    episodes: &[Range<usize>],
    chunk: usize,
) -> Vec<f32> {
    let per_row = chunk * (action_dim + 1);
    let mut out = vec![0.0f32; (actions.len() / action_dim) * per_row];
    for rows in episodes {
        for row in rows.clone() {
            let target = &mut out[row * per_row..(row + 1) * per_row];
            for k in 0..chunk {
                let step = row + k;
                if step >= rows.end {
                    break;
                }
                target[k * action_dim..(k + 1) * action_dim]
                    .copy_from_slice(&actions[step * action_dim..(step + 1) * action_dim]);
                target[chunk * action_dim + k] = 1.0;
            }
        }
    }
    out
}

/// Trains one transformer per config (typically one per seed) on rows of
/// policy inputs and their actions (`data`, with its episodes), one after the
/// other with every core, handing each to `finish` as soon as it is trained.
/// A seed fixes the initial weights (stream 0), the windows (stream 1) and
/// the dropout masks (stream 2).
pub fn train_each<T: Send>(
    data: &Dataset,
    configs: &[TrainConfig],
    shape: TransformerShape,
    engine: Engine,
    observer: Observer,
    finish: &(dyn Fn(usize, TrainedPolicy) -> Result<T> + Sync),
) -> Result<Vec<T>> {
    shape.check()?;
    let device = engine.candle_device()?;
    let targets = chunk_targets(data.targets, data.output_dim, data.episodes, shape.chunk);
    // The fused path standardises every row once (the input LayerNorm's
    // parameter-free part); candle takes the rows as they are.
    let standardised;
    let inputs = match device {
        None => {
            standardised = transformer_fused::standardise(data.inputs, data.input_dim);
            &standardised[..]
        }
        Some(_) => data.inputs,
    };
    let chunked = Dataset::new(
        inputs,
        data.input_dim,
        &targets,
        shape.chunk * (data.output_dim + 1),
    )?
    .with_episodes(data.episodes)?;
    let config = TransformerConfig {
        input_dim: data.input_dim,
        action_dim: data.output_dim,
        shape,
    };
    let one = |index: usize, train: &TrainConfig, threads: usize| {
        let started = Instant::now();
        let initial = CausalTransformer::seeded(config, train.seed)?;
        let mut sample_rng = ChaCha8Rng::seed_from_u64(train.seed);
        sample_rng.set_stream(1);
        let (network, curve) = match &device {
            None => {
                let learner = FusedLearner::new(&initial, train.lr, train.seed, threads)
                    .on_standardised_inputs();
                run_steps(learner, &chunked, train, &mut sample_rng, index, observer)?
            }
            Some(device) => {
                let learner = CandleTransformer::new(&initial, train.lr, train.seed, device)?;
                run_steps(learner, &chunked, train, &mut sample_rng, index, observer)?
            }
        };
        let trained = TrainedPolicy::new(Box::new(network), curve, started.elapsed().as_secs_f64());
        finish(index, trained)
    };
    // As the MLP's engine: with at least as many seeds as cores, the fused path
    // trains them side by side, one core each (the same bits as one after the
    // other: nothing it sums depends on the thread count); candle, one after the other.
    let cores = rayon::current_num_threads();
    if device.is_none() && configs.len() >= 2 && configs.len() >= cores {
        configs
            .par_iter()
            .enumerate()
            .with_max_len(1)
            .map(|(index, train)| one(index, train, 1))
            .collect()
    } else {
        configs
            .iter()
            .enumerate()
            .map(|(index, train)| one(index, train, cores))
            .collect()
    }
}

/// Dropout keep-scales from stream 2 of a seed, the same for every learner:
/// per step, the attention branch's then the MLP branch's (`rows × width` each).
pub(super) struct DropoutDraws {
    p: f32,
    rng: ChaCha8Rng,
}

impl DropoutDraws {
    pub(super) fn new(p: f32, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(2);
        DropoutDraws { p, rng }
    }

    /// 0 with probability p, else 1/(1 − p); `None` without dropout.
    pub(super) fn draw(&mut self, n: usize) -> Option<(Vec<f32>, Vec<f32>)> {
        if self.p <= 0.0 {
            return None;
        }
        let keep = 1.0 / (1.0 - self.p);
        let mut one = || -> Vec<f32> {
            (0..n)
                .map(|_| {
                    if self.rng.random::<f32>() < self.p {
                        0.0
                    } else {
                        keep
                    }
                })
                .collect()
        };
        let attention = one();
        Some((attention, one()))
    }
}

/// The transformer trained on the CPU with the hand-fused passes
/// (`transformer_fused`): the `fused-cpu` engine.
pub struct FusedLearner {
    trainer: FusedTrainer,
    dropout: DropoutDraws,
    /// The windows' inputs come standardised ([`transformer_fused::standardise`]).
    standardised: bool,
}

impl FusedLearner {
    pub fn new(initial: &CausalTransformer, lr: f32, seed: u64, threads: usize) -> Self {
        FusedLearner {
            trainer: FusedTrainer::new(initial.config, initial.params.clone(), lr, threads),
            dropout: DropoutDraws::new(initial.config.shape.dropout, seed),
            standardised: false,
        }
    }

    /// The learner of windows whose rows were standardised beforehand.
    pub fn on_standardised_inputs(self) -> Self {
        FusedLearner {
            standardised: true,
            ..self
        }
    }

    /// One Adam step on windows (inputs, `chunk_targets` rows, step mask).
    pub fn step_on(&mut self, inputs: &[f32], targets: &[f32], mask: &[f32]) -> Result<f32> {
        let config = self.trainer.config;
        let samples = check_windows(&config, inputs, targets, mask)?;
        let w = config.shape.context;
        let masks = self.dropout.draw(samples * w * config.shape.width);
        let dropout = masks
            .as_ref()
            .map(|(attention, mlp)| DropoutMasks { attention, mlp });
        let inputs = if self.standardised {
            Inputs::Standardised(inputs)
        } else {
            Inputs::Raw(inputs)
        };
        Ok(self.trainer.step(inputs, targets, mask, dropout.as_ref()))
    }

    pub fn to_network(&self) -> CausalTransformer {
        CausalTransformer::from_flat(self.trainer.config, self.trainer.params.clone())
    }
}

impl Learner for FusedLearner {
    type Trained = CausalTransformer;

    fn window(&self) -> usize {
        self.trainer.config.shape.context
    }

    fn step(&mut self, batch: &Batch) -> Result<f32> {
        self.step_on(&batch.inputs, &batch.targets, &batch.mask)
    }

    fn finish(self) -> Result<CausalTransformer> {
        Ok(self.to_network())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::encoders::closed_form;
    use crate::policy::engine::Sampling;
    use crate::policy::mlp::OutputActivation;
    use safetensors::tensor::SafeTensors;

    fn small(input_dim: usize) -> TransformerConfig {
        TransformerConfig {
            input_dim,
            action_dim: ACTION_DIM,
            shape: TransformerShape {
                width: 16,
                heads: 2,
                mlp_ratio: 2,
                dropout: 0.0,
                context: 4,
                chunk: 3,
            },
        }
    }

    fn closed_form_network(config: TransformerConfig) -> CausalTransformer {
        let values = config.parameter_shapes().into_iter().map(|(name, shape)| {
            let values = closed_form::values(&name, &shape);
            (name, shape, values)
        });
        CausalTransformer::from_values(config, values).unwrap()
    }

    struct Fixture {
        tensors: HashMap<String, (Vec<usize>, Vec<f32>)>,
        config: TransformerConfig,
        lr: f32,
    }

    /// tests/fixtures/policy/ct_parity.safetensors, made by
    /// scripts/fixtures/make_transformer_fixture.py with PyTorch.
    fn fixture() -> Fixture {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/policy/ct_parity.safetensors");
        let bytes = std::fs::read(&path).unwrap();
        let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
        let meta: serde_json::Value =
            serde_json::from_str(&header.metadata().clone().unwrap()["config"]).unwrap();
        let size = |key: &str| meta[key].as_u64().unwrap() as usize;
        let config = TransformerConfig {
            input_dim: size("input_dim"),
            action_dim: size("action_dim"),
            shape: TransformerShape {
                width: size("width"),
                heads: size("heads"),
                mlp_ratio: size("mlp_hidden") / size("width"),
                dropout: 0.0,
                context: size("context"),
                chunk: size("chunk"),
            },
        };
        let file = SafeTensors::deserialize(&bytes).unwrap();
        let tensors = file
            .tensors()
            .into_iter()
            .map(|(name, view)| {
                let values = view
                    .data()
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect();
                (name, (view.shape().to_vec(), values))
            })
            .collect();
        Fixture {
            tensors,
            config,
            lr: meta["lr"].as_f64().unwrap() as f32,
        }
    }

    fn max_difference(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max)
    }

    /// The fixture's targets in `chunk_targets`' layout: per step the chunk's
    /// actions, then its validity flags.
    fn fixture_targets(fixture: &Fixture) -> Vec<f32> {
        let c = fixture.config.shape.chunk;
        let a = fixture.config.action_dim;
        let actions = &fixture.tensors["target"].1;
        let valid = &fixture.tensors["valid"].1;
        actions
            .chunks_exact(c * a)
            .zip(valid.chunks_exact(c))
            .flat_map(|(actions, valid)| actions.iter().chain(valid).copied())
            .collect()
    }

    #[test]
    fn the_forward_pass_and_one_adam_step_match_pytorch() {
        let fixture = fixture();
        let network = closed_form_network(fixture.config);
        let input = &fixture.tensors["input"].1;
        let mask = &fixture.tensors["mask"].1;
        let output = network.predict(input, mask).unwrap();
        let forward_gap = max_difference(&output, &fixture.tensors["output"].1);
        assert!(forward_gap <= 1e-5, "forward differs by {forward_gap}");

        let targets = fixture_targets(&fixture);
        let mut fused = FusedLearner::new(&network, fixture.lr, 0, 2);
        let mut candle =
            CandleTransformer::new(&network, fixture.lr, 0, &candle_core::Device::Cpu).unwrap();
        let steps = [
            (
                fused.step_on(input, &targets, mask).unwrap(),
                fused.to_network(),
            ),
            (
                candle.step_on(input, &targets, mask).unwrap(),
                candle.to_network().unwrap(),
            ),
        ];
        for (engine, (loss, after)) in ["fused", "candle"].iter().zip(steps) {
            check_one_adam_step(&fixture, engine, loss, &after);
        }
    }

    fn check_one_adam_step(fixture: &Fixture, engine: &str, loss: f32, after: &CausalTransformer) {
        let expected_loss = fixture.tensors["loss"].1[0];
        assert!(
            (loss - expected_loss).abs() <= 1e-5,
            "{engine}: loss {loss} vs {expected_loss}"
        );
        let width = fixture.config.shape.width;
        for (name, _, values) in after.parameter_values() {
            let expected = &fixture.tensors[&format!("after.{name}")].1;
            if name == "block.self_attn.in_proj_bias" {
                // The key bias's gradient is 0 in exact arithmetic (softmax ignores
                // a constant per query), so Adam's first step moves it by an amount
                // set by rounding noise: only within lr of PyTorch's.
                let keys = width..2 * width;
                let gap = max_difference(&values[keys.clone()], &expected[keys.clone()]);
                assert!(gap <= 1.1 * fixture.lr, "{engine}: {name} (keys): {gap}");
                let others: Vec<usize> = (0..values.len()).filter(|i| !keys.contains(i)).collect();
                let pick = |v: &[f32]| others.iter().map(|&i| v[i]).collect::<Vec<_>>();
                let gap = max_difference(&pick(&values), &pick(expected));
                assert!(gap <= 1e-5, "{engine}: {name}: {gap}");
            } else {
                let gap = max_difference(&values, expected);
                assert!(
                    gap <= 1e-5,
                    "{engine}: {name} after one Adam step differs by {gap}"
                );
            }
        }
    }

    #[test]
    fn a_future_step_never_changes_an_earlier_output() {
        let config = small(10);
        let network = CausalTransformer::seeded(config, 3).unwrap();
        let (w, d) = (config.shape.context, config.input_dim);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let inputs: Vec<f32> = (0..2 * w * d)
            .map(|_| rng.random_range(-2.0..2.0))
            .collect();
        let mask = [vec![1.0; w], vec![0.0, 1.0, 1.0, 1.0]].concat();
        let before = network.predict(&inputs, &mask).unwrap();
        let per_position = config.head_outputs();
        for changed in 1..w {
            let mut altered = inputs.clone();
            for s in 0..2 {
                // Not a constant shift: the input LayerNorm would take it away.
                let row = &mut altered[(s * w + changed) * d..(s * w + changed + 1) * d];
                for (k, v) in row.iter_mut().enumerate() {
                    *v += 0.5 * k as f32;
                }
            }
            let after = network.predict(&altered, &mask).unwrap();
            for s in 0..2 {
                for p in 0..w {
                    let at = |o: &[f32]| {
                        o[(s * w + p) * per_position..(s * w + p + 1) * per_position].to_vec()
                    };
                    if p < changed {
                        assert_eq!(
                            at(&before),
                            at(&after),
                            "sample {s}: position {p} saw step {changed}"
                        );
                    } else if p == changed {
                        assert_ne!(at(&before), at(&after), "step {changed} changed nothing");
                    }
                }
            }
        }
    }

    /// Episodes of lengths 9, 14 and 6 whose actions follow from the inputs of
    /// the step and the one before it, so a window helps.
    fn episodes() -> (Vec<f32>, Vec<f32>, Vec<Range<usize>>) {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let (mut inputs, mut actions, mut episodes) = (Vec::new(), Vec::new(), Vec::new());
        for length in [9usize, 14, 6] {
            let start = actions.len() / ACTION_DIM;
            let mut previous = [0.0f32; 6];
            for _ in 0..length {
                let row: [f32; 6] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
                inputs.extend_from_slice(&row);
                actions.extend([
                    (row[0] + previous[1]).tanh() * 0.8,
                    (row[2] * 0.5 - previous[3]).tanh() * 0.8,
                    row[4] * 0.5,
                    previous[5] * 0.5,
                ]);
                previous = row;
            }
            episodes.push(start..start + length);
        }
        (inputs, actions, episodes)
    }

    fn train_config(seed: u64, steps: usize) -> TrainConfig {
        TrainConfig {
            hidden: Vec::new(),
            output_activation: OutputActivation::Tanh,
            steps,
            batch: 16,
            lr: 3e-3,
            seed,
            sampling: Sampling::Uniform,
            log_every: 50,
            transformer: Some(small(6).shape),
            norm_width: None,
        }
    }

    fn train(seeds: &[u64], steps: usize) -> Vec<TrainedPolicy> {
        train_on(seeds, steps, small(6).shape, Engine::FusedCpu)
    }

    fn train_on(
        seeds: &[u64],
        steps: usize,
        shape: TransformerShape,
        engine: Engine,
    ) -> Vec<TrainedPolicy> {
        let (inputs, actions, episodes) = episodes();
        let data = Dataset::new(&inputs, 6, &actions, ACTION_DIM)
            .unwrap()
            .with_episodes(&episodes)
            .unwrap();
        let configs: Vec<TrainConfig> = seeds.iter().map(|&s| train_config(s, steps)).collect();
        train_each(
            &data,
            &configs,
            shape,
            engine,
            &|_, _, _| {},
            &|_, trained| Ok(trained),
        )
        .unwrap()
    }

    fn weights(trained: &TrainedPolicy) -> Vec<f32> {
        trained
            .policy
            .as_any()
            .downcast_ref::<CausalTransformer>()
            .unwrap()
            .params()
            .to_vec()
    }

    #[test]
    fn training_lowers_the_loss_and_a_seed_fixes_the_weights() {
        let runs = train(&[1, 2, 1], 300);
        let curve = &runs[0].curve;
        assert_eq!(curve.len(), 6);
        let (first, last) = (curve[0].loss, curve[5].loss);
        assert!(last < 0.5 * first, "loss {first} → {last}");
        assert_eq!(weights(&runs[0]), weights(&runs[2]));
        assert_ne!(weights(&runs[0]), weights(&runs[1]));
        // Three seeds trained side by side on one core each; alone, on every core: the same bits.
        let alone = train(&[1], 300);
        assert_eq!(weights(&runs[0]), weights(&alone[0]));
    }

    #[test]
    fn the_fused_path_and_candle_agree_after_training_with_dropout() {
        let mut shape = small(6).shape;
        shape.dropout = 0.2;
        let fused = train_on(&[3], 60, shape, Engine::FusedCpu);
        let candle = train_on(&[3], 60, shape, Engine::CandleCpu);
        let initial = CausalTransformer::seeded(small(6), 3).unwrap();
        let moved = max_difference(&weights(&fused[0]), initial.params());
        assert!(moved > 1e-2, "training moved the weights by {moved}");
        // Not the weights themselves: the key bias gets no gradient in exact
        // arithmetic, so Adam walks it by ±lr on rounding noise, differently in
        // each engine — without changing the function.
        let (inputs, _, _) = episodes();
        let windows = &inputs[..4 * 6];
        let mask = [1.0f32; 4];
        let outputs = |trained: &TrainedPolicy| {
            let network = trained
                .policy
                .as_any()
                .downcast_ref::<CausalTransformer>()
                .unwrap();
            network.predict(windows, &mask).unwrap()
        };
        let gap = max_difference(&outputs(&fused[0]), &outputs(&candle[0]));
        assert!(gap <= 1e-4, "fused vs candle outputs after 60 steps: {gap}");
        for (x, y) in fused[0].curve.iter().zip(&candle[0].curve) {
            assert!(
                (x.loss - y.loss).abs() <= 1e-4 * x.loss.max(1e-3),
                "{x:?} vs {y:?}"
            );
        }
    }

    #[test]
    fn a_batch_of_several_shards_gives_the_same_bits_on_any_thread_count() {
        // 150 windows: three shards (64, 64, 22) of the fused learner's step.
        let config = small(6);
        let (w, c) = (config.shape.context, config.shape.chunk);
        let samples = 150;
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let inputs: Vec<f32> = (0..samples * w * 6)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let mask: Vec<f32> = (0..samples * w)
            .map(|i| if i % w < (i / w) % w { 0.0 } else { 1.0 })
            .collect();
        let targets: Vec<f32> = (0..samples * w)
            .flat_map(|_| {
                let actions: Vec<f32> = (0..c * ACTION_DIM)
                    .map(|_| rng.random_range(-0.9..0.9))
                    .collect();
                let valid: Vec<f32> = (0..c).map(|k| if k + 1 < c { 1.0 } else { 0.0 }).collect();
                [actions, valid].concat()
            })
            .collect();
        let network = CausalTransformer::seeded(config, 5).unwrap();
        let trained = |threads: usize| {
            let mut learner = FusedLearner::new(&network, 1e-3, 0, threads);
            let losses: Vec<f32> = (0..3)
                .map(|_| learner.step_on(&inputs, &targets, &mask).unwrap())
                .collect();
            (losses, learner.to_network())
        };
        let (losses, one) = trained(1);
        for threads in [2, 3] {
            let (other_losses, other) = trained(threads);
            assert_eq!(losses, other_losses, "{threads} threads");
            assert_eq!(one.params(), other.params(), "{threads} threads");
        }
        // The shards' summed gradient is the whole batch's: candle's one step agrees.
        let mut fused = FusedLearner::new(&network, 1e-3, 0, 2);
        let mut candle =
            CandleTransformer::new(&network, 1e-3, 0, &candle_core::Device::Cpu).unwrap();
        let fused_loss = fused.step_on(&inputs, &targets, &mask).unwrap();
        let candle_loss = candle.step_on(&inputs, &targets, &mask).unwrap();
        assert!((fused_loss - candle_loss).abs() <= 1e-5 * candle_loss);
        let window = &inputs[..4 * w * 6];
        let outputs = |n: &CausalTransformer| n.predict(window, &mask[..4 * w]).unwrap();
        let gap = max_difference(
            &outputs(&fused.to_network()),
            &outputs(&candle.to_network().unwrap()),
        );
        assert!(gap <= 1e-4, "fused vs candle after one step: {gap}");
    }

    #[test]
    fn chunk_targets_hold_the_next_actions_inside_the_episode() {
        // Two episodes of 3 and 2 steps, 1-d actions equal to the row index.
        let actions = [0.0, 1.0, 2.0, 3.0, 4.0];
        let targets = chunk_targets(&actions, 1, &[0..3, 3..5], 2);
        assert_eq!(
            targets,
            vec![
                0.0, 1.0, 1.0, 1.0, // row 0: actions 0, 1, both inside
                1.0, 2.0, 1.0, 1.0, //
                2.0, 0.0, 1.0, 0.0, // row 2: the episode ends after it
                3.0, 4.0, 1.0, 1.0, //
                4.0, 0.0, 1.0, 0.0,
            ]
        );
    }

    /// The window of the last `context` rows before and at `t`, padded at the front.
    fn offline_chunk(network: &CausalTransformer, rows: &[Vec<f32>], t: usize) -> Vec<f32> {
        let config = network.config;
        let (w, d) = (config.shape.context, config.input_dim);
        let first = (t + 1).saturating_sub(w);
        let pad = w - (t + 1 - first);
        let mut inputs = vec![0.0; w * d];
        let mut mask = vec![0.0; w];
        for (slot, row) in rows[first..=t].iter().enumerate() {
            inputs[(pad + slot) * d..(pad + slot + 1) * d].copy_from_slice(row);
            mask[pad + slot] = 1.0;
        }
        let out = network.predict(&inputs, &mask).unwrap();
        out[(w - 1) * config.head_outputs()..].to_vec()
    }

    #[test]
    fn acting_gives_the_offline_forward_of_the_same_windows() {
        let config = small(6);
        let mut network = CausalTransformer::seeded(config, 8).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let rows: Vec<Vec<f32>> = (0..11)
            .map(|_| (0..6).map(|_| rng.random_range(-1.0..1.0)).collect())
            .collect();
        let chunks: Vec<Vec<f32>> = (0..rows.len())
            .map(|t| offline_chunk(&network, &rows, t))
            .collect();
        let action = |chunk: &[f32], k: usize| chunk[k * 4..(k + 1) * 4].to_vec();
        let c = config.shape.chunk;
        for mode in [
            ChunkExecution::Receding,
            ChunkExecution::OpenLoop,
            ChunkExecution::TemporalEnsemble,
        ] {
            network.set_chunk_execution(mode);
            for _episode in 0..2 {
                Policy::reset(&mut network);
                for (t, row) in rows.iter().enumerate() {
                    let acted = network.act(row).unwrap().to_vec();
                    let expected = match mode {
                        ChunkExecution::Receding => action(&chunks[t], 0),
                        ChunkExecution::OpenLoop => action(&chunks[t - t % c], t % c),
                        ChunkExecution::TemporalEnsemble => {
                            let made: Vec<usize> = (t.saturating_sub(c - 1)..=t).collect();
                            let mut sum = vec![0.0f32; 4];
                            let mut total = 0.0;
                            for (i, &m) in made.iter().enumerate() {
                                let weight = (-0.01 * i as f32).exp();
                                for (s, a) in sum.iter_mut().zip(action(&chunks[m], t - m)) {
                                    *s += weight * a;
                                }
                                total += weight;
                            }
                            sum.iter().map(|s| s / total).collect()
                        }
                    };
                    let gap = max_difference(&acted, &expected);
                    assert!(gap <= 1e-6, "{mode}, step {t}: {acted:?} vs {expected:?}");
                }
            }
        }
    }

    #[test]
    fn weights_files_round_trip_and_the_mlp_reader_names_them() {
        let network = CausalTransformer::seeded(small(6), 5).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("weights.safetensors");
        let metadata = HashMap::from([("pvrkit.task".to_string(), "drawer-open".to_string())]);
        network.save(&path, &metadata).unwrap();
        let (read, read_metadata) = CausalTransformer::load(&path).unwrap();
        assert_eq!(read.config, network.config);
        assert_eq!(read.params(), network.params());
        assert_eq!(read_metadata, metadata);
        let first = std::fs::read(&path).unwrap();
        network.save(&path, &metadata).unwrap();
        assert_eq!(
            first,
            std::fs::read(&path).unwrap(),
            "same weights, same bytes"
        );
        let error = PolicyKind::Mlp.load(&path).unwrap_err().to_string();
        assert!(
            error.contains("weights.safetensors") && error.contains("ct"),
            "{error}"
        );
    }

    #[test]
    fn bad_shapes_are_refused_with_the_option_named() {
        let mut shape = TransformerShape::paper();
        shape.heads = 3;
        assert!(shape.check().unwrap_err().to_string().contains("--heads 3"));
        let mut shape = TransformerShape::paper();
        shape.dropout = 1.0;
        assert!(shape.check().unwrap_err().to_string().contains("--dropout"));
        let mut shape = TransformerShape::paper();
        shape.chunk = 0;
        assert!(shape.check().unwrap_err().to_string().contains("--chunk"));
    }
}
