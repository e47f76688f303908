//! Action chunks: the next steps' actions a policy predicts at once, how its
//! training targets are laid out, and how an acting policy executes them.

use std::collections::VecDeque;
use std::ops::Range;

use crate::cache::ACTION_DIM;
use crate::{Error, Result};

/// How an acting policy that predicts chunks turns them into one action per step.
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

/// Refuses a chunk (or a window) of `length` steps longer than every
/// demonstration (`longest` steps, in the cache `source`): no training target
/// or window could be filled. `what`: the option that sets it.
pub fn check_fits(
    what: &str,
    length: usize,
    longest: usize,
    source: &std::path::Path,
) -> Result<()> {
    if length > longest {
        return Err(Error::InvalidArgument(format!(
            "{what} {length} is longer than every demonstration in {} (the longest has \
             {longest} steps)",
            source.display()
        )));
    }
    Ok(())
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

/// What an acting policy remembers of the chunks it predicted in an episode,
/// and how it turns them into the step's action ([`ChunkExecution`]).
#[derive(Clone, Debug, Default)]
pub struct ChunkActor {
    pub execution: ChunkExecution,
    /// Open loop: the rest of the chunk being executed.
    queued: VecDeque<[f32; ACTION_DIM]>,
    /// Temporal ensemble: the chunks that still cover a coming step, oldest
    /// first, each with the step it was predicted at.
    chunks: VecDeque<(usize, Vec<f32>)>,
    step: usize,
}

impl ChunkActor {
    pub fn new(execution: ChunkExecution) -> Self {
        ChunkActor {
            execution,
            ..ChunkActor::default()
        }
    }

    /// Whether the next [`ChunkActor::act`] calls its `plan` (a batch of
    /// episodes plans those that need it, together, beforehand).
    pub fn plans_next(&self) -> bool {
        self.execution != ChunkExecution::OpenLoop || self.queued.is_empty()
    }

    /// Forgets the episode (keeps the execution).
    pub fn reset(&mut self) {
        *self = ChunkActor::new(self.execution);
    }

    /// The action of the episode's next step; `plan` predicts a chunk of
    /// `chunk` actions (row-major) from the policy's state at this step,
    /// called only when the execution needs one.
    pub fn act(
        &mut self,
        chunk: usize,
        plan: impl FnOnce() -> Result<Vec<f32>>,
    ) -> Result<[f32; ACTION_DIM]> {
        let step = self.step;
        self.step += 1;
        match self.execution {
            ChunkExecution::Receding => Ok(action_of(&plan()?, 0)),
            ChunkExecution::OpenLoop => {
                if self.queued.is_empty() {
                    let planned = plan()?;
                    self.queued
                        .extend((0..chunk).map(|k| action_of(&planned, k)));
                }
                self.queued.pop_front().ok_or_else(|| {
                    Error::InvalidArgument("the policy planned an empty chunk".into())
                })
            }
            ChunkExecution::TemporalEnsemble => {
                let planned = plan()?;
                self.chunks.push_back((step, planned));
                while self
                    .chunks
                    .front()
                    .is_some_and(|(made, _)| made + chunk <= step)
                {
                    self.chunks.pop_front();
                }
                let mut action = [0.0f32; ACTION_DIM];
                let mut total = 0.0f32;
                for (i, (made, planned)) in self.chunks.iter().enumerate() {
                    let weight = (-crate::defaults::CT_ENSEMBLE_WEIGHT * i as f32).exp();
                    let own = action_of(planned, step - made);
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
}

/// The `k`-th action of a row-major chunk.
fn action_of(chunk: &[f32], k: usize) -> [f32; ACTION_DIM] {
    let mut action = [0.0; ACTION_DIM];
    action.copy_from_slice(&chunk[k * ACTION_DIM..(k + 1) * ACTION_DIM]);
    action
}
