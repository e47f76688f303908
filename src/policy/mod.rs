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
//! - [`recipe`]: what a run trains with ([`Hyperparameters`]: the shared
//!   recipe around a type's own [`PolicySettings`]) and on ([`InputLayout`]).
//! - [`mlp_engine`]: the MLP's trainer, one seed or several side by side.
//! - [`kind`]: the seam of policy types ([`PolicyType`], and [`PolicyKind`],
//!   the handle the rest of pvrkit holds).
//! - [`types`]: the registry of policy types, one file each (listed in its `ALL`):
//!   lookups by name, every type's CLI options ([`PolicyArgs`]).
//! - [`train`]: behaviour cloning from the feature cache (`pvrkit train`):
//!   the policy inputs, run directories, `run.json`, and a trained policy
//!   acting step by step from features.
//! - [`act`]: a trained policy acting from camera frames (encoder included).

pub mod act;
pub mod candle_mlp;
pub mod chunks;
pub mod device;
pub mod kind;
pub mod mlp;
pub mod mlp_engine;
pub mod recipe;
pub mod seam;
pub mod train;
pub mod training;
pub mod transformer;
pub mod types;
mod weights_file;

pub use chunks::ChunkExecution;
pub use device::{DeviceRequest, Engine};
pub use kind::{PolicyKind, PolicyType};
pub use mlp::{Mlp, MlpConfig, MlpShape, OutputActivation, Trainer};
pub use mlp_engine::{train_each, train_each_on, train_many, train_regressor, Trained};
pub use recipe::{Hyperparameters, InputLayout, PolicySettings};
pub use seam::Policy;
pub use train::{check_cache, FeaturePolicy, Run, RunInfo};
pub use training::{Batch, Dataset, Learner, LossPoint, Sampling, TrainConfig, TrainedPolicy};
pub use transformer::{CausalTransformer, TransformerShape};
pub use types::PolicyArgs;
