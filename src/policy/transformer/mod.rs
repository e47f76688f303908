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
//! of their slots after zero padding (`training::Batch`); a query attends to the
//! keys at or before it that are real steps, and always to itself (so a padded
//! slot's softmax is defined; its outputs are never used).
//!
//! Training targets ([`chunk_targets`]): at step t, the actions of steps
//! t … t + chunk − 1 and which of them lie inside the episode. The loss is the
//! mean squared error over every real position and every chunk element inside
//! the episode.
//!
//! Acting keeps a rolling window of the last `context` steps (their
//! embeddings, which do not depend on the slot), computes the newest
//! position alone ([`acting`]), and executes the chunks as
//! [`ChunkExecution`] says; a batch of episodes acts in one pass.
//!
//! The files: [`config`] (shape and sizes, window checks, dropout draws),
//! [`network`] (the trained policy: weights file, acting), [`acting`] (the
//! pass of a step), [`fused`] (the
//! hand-written passes, the CPU fast path), [`candle`] (the same network on
//! candle's autograd, the GPU path), [`learn`] (training either way).

mod acting;
pub mod candle;
pub mod config;
pub mod fused;
pub mod learn;
pub mod network;
#[cfg(test)]
mod tests;

pub use config::{TransformerConfig, TransformerShape};
pub use learn::{train_each, FusedLearner};
pub use network::{CausalTransformer, CONFIG_METADATA_KEY};
