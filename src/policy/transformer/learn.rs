//! Training the causal transformer: windows of steps and their chunk
//! targets, on the fused CPU passes or on candle.

use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::candle::CandleTransformer;
use super::config::{check_windows, DropoutDraws, TransformerConfig, TransformerShape};
use super::fused::{self, DropoutMasks, FusedTrainer, Inputs};
use super::network::CausalTransformer;
use crate::policy::chunks::chunk_targets;
use crate::policy::device::Engine;
use crate::policy::training::{
    for_each_config, run_steps, Batch, Dataset, Learner, Observer, TrainConfig, TrainedPolicy,
};
use crate::Result;

/// Trains one transformer per config (typically one per seed) on rows of
/// policy inputs and their actions (`data`, with its episodes), one after the
/// other with every core, handing each to `finish` as soon as it is trained.
/// A seed fixes the initial weights (stream 0), the windows (stream 1) and
/// the dropout masks (stream 2).
pub fn train_each<T: Send>(
    data: &Dataset,
    configs: &[TrainConfig],
    shape: TransformerShape,
    engine: Engine,
    observer: Observer,
    finish: &(dyn Fn(usize, TrainedPolicy) -> Result<T> + Sync),
) -> Result<Vec<T>> {
    shape.check()?;
    let device = engine.candle_device()?;
    let targets = chunk_targets(data.targets, data.output_dim, data.episodes, shape.chunk);
    // The fused path standardises every row once (the input LayerNorm's
    // parameter-free part); candle takes the rows as they are.
    let standardised;
    let inputs = match device {
        None => {
            standardised = fused::standardise(data.inputs, data.input_dim);
            &standardised[..]
        }
        Some(_) => data.inputs,
    };
    let chunked = Dataset::new(
        inputs,
        data.input_dim,
        &targets,
        shape.chunk * (data.output_dim + 1),
    )?
    .with_episodes(data.episodes)?;
    let config = TransformerConfig {
        input_dim: data.input_dim,
        action_dim: data.output_dim,
        shape,
    };
    let one = |index: usize, train: &TrainConfig, threads: usize| {
        let started = Instant::now();
        let initial = CausalTransformer::seeded(config, train.seed)?;
        let mut sample_rng = ChaCha8Rng::seed_from_u64(train.seed);
        sample_rng.set_stream(1);
        let (network, curve) = match &device {
            None => {
                let learner = FusedLearner::new(&initial, train.lr, train.seed, threads)
                    .on_standardised_inputs();
                run_steps(learner, &chunked, train, &mut sample_rng, index, observer)?
            }
            Some(device) => {
                let learner = CandleTransformer::new(&initial, train.lr, train.seed, device)?;
                run_steps(learner, &chunked, train, &mut sample_rng, index, observer)?
            }
        };
        let trained = TrainedPolicy::new(Box::new(network), curve, started.elapsed().as_secs_f64());
        finish(index, trained)
    };
    // The fused path's bits do not depend on its thread count; candle trains
    // one seed after the other.
    for_each_config(configs, device.is_none(), one)
}

/// The transformer trained on the CPU with the hand-fused passes
/// (`transformer_fused`): the `fused-cpu` engine.
pub struct FusedLearner {
    trainer: FusedTrainer,
    dropout: DropoutDraws,
    /// The windows' inputs come standardised ([`fused::standardise`]).
    standardised: bool,
}

impl FusedLearner {
    pub fn new(initial: &CausalTransformer, lr: f32, seed: u64, threads: usize) -> Self {
        FusedLearner {
            trainer: FusedTrainer::new(initial.config, initial.params.clone(), lr, threads),
            dropout: DropoutDraws::new(initial.config.shape.dropout, seed),
            standardised: false,
        }
    }

    /// The learner of windows whose rows were standardised beforehand.
    pub fn on_standardised_inputs(self) -> Self {
        FusedLearner {
            standardised: true,
            ..self
        }
    }

    /// One Adam step on windows (inputs, `chunk_targets` rows, step mask).
    pub fn step_on(&mut self, inputs: &[f32], targets: &[f32], mask: &[f32]) -> Result<f32> {
        let config = self.trainer.config;
        let samples = check_windows(&config, inputs, targets, mask)?;
        let w = config.shape.context;
        let masks = self.dropout.draw(samples * w * config.shape.width);
        let dropout = masks
            .as_ref()
            .map(|(attention, mlp)| DropoutMasks { attention, mlp });
        let inputs = if self.standardised {
            Inputs::Standardised(inputs)
        } else {
            Inputs::Raw(inputs)
        };
        Ok(self.trainer.step(inputs, targets, mask, dropout.as_ref()))
    }

    pub fn to_network(&self) -> CausalTransformer {
        CausalTransformer::from_flat(self.trainer.config, self.trainer.params.clone())
    }
}

impl Learner for FusedLearner {
    type Trained = CausalTransformer;

    fn window(&self) -> usize {
        self.trainer.config.shape.context
    }

    fn step(&mut self, batch: &Batch) -> Result<f32> {
        self.step_on(&batch.inputs, &batch.targets, &batch.mask)
    }

    fn finish(self) -> Result<CausalTransformer> {
        Ok(self.to_network())
    }
}
