//! Every default of the paper's setting, written once: the subcommands' `--help`
//! defaults, the study file's defaults and the training recipe all read them from
//! here, and the Python recorder receives them on its command line (it has none of
//! its own).

/// The paper's ten MetaWorld tasks (v3 names, without `-v3`).
pub const TASKS: [&str; 10] = [
    "assembly",
    "coffee-pull",
    "button-press-wall",
    "pick-place-wall",
    "bin-picking",
    "drawer-open",
    "peg-insert-side",
    "shelf-place",
    "disassemble",
    "box-close",
];
/// Successful expert demonstrations per task (`train` split).
pub const TRAIN_EPISODES: u32 = 25;
/// Held-out episodes per task (`test` split).
pub const TEST_EPISODES: u32 = 25;
/// The camera the paper's frames come from.
pub const CAMERA: &str = "corner";
/// Square frame size in pixels.
pub const IMAGE_SIZE: u32 = 224;
/// Step budget of an episode, recorded and in closed loop.
pub const MAX_STEPS: u32 = 175;
/// Steps recorded after the first success.
pub const POST_SUCCESS_STEPS: u32 = 0;
/// Render quality: MetaWorld's own rendering.
pub const RENDER: &str = "default";

/// The simulator suite of an archive whose metadata names none (every
/// archive before suites existed): MetaWorld.
pub const SUITE: &str = "metaworld";
/// The Fetch suite's three tasks of the paper's Fig. 7 (gymnasium-robotics).
pub const FETCH_TASKS: [&str; 3] = ["push", "pick-and-place", "reach"];
/// The Fetch suite's camera: a fixed free camera that sees arm, table, block
/// and goals (python/collect/pvrkit_collect/suites/fetch.py).
pub const FETCH_CAMERA: &str = "overview";
/// The Fetch suite's step budget: gymnasium-robotics' own episode length.
pub const FETCH_MAX_STEPS: u32 = 50;

/// Encoding: frames (windows) per forward pass.
pub const ENCODE_BATCH: usize = 32;
/// Encoding: the splits a cache holds.
pub const ENCODE_SPLITS: &[&str] = &["train", "test"];
/// `--splits` of `pvrkit encode` spelled as it parses (the same as `ENCODE_SPLITS`).
pub const ENCODE_SPLITS_ARG: &str = "train,test";
/// A study's encode items: one shard per this many of the archive's episodes
/// (`[encode] shards` sets the count). The paper's 500-episode archive makes
/// 20 shards per PVR, so the slowest video PVR's encode is no longer one
/// ~140 CPU-hour item that bounds a cluster's wall time (docs/BENCHMARKS.md,
/// "The grid's projection").
pub const ENCODE_SHARD_EPISODES: u64 = 25;

/// BC training: Adam steps per seed.
pub const TRAIN_STEPS: usize = 80_000;
/// BC training: frames per batch.
pub const TRAIN_BATCH: usize = 128;
/// BC training: Adam learning rate.
pub const TRAIN_LR: f32 = 1e-4;
/// BC training: seeds 0..TRAIN_SEEDS per condition.
pub const TRAIN_SEEDS: u64 = 5;
/// `--seeds` of `pvrkit train` spelled as it parses (the same seeds as `TRAIN_SEEDS`).
pub const TRAIN_SEEDS_ARG: &str = "0..5";
/// BC training: a loss-curve point every this many steps.
pub const TRAIN_LOG_EVERY: usize = 200;

/// Entanglement metrics: the split measured (the demonstrations).
pub const METRICS_SPLIT: &str = "train";

/// Task-progression probe: the split it is trained on.
pub const PROBE_TRAIN_SPLIT: &str = "train";
/// Task-progression probe: the split its loss is measured on (the held-out seeds).
pub const PROBE_TEST_SPLIT: &str = "test";
/// Task-progression probe: seeds 0..PROBE_SEEDS (the paper does not say; see `--help`).
pub const PROBE_SEEDS: u64 = 3;
/// Task-progression probe: Adam steps per seed.
pub const PROBE_STEPS: usize = 2000;
/// Task-progression probe: frames per batch.
pub const PROBE_BATCH: usize = 128;
/// Task-progression probe: Adam learning rate.
pub const PROBE_LR: f32 = 1e-3;
/// Task-progression probe: hidden layer widths.
pub const PROBE_HIDDEN: &[usize] = &[256];
/// `--hidden` of `pvrkit probe` spelled as it parses (the same as `PROBE_HIDDEN`).
pub const PROBE_HIDDEN_ARG: &str = "256";

/// Causal transformer (CT): steps per window (the paper: 12).
pub const CT_CONTEXT: usize = 12;
/// CT: actions predicted per position (the paper: 12).
pub const CT_CHUNK: usize = 12;
/// CT: token width (the paper does not say; docs/DEVIATIONS.md).
pub const CT_WIDTH: usize = 256;
/// CT: attention heads (the paper does not say).
pub const CT_HEADS: usize = 4;
/// CT: hidden width of the block's MLP over the token width (the paper does not say).
pub const CT_MLP_RATIO: usize = 4;
/// CT: dropout on the residual branches (the paper does not say).
pub const CT_DROPOUT: f32 = 0.0;
/// CT: Adam steps per seed (the paper: 0.8M).
pub const CT_STEPS: usize = 800_000;
/// CT, temporal ensembling: the weight m of exp(−m·i) over overlapping chunks (ACT).
pub const CT_ENSEMBLE_WEIGHT: f32 = 0.01;
/// Closed-loop evaluation: episodes per run, on the test seeds.
pub const EVAL_EPISODES: u32 = 50;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_spelled_out_arguments_say_the_same_as_the_numbers() {
        assert_eq!(TRAIN_SEEDS_ARG, format!("0..{TRAIN_SEEDS}"));
        assert_eq!(ENCODE_SPLITS_ARG, ENCODE_SPLITS.join(","));
        let hidden: Vec<String> = PROBE_HIDDEN.iter().map(usize::to_string).collect();
        assert_eq!(PROBE_HIDDEN_ARG, hidden.join(","));
    }
}
