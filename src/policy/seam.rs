//! The seam every policy type goes through after training: written to and
//! read from a run directory, acting step by step.

use std::collections::HashMap;
use std::path::Path;

use super::chunks::ChunkExecution;
use crate::cache::ACTION_DIM;
use crate::Result;

/// A trained policy: what a run directory's weights file holds, and what acts
/// in an episode. Its inputs are the rows `[features, proprio, augmentation]`
/// the trainer saw (`train::push_input`); the augmentation's own history
/// (FLARE) is the caller's, anything else the policy remembers (a window of
/// past inputs, queued action chunks) is its own, forgotten by [`Policy::reset`].
pub trait Policy: Send + Sync + std::fmt::Debug {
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
    /// Batched rollouts: the actions at the next step of several episodes
    /// side by side, `inputs[i]` being episode `i`'s input row. Episode `i`
    /// has a history of its own, apart from `act`'s and the other episodes'
    /// (all forgotten by [`Policy::reset`]; a call with fewer rows leaves the
    /// later episodes as they are), and gets the very actions `act` would
    /// give it acting alone. The default asks `act` row by row, which is that
    /// only for a policy without history: one that remembers steps overrides it.
    fn act_batch(&mut self, inputs: &[&[f32]]) -> Result<Vec<[f32; ACTION_DIM]>> {
        inputs.iter().map(|input| self.act(input)).collect()
    }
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
