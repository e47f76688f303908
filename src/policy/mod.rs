//! Policies on frozen PVR features (paper §III, §V) and the MLP engine they
//! share with the progression probe.
//!
//! - [`Policy`], [`Learner`], [`PolicyKind`] (this file): the seam every policy
//!   type goes through — trained from the cache, written to and read from a run
//!   directory, acting step by step — and the one place policy types are registered.
//! - [`mlp`]: the network (LayerNorm → hidden ReLU layers → optional tanh),
//!   its hand-written forward/backward pass, Adam, safetensors files: the CPU
//!   fast path.
//! - [`candle_mlp`]: the same network trained with candle's autograd and
//!   optimiser, on any candle device (the GPU path).
//! - [`engine`]: training on an in-memory regression dataset, rows or
//!   windows of consecutive steps, one seed or several side by side,
//!   deterministic for a seed.
//! - [`transformer`]: the causal transformer (CT) over windows of steps,
//!   predicting action chunks; acting with a rolling window.
//! - [`transformer_fused`]: its forward and backward passes on flat buffers,
//!   the CPU fast path; [`candle_transformer`]: the same network on candle's
//!   autograd (the GPU path).
//! - [`act`]: a trained policy acting from camera frames (encoder included).
//! - [`train`]: behaviour cloning from the feature cache (`pvrkit train`):
//!   the policy inputs, run directories, `run.json`, and a trained policy
//!   acting step by step from features.

pub mod act;
pub mod candle_mlp;
pub mod candle_transformer;
pub mod engine;
pub mod mlp;
pub mod train;
pub mod transformer;
pub mod transformer_fused;
mod weights_file;

use std::collections::HashMap;
use std::path::Path;

use crate::cache::ACTION_DIM;
use crate::{Error, Result};

pub use engine::{
    train_each, train_each_on, train_many, train_regressor, Batch, Dataset, LossPoint, Sampling,
    TrainConfig, Trained,
};
pub use mlp::{Mlp, MlpConfig, OutputActivation, Trainer};
pub use train::{check_cache, FeaturePolicy, Run, RunInfo};
pub use transformer::{CausalTransformer, ChunkExecution, TransformerShape};

/// A trained policy: what a run directory's weights file holds, and what acts
/// in an episode. Its inputs are the rows `[features, proprio, augmentation]`
/// the trainer saw (`train::push_input`); the augmentation's own history
/// (FLARE) is the caller's, anything else the policy remembers (a window of
/// past inputs, queued action chunks) is its own, forgotten by [`Policy::reset`].
pub trait Policy: Send + Sync + std::fmt::Debug {
    /// What `run.json`'s `policy` names.
    fn kind(&self) -> PolicyKind;
    /// Values per input row.
    fn input_dim(&self) -> usize;
    /// Values per action.
    fn output_dim(&self) -> usize;
    /// Writes the weights (safetensors, `metadata` in the header), atomically.
    fn save(&self, path: &Path, metadata: &HashMap<String, String>) -> Result<()>;
    /// Forgets the episode's history: called before every episode.
    fn reset(&mut self);
    /// The action at the next step of the episode, given that step's input row.
    fn act(&mut self, input: &[f32]) -> Result<[f32; ACTION_DIM]>;
    /// How the policy executes its action chunks (`None`: it predicts one action per step).
    fn chunk_execution(&self) -> Option<ChunkExecution> {
        None
    }
    /// Chooses how action chunks are executed; a policy without chunks ignores it.
    fn set_chunk_execution(&mut self, _execution: ChunkExecution) {}
    /// A copy behind a new box (so runs and acting policies stay `Clone`).
    fn clone_box(&self) -> Box<dyn Policy>;
    /// For callers that need the concrete network (tests, benchmarks).
    fn as_any(&self) -> &dyn std::any::Any;
}

impl Clone for Box<dyn Policy> {
    fn clone(&self) -> Self {
        self.clone_box()
    }
}

/// A policy being trained: one optimiser step per batch, then the trained
/// policy. The engine draws the batches (rows, or windows of consecutive
/// steps of one episode) and keeps the loss curve.
pub trait Learner {
    type Trained;
    /// Consecutive steps per sample: 1 for a policy of single rows.
    fn window(&self) -> usize;
    /// One optimiser step on `batch`; returns the batch's loss before the update.
    fn step(&mut self, batch: &Batch) -> Result<f32>;
    fn finish(self) -> Result<Self::Trained>;
}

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
        observer: engine::Observer,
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
                transformer::train_each(data, configs, shape, engine, observer, finish)
            }
        }
    }

    /// Reads a weights file written by this kind's [`Policy::save`].
    pub fn load(self, path: &Path) -> Result<Box<dyn Policy>> {
        match self {
            PolicyKind::Mlp => Ok(Box::new(Mlp::load(path)?.0)),
            PolicyKind::Ct => Ok(Box::new(CausalTransformer::load(path)?.0)),
        }
    }
}

/// A trained policy of any kind and how it got there.
#[derive(Debug)]
pub struct TrainedPolicy {
    pub policy: Box<dyn Policy>,
    pub curve: Vec<LossPoint>,
    pub seconds: f64,
}

impl TrainedPolicy {
    pub(crate) fn new(policy: Box<dyn Policy>, curve: Vec<LossPoint>, seconds: f64) -> Self {
        TrainedPolicy {
            policy,
            curve,
            seconds,
        }
    }
}

/// Which implementation trains a policy. Recorded in `run.json` when it is not
/// the fused CPU path (older files, and every CPU run, have no such field).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Engine {
    /// The hand-fused forward/backward and Adam of `mlp.rs`: the CPU default,
    /// bit for bit the same for a seed whatever the thread count.
    #[default]
    FusedCpu,
    /// candle's autograd and optimiser on the CPU (checks the candle path).
    CandleCpu,
    /// candle's autograd and optimiser on the first CUDA GPU (`--features cuda`).
    CandleCuda,
}

/// What `pvrkit train --device` asks for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum DeviceRequest {
    /// A CUDA GPU when pvrkit is built with `--features cuda` and one answers, else the CPU.
    Auto,
    /// The CPU, with the fused fast path.
    Cpu,
    /// CUDA GPU 0, with candle (needs a build with `--features cuda`).
    Cuda,
}

impl std::fmt::Display for DeviceRequest {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            DeviceRequest::Auto => "auto",
            DeviceRequest::Cpu => "cpu",
            DeviceRequest::Cuda => "cuda",
        })
    }
}

impl Engine {
    pub fn is_fused_cpu(&self) -> bool {
        *self == Engine::FusedCpu
    }

    /// The engine for a device request: the fused path on the CPU, candle on a GPU.
    pub fn for_device(request: DeviceRequest) -> Result<Engine> {
        match request {
            DeviceRequest::Cpu => Ok(Engine::FusedCpu),
            DeviceRequest::Auto if cuda_answers() => Ok(Engine::CandleCuda),
            DeviceRequest::Auto => Ok(Engine::FusedCpu),
            DeviceRequest::Cuda => {
                Engine::CandleCuda.candle_device()?;
                Ok(Engine::CandleCuda)
            }
        }
    }

    /// The candle device of a candle engine (`None` for the fused path).
    pub fn candle_device(self) -> Result<Option<candle_core::Device>> {
        match self {
            Engine::FusedCpu => Ok(None),
            Engine::CandleCpu => Ok(Some(candle_core::Device::Cpu)),
            Engine::CandleCuda => cuda_device().map(Some),
        }
    }
}

#[cfg(feature = "cuda")]
fn cuda_device() -> Result<candle_core::Device> {
    candle_core::Device::new_cuda(0).map_err(|source| Error::DeviceUnavailable {
        device: "cuda".into(),
        reason: format!("no CUDA GPU 0 to train on ({source})"),
    })
}

#[cfg(not(feature = "cuda"))]
fn cuda_device() -> Result<candle_core::Device> {
    Err(Error::DeviceUnavailable {
        device: "cuda".into(),
        reason: "this pvrkit was built without CUDA; rebuild it with \
                 `cargo build --release --features cuda` (needs the CUDA toolkit)"
            .into(),
    })
}

fn cuda_answers() -> bool {
    cfg!(feature = "cuda") && cuda_device().is_ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_requests_take_the_fused_path_and_cuda_needs_the_feature() {
        assert_eq!(
            Engine::for_device(DeviceRequest::Cpu).unwrap(),
            Engine::FusedCpu
        );
        if !cfg!(feature = "cuda") {
            assert_eq!(
                Engine::for_device(DeviceRequest::Auto).unwrap(),
                Engine::FusedCpu
            );
            let error = Engine::for_device(DeviceRequest::Cuda)
                .unwrap_err()
                .to_string();
            assert!(error.contains("--features cuda"), "{error}");
        }
    }

    #[test]
    fn run_json_names_policy_and_engine_in_kebab_case() {
        assert_eq!(serde_json::to_string(&PolicyKind::Mlp).unwrap(), "\"mlp\"");
        assert_eq!(
            serde_json::to_string(&Engine::CandleCuda).unwrap(),
            "\"candle-cuda\""
        );
    }
}
