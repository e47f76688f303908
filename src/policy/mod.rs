//! Policies on frozen PVR features (paper §III, §V) and the MLP engine they
//! share with the progression probe. The files, each importing only those
//! listed before it (no cycles):
//!
//! - [`chunks`]: action chunks — their training targets and how an acting
//!   policy executes them.
//! - [`seam`]: [`Policy`], what every trained policy type is — written to and
//!   read from a run directory, acting step by step.
//! - [`device`]: what trains a policy ([`Engine`]: the fused CPU path or
//!   candle on a device).
//! - [`mlp`]: the network (LayerNorm → hidden ReLU layers → optional tanh),
//!   its hand-written forward/backward pass, safetensors files: the CPU fast
//!   path; [`candle_mlp`]: the same network on candle's autograd (the GPU path).
//! - [`transformer`]: the causal transformer (CT) over windows of steps,
//!   predicting action chunks: its config, network, fused and candle passes,
//!   and its training.
//! - [`training`]: the loop every [`Learner`] shares, on an in-memory dataset
//!   of rows or windows of consecutive steps, deterministic for a seed.
//! - [`mlp_engine`]: the MLP's trainer, one seed or several side by side.
//! - [`registry`]: the policy types ([`PolicyKind`]): how each trains and is
//!   read back.
//! - [`train`]: behaviour cloning from the feature cache (`pvrkit train`):
//!   the policy inputs, run directories, `run.json`, and a trained policy
//!   acting step by step from features.
//! - [`act`]: a trained policy acting from camera frames (encoder included).

pub mod act;
pub mod candle_mlp;
pub mod chunks;
pub mod device;
pub mod mlp;
pub mod mlp_engine;
pub mod registry;
pub mod seam;
pub mod train;
pub mod training;
pub mod transformer;
mod weights_file;

pub use chunks::ChunkExecution;
pub use device::{DeviceRequest, Engine};
pub use mlp::{Mlp, MlpConfig, OutputActivation, Trainer};
pub use mlp_engine::{train_each, train_each_on, train_many, train_regressor, Trained};
pub use registry::PolicyKind;
pub use seam::Policy;
pub use train::{check_cache, FeaturePolicy, Run, RunInfo};
pub use training::{Batch, Dataset, Learner, LossPoint, Sampling, TrainConfig, TrainedPolicy};
pub use transformer::{CausalTransformer, TransformerShape};
