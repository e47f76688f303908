//! Action chunks: the next steps' actions a policy predicts at once, how its
//! training targets are laid out, and how an acting policy executes them.

use std::ops::Range;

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
