//! Policies on frozen PVR features (paper §III, §V) and the MLP engine they
//! share with the progression probe.
//!
//! - [`mlp`]: the network (LayerNorm → hidden ReLU layers → optional tanh),
//!   its hand-written forward/backward pass, Adam, safetensors files.
//! - [`engine`]: training an MLP on an in-memory regression dataset, one seed
//!   or several side by side, deterministic for a seed.
//! - [`act`]: a trained policy acting from camera frames (encoder included).
//! - [`train`]: behaviour cloning from the feature cache (`pvrkit train`):
//!   the policy inputs, run directories, `run.json`, and a trained policy
//!   acting step by step from features.

pub mod act;
pub mod engine;
pub mod mlp;
pub mod train;

pub use engine::{
    train_each, train_many, train_regressor, Dataset, LossPoint, Sampling, TrainConfig, Trained,
};
pub use mlp::{Mlp, MlpConfig, OutputActivation, Trainer};
pub use train::{check_cache, FeaturePolicy, Run, RunInfo};
