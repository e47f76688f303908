//! Policies on frozen PVR features (paper §III, §V) and the MLP engine they
//! share with the progression probe.
//!
//! - [`mlp`]: the network (LayerNorm → hidden ReLU layers → optional tanh),
//!   its hand-written forward/backward pass, Adam, safetensors files.
//! - [`engine`]: training an MLP on an in-memory regression dataset, one seed
//!   or several side by side, deterministic for a seed.

pub mod engine;
pub mod mlp;

pub use engine::{train_many, train_regressor, Dataset, LossPoint, Sampling, TrainConfig, Trained};
pub use mlp::{Mlp, MlpConfig, OutputActivation, Trainer};
