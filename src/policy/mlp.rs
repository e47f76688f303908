//! The MLP of the paper's policies and of the progression probe, with a
//! hand-written forward and backward pass on flat f32 buffers.
//!
//! Shape: LayerNorm (affine) on the input → Linear → ReLU → … → Linear →
//! optional tanh. Weights are stored as PyTorch stores them (`[out, in]`,
//! row-major) in ONE flat buffer, so Adam updates every parameter in a single
//! pass and a training step allocates nothing once its buffers exist.
//!
//! This is the CPU fast path; `candle_mlp.rs` trains the same network with
//! candle's autograd (the GPU path) and is tested to agree with it.
//! Why not candle's autograd on the CPU: on this MLP it runs at ~0.18× PyTorch;
//! the time goes into graph building, many small ops and allocations around
//! the matmuls. Here every matmul is one `gemm` call writing into a reused
//! buffer (biases accumulate onto pre-filled rows), the element-wise parts are
//! fused loops, and the first layer's backward skips a matmul altogether:
//! with `u = γ⊙x̂ + β` the LayerNorm output and `G = dz₁ᵀ x̂`,
//! `dW₁ = G⊙γ + s⊗β`, `dγ_j = Σ_k W₁[k,j] G[k,j]`, `dβ_j = Σ_k s_k W₁[k,j]`
//! (`s` the bias gradient). So `dz₁·W₁` (as large as the forward matmul) is
//! never formed; the input features are frozen and need no gradient.
//!
//! The loss is the mean squared error over batch × outputs. The paper's policy
//! is a Gaussian with fixed σ = 0.1 whose mean is the network output; its
//! negative log-likelihood is `Σ (a−μ)²/(2σ²) + const`, the MSE times a
//! constant, and Adam's update is invariant to a constant factor on the loss
//! (up to ε), so MSE trains the same policy.

use std::collections::HashMap;
use std::path::Path;

use gemm::Parallelism;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::seam::Policy;
use super::weights_file::{self, WeightsFile};
use crate::cache::ACTION_DIM;
use crate::kernels::gemm::gemm_crate;
use crate::kernels::{lane_sum, simd, Adam, LAYER_NORM_EPS};
use crate::{Error, Result};

/// The safetensors metadata entry holding the [`MlpConfig`] as JSON.
pub const CONFIG_METADATA_KEY: &str = "pvrkit.mlp";

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OutputActivation {
    /// The last linear layer as it is (regression, e.g. the progression probe).
    Identity,
    /// tanh, bounding outputs to (−1, 1) as actions are.
    Tanh,
}

/// The architecture.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct MlpConfig {
    pub input_dim: usize,
    /// Widths of the hidden layers (the paper's policy: 512, 256, 128).
    pub hidden: Vec<usize>,
    pub output_dim: usize,
    pub output_activation: OutputActivation,
    /// The LayerNorm standardises the first `norm_width` inputs only (the
    /// PVR's features, as PVM-Robotics does); the rest enter the first linear
    /// layer as they are, their γ, β held at 1, 0. `None`: the whole row.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub norm_width: Option<usize>,
}

/// The architecture apart from its input and output widths, which the data
/// give: what a trainer is asked for.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct MlpShape {
    pub hidden: Vec<usize>,
    pub output_activation: OutputActivation,
    /// See [`MlpConfig::norm_width`].
    pub norm_width: Option<usize>,
}

impl MlpShape {
    pub fn config(&self, input_dim: usize, output_dim: usize) -> MlpConfig {
        MlpConfig {
            input_dim,
            hidden: self.hidden.clone(),
            output_dim,
            output_activation: self.output_activation,
            norm_width: self.norm_width,
        }
    }
}

impl MlpConfig {
    /// The paper's BC policy head for `input_dim` inputs and `actions` outputs.
    pub fn paper_policy(input_dim: usize, actions: usize) -> Self {
        MlpConfig {
            input_dim,
            hidden: vec![512, 256, 128],
            output_dim: actions,
            output_activation: OutputActivation::Tanh,
            norm_width: None,
        }
    }

    fn check(&self) -> Result<()> {
        if self.input_dim == 0 || self.output_dim == 0 || self.hidden.contains(&0) {
            return Err(Error::InvalidArgument(format!(
                "MLP of input {} → hidden {:?} → output {}: every width must be at least 1",
                self.input_dim, self.hidden, self.output_dim
            )));
        }
        if let Some(width) = self.norm_width {
            if width == 0 || width > self.input_dim {
                return Err(Error::InvalidArgument(format!(
                    "MLP LayerNorm over the first {width} of {} inputs: expected 1 to {}",
                    self.input_dim, self.input_dim
                )));
            }
        }
        Ok(())
    }

    /// How many leading inputs the LayerNorm standardises.
    pub fn normalised_inputs(&self) -> usize {
        self.norm_width.unwrap_or(self.input_dim)
    }

    /// (in, out) of each linear layer.
    fn layer_shapes(&self) -> Vec<(usize, usize)> {
        let mut widths = vec![self.input_dim];
        widths.extend(&self.hidden);
        widths.push(self.output_dim);
        widths.windows(2).map(|w| (w[0], w[1])).collect()
    }
}

/// Where one linear layer lives in the flat parameter buffer.
#[derive(Clone, Copy, Debug)]
struct Slot {
    inputs: usize,
    outputs: usize,
    weight: usize,
    bias: usize,
}

/// Offsets of every parameter: γ at `0..D`, β at `D..2D`, then per layer
/// its weight `[out, in]` and bias `[out]`.
#[derive(Clone, Debug)]
struct Layout {
    input_dim: usize,
    layers: Vec<Slot>,
    len: usize,
}

impl Layout {
    fn new(config: &MlpConfig) -> Self {
        let mut offset = 2 * config.input_dim;
        let layers = config
            .layer_shapes()
            .into_iter()
            .map(|(inputs, outputs)| {
                let slot = Slot {
                    inputs,
                    outputs,
                    weight: offset,
                    bias: offset + inputs * outputs,
                };
                offset = slot.bias + outputs;
                slot
            })
            .collect();
        Layout {
            input_dim: config.input_dim,
            layers,
            len: offset,
        }
    }

    /// Tensor names and ranges, named as a PyTorch `state_dict` would be.
    fn tensors(&self) -> Vec<(String, Vec<usize>, std::ops::Range<usize>)> {
        let d = self.input_dim;
        let mut out = vec![
            ("norm.weight".to_string(), vec![d], 0..d),
            ("norm.bias".to_string(), vec![d], d..2 * d),
        ];
        for (i, slot) in self.layers.iter().enumerate() {
            out.push((
                format!("layers.{i}.weight"),
                vec![slot.outputs, slot.inputs],
                slot.weight..slot.bias,
            ));
            out.push((
                format!("layers.{i}.bias"),
                vec![slot.outputs],
                slot.bias..slot.bias + slot.outputs,
            ));
        }
        out
    }
}

/// The network: its architecture and all parameters in one buffer.
#[derive(Clone, Debug)]
pub struct Mlp {
    config: MlpConfig,
    layout: Layout,
    params: Vec<f32>,
}

impl Mlp {
    /// A freshly initialised network, as PVM-Robotics initialises it:
    /// orthogonal weights (gain 1), zero biases, LayerNorm γ = 1, β = 0.
    pub fn new(config: MlpConfig, rng: &mut ChaCha8Rng) -> Result<Self> {
        config.check()?;
        let layout = Layout::new(&config);
        let mut params = vec![0.0; layout.len];
        params[..config.input_dim].fill(1.0);
        for slot in &layout.layers {
            let weight = orthogonal(slot.outputs, slot.inputs, rng);
            params[slot.weight..slot.bias].copy_from_slice(&weight);
        }
        Ok(Mlp {
            config,
            layout,
            params,
        })
    }

    /// [`Mlp::new`] from a seed.
    pub fn seeded(config: MlpConfig, seed: u64) -> Result<Self> {
        Mlp::new(config, &mut ChaCha8Rng::seed_from_u64(seed))
    }

    pub fn config(&self) -> &MlpConfig {
        &self.config
    }

    /// Every parameter, in the layout of the safetensors file.
    pub fn parameters(&self) -> &[f32] {
        &self.params
    }

    /// A network with the given parameters, laid out as [`Mlp::parameters`]
    /// (how another engine hands its trained weights back).
    pub fn from_parameters(config: MlpConfig, params: Vec<f32>) -> Result<Self> {
        config.check()?;
        let layout = Layout::new(&config);
        if params.len() != layout.len {
            return Err(Error::InvalidArgument(format!(
                "MLP of input {} → hidden {:?} → output {} has {} parameters, got {}",
                config.input_dim,
                config.hidden,
                config.output_dim,
                layout.len,
                params.len()
            )));
        }
        Ok(Mlp {
            config,
            layout,
            params,
        })
    }

    /// Each tensor's PyTorch `state_dict` name, shape and place in [`Mlp::parameters`].
    pub fn named_tensors(&self) -> Vec<(String, Vec<usize>, std::ops::Range<usize>)> {
        self.layout.tensors()
    }

    /// Outputs of `rows` inputs (`inputs` is `rows × input_dim`), single-threaded:
    /// the acting path, one observation at a time.
    pub fn predict(&self, inputs: &[f32]) -> Result<Vec<f32>> {
        let rows = self.rows_of(inputs)?;
        let mut acts = Activations::default();
        forward(
            &self.layout,
            &self.config,
            &self.params,
            inputs,
            rows,
            &mut acts,
            Parallelism::None,
        );
        Ok(acts.output().to_vec())
    }

    fn rows_of(&self, inputs: &[f32]) -> Result<usize> {
        let d = self.config.input_dim;
        if inputs.len() % d != 0 {
            return Err(Error::InvalidArgument(format!(
                "MLP input of {} values is not a whole number of {d}-d rows",
                inputs.len()
            )));
        }
        Ok(inputs.len() / d)
    }

    /// Writes the weights as safetensors (PyTorch state_dict names), with the
    /// architecture and `metadata` in the header, atomically.
    pub fn save(&self, path: &Path, metadata: &HashMap<String, String>) -> Result<()> {
        self.save_under(path, CONFIG_METADATA_KEY, &self.config, metadata)
    }

    /// [`Mlp::save`] with `header` under the entry `key` in place of the
    /// architecture (for policy types built on the MLP, whose header says more).
    pub(super) fn save_under(
        &self,
        path: &Path,
        key: &str,
        header: &impl serde::Serialize,
        metadata: &HashMap<String, String>,
    ) -> Result<()> {
        let tensors = self
            .layout
            .tensors()
            .into_iter()
            .map(|(name, shape, range)| (name, shape, &self.params[range]));
        weights_file::write(path, key, header, metadata, tensors)
    }

    /// Reads weights written by [`Mlp::save`], with the file's metadata.
    pub fn load(path: &Path) -> Result<(Self, HashMap<String, String>)> {
        Self::load_naming(path, &[])
    }

    /// [`Mlp::load`]; a file whose header holds one of `others`' entries
    /// instead is said to hold what it names.
    pub fn load_naming(
        path: &Path,
        others: &[(&str, String)],
    ) -> Result<(Self, HashMap<String, String>)> {
        let file = WeightsFile::read(path, CONFIG_METADATA_KEY, others)?;
        let config: MlpConfig = file.config(CONFIG_METADATA_KEY)?;
        Ok((Self::from_file(&file, config)?, file.metadata))
    }

    /// The tensors of an MLP of `config` in a weights file.
    pub(super) fn from_file(file: &WeightsFile, config: MlpConfig) -> Result<Self> {
        config.check()?;
        let layout = Layout::new(&config);
        let mut params = vec![0.0f32; layout.len];
        for (name, shape, range) in layout.tensors() {
            params[range].copy_from_slice(&file.tensor(&name, &shape)?);
        }
        Ok(Mlp {
            config,
            layout,
            params,
        })
    }
}

/// A `rows × cols` matrix with orthonormal rows (rows ≤ cols) or columns,
/// like `torch.nn.init.orthogonal_`: QR of a Gaussian matrix with the signs
/// fixed so R's diagonal is positive — which is what Gram–Schmidt yields.
fn orthogonal(rows: usize, cols: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
    // Orthonormalise the `short` vectors of length `long` of the tall orientation.
    let (short, long) = if rows <= cols {
        (rows, cols)
    } else {
        (cols, rows)
    };
    let mut vectors: Vec<f64> = (0..short * long).map(|_| gaussian(rng)).collect();
    for i in 0..short {
        let (done, rest) = vectors.split_at_mut(i * long);
        let v = &mut rest[..long];
        for q in done.chunks_exact(long) {
            let dot: f64 = q.iter().zip(v.iter()).map(|(a, b)| a * b).sum();
            v.iter_mut().zip(q).for_each(|(x, q)| *x -= dot * q);
        }
        let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        v.iter_mut().for_each(|x| *x /= norm);
    }
    if rows <= cols {
        vectors.iter().map(|&x| x as f32).collect()
    } else {
        // The vectors are the columns: transpose into row-major `rows × cols`.
        let mut out = vec![0.0; rows * cols];
        for (c, column) in vectors.chunks_exact(long).enumerate() {
            for (r, &x) in column.iter().enumerate() {
                out[r * cols + c] = x as f32;
            }
        }
        out
    }
}

/// A standard normal sample (Box–Muller).
fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>(); // (0, 1]: ln is finite
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

/// What the forward pass keeps for the backward pass.
#[derive(Debug, Default)]
struct Activations {
    /// Normalised inputs x̂ and the LayerNorm output u = γ⊙x̂ + β.
    xhat: Vec<f32>,
    normed: Vec<f32>,
    /// The output of each linear layer after its activation.
    layers: Vec<Vec<f32>>,
}

impl Activations {
    fn output(&self) -> &[f32] {
        self.layers.last().map(Vec::as_slice).unwrap_or(&[])
    }
}

fn forward(
    layout: &Layout,
    config: &MlpConfig,
    params: &[f32],
    inputs: &[f32],
    rows: usize,
    acts: &mut Activations,
    parallelism: Parallelism,
) {
    let d = layout.input_dim;
    let k = config.normalised_inputs();
    acts.xhat.resize(rows * d, 0.0);
    acts.normed.resize(rows * d, 0.0);
    acts.layers.resize_with(layout.layers.len(), Vec::new);
    let (gamma, beta) = (&params[..d], &params[d..2 * d]);
    let (xhat_all, normed_all) = (&mut acts.xhat, &mut acts.normed);
    simd(
        #[inline(always)]
        || {
            for r in 0..rows {
                let x = &inputs[r * d..(r + 1) * d];
                // The statistics of the normalised part; past it x̂ = x (γ, β held at 1, 0).
                let head = &x[..k];
                let mean = lane_sum(head.iter().copied()) / k as f32;
                let var = lane_sum(head.iter().map(|v| (v - mean) * (v - mean))) / k as f32;
                let rstd = 1.0 / (var + LAYER_NORM_EPS).sqrt();
                let xhat = &mut xhat_all[r * d..(r + 1) * d];
                let normed = &mut normed_all[r * d..(r + 1) * d];
                for ((((xh, n), &x), &g), &b) in xhat[..k]
                    .iter_mut()
                    .zip(normed[..k].iter_mut())
                    .zip(head)
                    .zip(&gamma[..k])
                    .zip(&beta[..k])
                {
                    *xh = (x - mean) * rstd;
                    *n = *xh * g + b;
                }
                for ((((xh, n), &x), &g), &b) in xhat[k..]
                    .iter_mut()
                    .zip(normed[k..].iter_mut())
                    .zip(&x[k..])
                    .zip(&gamma[k..])
                    .zip(&beta[k..])
                {
                    *xh = x;
                    *n = x * g + b;
                }
            }
        },
    );
    let last = layout.layers.len() - 1;
    for (l, slot) in layout.layers.iter().enumerate() {
        let mut out = std::mem::take(&mut acts.layers[l]);
        out.resize(rows * slot.outputs, 0.0);
        let bias = &params[slot.bias..slot.bias + slot.outputs];
        out.chunks_exact_mut(slot.outputs)
            .for_each(|row| row.copy_from_slice(bias));
        let input: &[f32] = if l == 0 {
            &acts.normed
        } else {
            &acts.layers[l - 1]
        };
        let weight = &params[slot.weight..slot.bias];
        gemm_crate(
            rows,
            slot.outputs,
            slot.inputs,
            &mut out,
            true,
            input,
            false,
            weight,
            true,
            parallelism,
        );
        if l < last {
            simd(
                #[inline(always)]
                || out.iter_mut().for_each(|v| *v = v.max(0.0)),
            );
        } else if config.output_activation == OutputActivation::Tanh {
            out.iter_mut().for_each(|v| *v = v.tanh());
        }
        acts.layers[l] = out;
    }
}

/// An MLP being trained: the network, Adam's state, and every buffer a step
/// needs, kept from step to step.
pub struct Trainer {
    mlp: Mlp,
    adam: Adam,
    threads: usize,
    acts: Activations,
    grads: Vec<f32>,
    /// Gradient w.r.t. the current layer's pre-activation, and scratch for the next.
    delta: Vec<f32>,
    scratch: Vec<f32>,
}

impl Trainer {
    /// `threads`: how many cores one step may use (1 when several trainers
    /// run side by side). The result does not depend on it.
    pub fn new(mlp: Mlp, lr: f32, threads: usize) -> Self {
        let len = mlp.params.len();
        Trainer {
            mlp,
            adam: Adam::new(lr, len),
            threads: threads.max(1),
            acts: Activations::default(),
            grads: vec![0.0; len],
            delta: Vec::new(),
            scratch: Vec::new(),
        }
    }

    pub fn mlp(&self) -> &Mlp {
        &self.mlp
    }

    pub fn into_mlp(self) -> Mlp {
        self.mlp
    }

    fn parallelism(&self) -> Parallelism {
        if self.threads > 1 {
            Parallelism::Rayon(self.threads)
        } else {
            Parallelism::None
        }
    }

    /// One Adam step on the batch (`inputs` rows × input_dim, `targets`
    /// rows × output_dim); returns the batch's loss before the update.
    pub fn step(&mut self, inputs: &[f32], targets: &[f32]) -> Result<f32> {
        let loss = self.gradients(inputs, targets, None)?;
        self.adam
            .update(&mut self.mlp.params, &self.grads, self.threads);
        Ok(loss)
    }

    /// [`Trainer::step`] with the mean squared error over the target values
    /// whose `mask` (one value per target, 0 or 1) is 1 only — e.g. the
    /// elements of an action chunk inside the episode.
    pub fn step_masked(&mut self, inputs: &[f32], targets: &[f32], mask: &[f32]) -> Result<f32> {
        if mask.len() != targets.len() {
            return Err(Error::InvalidArgument(format!(
                "a mask of {} values for {} targets",
                mask.len(),
                targets.len()
            )));
        }
        let loss = self.gradients(inputs, targets, Some(mask))?;
        self.adam
            .update(&mut self.mlp.params, &self.grads, self.threads);
        Ok(loss)
    }

    /// The loss of a batch and its gradient w.r.t. every parameter (in
    /// `self.grads`, laid out as the parameters).
    fn gradients(&mut self, inputs: &[f32], targets: &[f32], mask: Option<&[f32]>) -> Result<f32> {
        let rows = self.mlp.rows_of(inputs)?;
        let outputs = self.mlp.config.output_dim;
        if rows == 0 || targets.len() != rows * outputs {
            return Err(Error::InvalidArgument(format!(
                "training batch of {rows} rows with {} target values (expected {})",
                targets.len(),
                rows * outputs
            )));
        }
        let parallelism = self.parallelism();
        let threads = self.threads;
        let Trainer {
            mlp,
            acts,
            grads,
            delta,
            scratch,
            ..
        } = self;
        let (layout, params) = (&mlp.layout, &mlp.params);
        forward(layout, &mlp.config, params, inputs, rows, acts, parallelism);

        // Loss and its gradient w.r.t. the last pre-activation.
        let n = match mask {
            None => (rows * outputs) as f32,
            Some(mask) => mask.iter().sum::<f32>().max(1.0),
        };
        let prediction = acts.output();
        let mut loss = 0.0f64;
        delta.resize(rows * outputs, 0.0);
        for (k, ((d, &y), &t)) in delta.iter_mut().zip(prediction).zip(targets).enumerate() {
            let error = match mask {
                None => y - t,
                Some(mask) => mask[k] * (y - t),
            };
            loss += f64::from(error * error);
            *d = 2.0 * error / n;
            if mlp.config.output_activation == OutputActivation::Tanh {
                *d *= 1.0 - y * y;
            }
        }

        for l in (0..layout.layers.len()).rev() {
            let slot = layout.layers[l];
            let (before, rest) = grads.split_at_mut(slot.bias);
            let (lower, grad_weight) = before.split_at_mut(slot.weight);
            let grad_bias = &mut rest[..slot.outputs];
            grad_bias.fill(0.0);
            simd(
                #[inline(always)]
                || {
                    for row in delta.chunks_exact(slot.outputs) {
                        grad_bias.iter_mut().zip(row).for_each(|(g, d)| *g += d);
                    }
                },
            );
            let weight = &params[slot.weight..slot.bias];
            if l > 0 {
                let input = &acts.layers[l - 1];
                gemm_crate(
                    slot.outputs,
                    slot.inputs,
                    rows,
                    grad_weight,
                    false,
                    delta,
                    true,
                    input,
                    false,
                    parallelism,
                );
                // The previous layer's delta: (δ · W) ⊙ relu'(its output).
                scratch.resize(rows * slot.inputs, 0.0);
                gemm_crate(
                    rows,
                    slot.inputs,
                    slot.outputs,
                    scratch,
                    false,
                    delta,
                    false,
                    weight,
                    false,
                    parallelism,
                );
                simd(
                    #[inline(always)]
                    || {
                        scratch
                            .iter_mut()
                            .zip(input)
                            .for_each(|(s, &a)| *s = if a > 0.0 { *s } else { 0.0 })
                    },
                );
                std::mem::swap(delta, scratch);
            } else {
                // G = δᵀ x̂ in dW₁'s place; dW₁, dγ and dβ follow from it.
                gemm_crate(
                    slot.outputs,
                    slot.inputs,
                    rows,
                    grad_weight,
                    false,
                    delta,
                    true,
                    &acts.xhat,
                    false,
                    parallelism,
                );
                let d = layout.input_dim;
                let (gamma, beta) = (&params[..d], &params[d..2 * d]);
                first_layer_gradients(lower, grad_weight, grad_bias, weight, gamma, beta, threads);
                // Inputs past the normalised ones have no γ, β to learn.
                let k = mlp.config.normalised_inputs();
                lower[k..d].fill(0.0);
                lower[d + k..2 * d].fill(0.0);
            }
        }
        Ok((loss / f64::from(n)) as f32)
    }
}

/// The MLP acts on each step's input alone: it has no history to keep.
impl Policy for Mlp {
    fn input_dim(&self) -> usize {
        self.config.input_dim
    }

    fn output_dim(&self) -> usize {
        self.config.output_dim
    }

    fn save(&self, path: &Path, metadata: &HashMap<String, String>) -> Result<()> {
        Mlp::save(self, path, metadata)
    }

    fn reset(&mut self) {}

    fn act(&mut self, input: &[f32]) -> Result<[f32; ACTION_DIM]> {
        let out = self.predict(input)?;
        out.as_slice().try_into().map_err(|_| {
            Error::InvalidArgument(format!(
                "the MLP gave {} values for one input row of {}, not one {ACTION_DIM}-d action",
                out.len(),
                input.len()
            ))
        })
    }

    fn clone_box(&self) -> Box<dyn Policy> {
        Box::new(self.clone())
    }

    fn as_any(&self) -> &dyn std::any::Any {
        self
    }
}

/// Turns `G = δᵀ x̂` (in `grad_weight`, `[out, D]`) into dW₁ = G⊙γ + s⊗β and
/// writes dγ = Σ_k W₁[k,·]⊙G[k,·] and dβ = Σ_k s_k W₁[k,·] into `grad_norm`
/// (`[dγ | dβ]`). Rows are summed in fixed blocks and the blocks in order,
/// so the bits do not depend on the number of threads.
fn first_layer_gradients(
    grad_norm: &mut [f32],
    grad_weight: &mut [f32],
    grad_bias: &[f32],
    weight: &[f32],
    gamma: &[f32],
    beta: &[f32],
    threads: usize,
) {
    const BLOCK_ROWS: usize = 32;
    let d = gamma.len();
    let block = |(b, g_rows): (usize, &mut [f32])| -> Vec<f32> {
        simd(
            #[inline(always)]
            || first_layer_block(b * BLOCK_ROWS, g_rows, grad_bias, weight, gamma, beta),
        )
    };
    let partials: Vec<Vec<f32>> = if threads > 1 {
        grad_weight
            .par_chunks_mut(BLOCK_ROWS * d)
            .enumerate()
            .map(block)
            .collect()
    } else {
        grad_weight
            .chunks_mut(BLOCK_ROWS * d)
            .enumerate()
            .map(block)
            .collect()
    };
    grad_norm.fill(0.0);
    for partial in &partials {
        grad_norm.iter_mut().zip(partial).for_each(|(g, p)| *g += p);
    }
}

/// [`first_layer_gradients`] over the rows `first..` held in `g_rows`;
/// returns this block's `[dγ | dβ]`.
#[inline(always)]
fn first_layer_block(
    first: usize,
    g_rows: &mut [f32],
    grad_bias: &[f32],
    weight: &[f32],
    gamma: &[f32],
    beta: &[f32],
) -> Vec<f32> {
    let d = gamma.len();
    let mut partial = vec![0.0f32; 2 * d];
    let (dgamma, dbeta) = partial.split_at_mut(d);
    for (i, g_row) in g_rows.chunks_exact_mut(d).enumerate() {
        let k = first + i;
        let s = grad_bias[k];
        let w_row = &weight[k * d..(k + 1) * d];
        let terms = dgamma
            .iter_mut()
            .zip(dbeta.iter_mut())
            .zip(g_row.iter_mut().zip(w_row));
        for (((dgamma, dbeta), (g, &w)), (&gamma, &beta)) in terms.zip(gamma.iter().zip(beta)) {
            *dgamma += w * *g;
            *dbeta += s * w;
            *g = *g * gamma + s * beta;
        }
    }
    partial
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny(output_activation: OutputActivation) -> Mlp {
        let config = MlpConfig {
            input_dim: 5,
            hidden: vec![7, 6],
            output_dim: 3,
            output_activation,
            norm_width: None,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut mlp = Mlp::new(config, &mut rng).unwrap();
        // Move γ, β and the biases off their initial 1 / 0 so every term of the gradient shows.
        for p in mlp.params.iter_mut() {
            *p += 0.3 * gaussian(&mut rng) as f32;
        }
        mlp
    }

    fn batch(rows: usize, mlp: &Mlp, seed: u64) -> (Vec<f32>, Vec<f32>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let x = (0..rows * mlp.config.input_dim)
            .map(|_| gaussian(&mut rng) as f32 * 2.0 + 0.5)
            .collect();
        let y = (0..rows * mlp.config.output_dim)
            .map(|_| rng.random::<f32>() * 1.6 - 0.8)
            .collect();
        (x, y)
    }

    fn loss(mlp: &Mlp, x: &[f32], y: &[f32]) -> f64 {
        let out = mlp.predict(x).unwrap();
        out.iter()
            .zip(y)
            .map(|(a, b)| f64::from(a - b).powi(2))
            .sum::<f64>()
            / y.len() as f64
    }

    #[test]
    fn gradients_match_finite_differences() {
        for activation in [OutputActivation::Tanh, OutputActivation::Identity] {
            for threads in [1, 2] {
                let mlp = tiny(activation);
                let (x, y) = batch(4, &mlp, 3);
                let mut trainer = Trainer::new(mlp.clone(), 1e-3, threads);
                let reported = trainer.gradients(&x, &y, None).unwrap();
                assert!((f64::from(reported) - loss(&mlp, &x, &y)).abs() < 1e-5);
                let analytic = trainer.grads.clone();
                let h = 1e-3f32;
                for i in 0..mlp.params.len() {
                    let mut plus = mlp.clone();
                    plus.params[i] += h;
                    let mut minus = mlp.clone();
                    minus.params[i] -= h;
                    let numeric =
                        (loss(&plus, &x, &y) - loss(&minus, &x, &y)) / (2.0 * f64::from(h));
                    let a = f64::from(analytic[i]);
                    assert!(
                        (numeric - a).abs() <= 2e-4 + 1e-2 * a.abs(),
                        "{activation:?}, {threads} thread(s), parameter {i}: analytic {a}, numeric {numeric}"
                    );
                }
            }
        }
    }

    #[test]
    fn a_masked_step_learns_from_the_masked_in_targets_only() {
        let mlp = tiny(OutputActivation::Tanh);
        let (x, y) = batch(4, &mlp, 5);
        let step = |targets: &[f32], mask: Option<&[f32]>| {
            let mut trainer = Trainer::new(mlp.clone(), 1e-2, 1);
            let loss = match mask {
                None => trainer.step(&x, targets).unwrap(),
                Some(mask) => trainer.step_masked(&x, targets, mask).unwrap(),
            };
            (loss, trainer.into_mlp().params)
        };
        // All ones: the plain step, bit for bit.
        assert_eq!(step(&y, Some(&vec![1.0; y.len()])), step(&y, None));
        // The third output masked out: its targets do not matter, the others do.
        let mask: Vec<f32> = (0..y.len())
            .map(|k| if k % 3 == 2 { 0.0 } else { 1.0 })
            .collect();
        let mut other = y.clone();
        other.iter_mut().skip(2).step_by(3).for_each(|t| *t = -*t);
        let (loss, params) = step(&y, Some(&mask));
        assert_eq!(step(&other, Some(&mask)), (loss, params.clone()));
        assert_ne!(step(&other, None).1, step(&y, None).1);
        let out = mlp.predict(&x).unwrap();
        let masked_mse = out
            .iter()
            .zip(&y)
            .zip(&mask)
            .map(|((a, b), m)| f64::from(m * (a - b)).powi(2))
            .sum::<f64>()
            / 8.0;
        assert!(
            (f64::from(loss) - masked_mse).abs() < 1e-6,
            "{loss} vs {masked_mse}"
        );
        let mut trainer = Trainer::new(mlp.clone(), 1e-2, 1);
        assert!(trainer.step_masked(&x, &y, &mask[1..]).is_err());
    }

    #[test]
    fn a_features_only_norm_trains_the_features_norm_alone() {
        // The first 3 of 5 inputs are the features: the LayerNorm is theirs.
        let mut mlp = tiny(OutputActivation::Tanh);
        mlp.config.norm_width = Some(3);
        let (x, y) = batch(4, &mlp, 3);
        let mut trainer = Trainer::new(mlp.clone(), 1e-3, 1);
        trainer.gradients(&x, &y, None).unwrap();
        let analytic = trainer.grads.clone();
        let held = [3, 4, 5 + 3, 5 + 4];
        let h = 1e-3f32;
        for i in 0..mlp.params.len() {
            if held.contains(&i) {
                assert_eq!(analytic[i], 0.0, "γ, β past the features are not learned");
                continue;
            }
            let (mut plus, mut minus) = (mlp.clone(), mlp.clone());
            plus.params[i] += h;
            minus.params[i] -= h;
            let numeric = (loss(&plus, &x, &y) - loss(&minus, &x, &y)) / (2.0 * f64::from(h));
            let a = f64::from(analytic[i]);
            assert!(
                (numeric - a).abs() <= 2e-4 + 1e-2 * a.abs(),
                "parameter {i}: analytic {a}, numeric {numeric}"
            );
        }
        // Scaling the features leaves the output alone; scaling the rest does not.
        let scaled =
            |from: usize, to: usize| -> Vec<f32> {
                x.chunks(5)
                    .flat_map(|row| {
                        row.iter().enumerate().map(move |(j, v)| {
                            if (from..to).contains(&j) {
                                v * 3.0
                            } else {
                                *v
                            }
                        })
                    })
                    .collect()
            };
        let out = mlp.predict(&x).unwrap();
        let features = mlp.predict(&scaled(0, 3)).unwrap();
        let rest = mlp.predict(&scaled(3, 5)).unwrap();
        assert!(out.iter().zip(&features).all(|(a, b)| (a - b).abs() < 1e-4));
        assert!(out.iter().zip(&rest).any(|(a, b)| (a - b).abs() > 1e-3));
        let mut whole = mlp.clone();
        whole.config.norm_width = None;
        let rest_whole = whole.predict(&scaled(3, 5)).unwrap();
        assert_ne!(rest, rest_whole, "the two norms differ");
        mlp.config.norm_width = Some(6);
        assert!(mlp.config.check().is_err());
    }

    #[test]
    fn orthogonal_init_has_orthonormal_rows_or_columns() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for (rows, cols) in [(4, 9), (9, 4), (6, 6)] {
            let w = orthogonal(rows, cols, &mut rng);
            let (short, long, at): (usize, usize, Box<dyn Fn(usize, usize) -> f32>) =
                if rows <= cols {
                    (rows, cols, Box::new(|v, i| w[v * cols + i]))
                } else {
                    (cols, rows, Box::new(|v, i| w[i * cols + v]))
                };
            for a in 0..short {
                for b in 0..short {
                    let dot: f32 = (0..long).map(|i| at(a, i) * at(b, i)).sum();
                    let expected = if a == b { 1.0 } else { 0.0 };
                    assert!(
                        (dot - expected).abs() < 1e-5,
                        "{rows}x{cols}: <{a},{b}> = {dot}"
                    );
                }
            }
        }
        let mlp = Mlp::seeded(MlpConfig::paper_policy(10, 4), 0).unwrap();
        let d = 10;
        assert!(
            mlp.params[..d].iter().all(|&g| g == 1.0)
                && mlp.params[d..2 * d].iter().all(|&b| b == 0.0)
        );
        for slot in &mlp.layout.layers {
            assert!(mlp.params[slot.bias..slot.bias + slot.outputs]
                .iter()
                .all(|&b| b == 0.0));
        }
    }

    #[test]
    fn thread_count_does_not_change_a_bit() {
        let config = MlpConfig::paper_policy(300, 4);
        let run = |threads| {
            let mut trainer = Trainer::new(Mlp::seeded(config.clone(), 5).unwrap(), 1e-3, threads);
            let (x, y) = batch(128, trainer.mlp(), 9);
            for _ in 0..3 {
                trainer.step(&x, &y).unwrap();
            }
            trainer.into_mlp().params
        };
        assert_eq!(run(1), run(2));
    }

    #[test]
    fn weights_round_trip_through_safetensors() {
        let mlp = tiny(OutputActivation::Tanh);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("w.safetensors");
        let metadata = HashMap::from([("seed".to_string(), "3".to_string())]);
        mlp.save(&path, &metadata).unwrap();
        let (loaded, read) = Mlp::load(&path).unwrap();
        assert_eq!(loaded.params, mlp.params);
        assert_eq!(loaded.config, mlp.config);
        assert_eq!(read.get("seed").map(String::as_str), Some("3"));
        let (x, _) = batch(3, &mlp, 1);
        assert_eq!(loaded.predict(&x).unwrap(), mlp.predict(&x).unwrap());
    }

    #[test]
    fn the_same_weights_and_metadata_save_to_the_same_bytes() {
        let mlp = tiny(OutputActivation::Tanh);
        let dir = tempfile::tempdir().unwrap();
        // Each HashMap has its own random iteration order.
        let metadata = || -> HashMap<String, String> {
            (0..12)
                .map(|k| (format!("key{k}"), format!("value{k}")))
                .collect()
        };
        let (a, b) = (
            dir.path().join("a.safetensors"),
            dir.path().join("b.safetensors"),
        );
        mlp.save(&a, &metadata()).unwrap();
        mlp.save(&b, &metadata()).unwrap();
        assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
        let (loaded, read) = Mlp::load(&a).unwrap();
        assert_eq!(loaded.params, mlp.params);
        assert_eq!(read, metadata());
        // The header stays 8-byte aligned and safetensors reads every tensor.
        let bytes = std::fs::read(&a).unwrap();
        let header = u64::from_le_bytes(bytes[..8].try_into().unwrap());
        assert_eq!(header % 8, 0);
        assert!(safetensors::SafeTensors::deserialize(&bytes).is_ok());
    }
}
