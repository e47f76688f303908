//! Training an [`Mlp`] on a regression dataset held in memory: the engine of
//! `pvrkit train --policy mlp` (features → actions) and of the progression
//! probe (features → progress), one seed or several side by side, on the
//! fused CPU path or candle.
//!
//! The initialisation draws from stream 0 of the seed, the batches from
//! stream 1, so a seed fixes the result bit for bit — also across thread
//! counts (see `mlp::Trainer`), which lets several seeds train side by side.

use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::candle_mlp::CandleMlp;
use super::device::Engine;
use super::mlp::{Mlp, MlpShape, Trainer};
use super::training::{
    for_each_config, run_steps, Batch, Dataset, Learner, LossPoint, Observer, TrainConfig,
};
use crate::Result;

/// A trained network and how it got there.
#[derive(Clone, Debug)]
pub struct Trained {
    pub mlp: Mlp,
    pub curve: Vec<LossPoint>,
    pub seconds: f64,
}

/// Trains one network, using up to `threads` cores for each step.
pub fn train_regressor(
    data: &Dataset,
    shape: &MlpShape,
    config: &TrainConfig,
    threads: usize,
    observer: Observer,
) -> Result<Trained> {
    train_one(data, shape, config, threads, 0, observer, None)
}

/// Trains one network per config (typically one per seed). With at least as
/// many configs as cores, the networks train side by side, one core each
/// (small matmuls scale poorly across cores); otherwise one after the other
/// with every core. The results are the same either way.
pub fn train_many(
    data: &Dataset,
    shape: &MlpShape,
    configs: &[TrainConfig],
    observer: Observer,
) -> Result<Vec<Trained>> {
    train_each(data, shape, configs, observer, &|_, trained| Ok(trained))
}

/// [`train_many`], handing each network to `finish` (with its config's
/// index) as soon as it is trained — e.g. to save it before the others end.
pub fn train_each<T: Send>(
    data: &Dataset,
    shape: &MlpShape,
    configs: &[TrainConfig],
    observer: Observer,
    finish: &(dyn Fn(usize, Trained) -> Result<T> + Sync),
) -> Result<Vec<T>> {
    train_each_on(data, shape, configs, Engine::FusedCpu, observer, finish)
}

/// [`train_each`] with the given engine: the fused CPU path, or candle's
/// autograd and optimiser on a candle device (the same network, initialised
/// and fed the same batches from the seed; see `candle_mlp`).
pub fn train_each_on<T: Send>(
    data: &Dataset,
    shape: &MlpShape,
    configs: &[TrainConfig],
    engine: Engine,
    observer: Observer,
    finish: &(dyn Fn(usize, Trained) -> Result<T> + Sync),
) -> Result<Vec<T>> {
    let device = engine.candle_device()?;
    let one = |index: usize, config: &TrainConfig, threads: usize| {
        let trained = train_one(
            data,
            shape,
            config,
            threads,
            index,
            observer,
            device.as_ref(),
        )?;
        finish(index, trained)
    };
    // One GPU: the seeds take turns on it.
    let on_gpu = device.as_ref().is_some_and(|d| !d.is_cpu());
    for_each_config(configs, !on_gpu, one)
}

/// Trains one MLP from its seed, with the fused path (`device` None) or candle on `device`.
fn train_one(
    data: &Dataset,
    shape: &MlpShape,
    config: &TrainConfig,
    threads: usize,
    index: usize,
    observer: Observer,
    device: Option<&candle_core::Device>,
) -> Result<Trained> {
    config.check()?;
    let started = Instant::now();
    let architecture = shape.config(data.input_dim, data.output_dim);
    let mut init_rng = ChaCha8Rng::seed_from_u64(config.seed);
    let mut sample_rng = ChaCha8Rng::seed_from_u64(config.seed);
    sample_rng.set_stream(1);
    let initial = Mlp::new(architecture, &mut init_rng)?;
    let (mlp, curve) = match device {
        None => {
            let learner = Trainer::new(initial, config.lr, threads);
            run_steps(learner, data, config, &mut sample_rng, index, observer)?
        }
        Some(device) => {
            let learner = CandleMlp::new(&initial, config.lr, device)?;
            run_steps(learner, data, config, &mut sample_rng, index, observer)?
        }
    };
    Ok(Trained {
        mlp,
        curve,
        seconds: started.elapsed().as_secs_f64(),
    })
}

impl Learner for Trainer {
    type Trained = Mlp;

    fn window(&self) -> usize {
        1
    }

    fn step(&mut self, batch: &Batch) -> Result<f32> {
        let (inputs, targets) = batch.single_steps("the MLP")?;
        Trainer::step(self, inputs, targets)
    }

    fn finish(self) -> Result<Mlp> {
        Ok(self.into_mlp())
    }
}

#[cfg(test)]
mod tests {
    use std::ops::Range;

    use rand::Rng;

    use super::*;
    use crate::policy::mlp::OutputActivation;
    use crate::policy::training::{BatchSampler, Sampling, WindowSampler};

    /// y = tanh-able smooth function of x, learnable by a small MLP.
    fn problem(rows: usize) -> (Vec<f32>, Vec<f32>) {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let x: Vec<f32> = (0..rows * 6)
            .map(|_| rng.random::<f32>() * 2.0 - 1.0)
            .collect();
        let y: Vec<f32> = x
            .chunks_exact(6)
            .flat_map(|r| [(r[0] * r[1] + r[2]).sin() * 0.8, (r[3] - r[4] * r[5]) * 0.5])
            .collect();
        (x, y)
    }

    fn shape() -> MlpShape {
        MlpShape {
            hidden: vec![32, 16],
            output_activation: OutputActivation::Tanh,
            norm_width: None,
        }
    }

    fn config(seed: u64, sampling: Sampling) -> TrainConfig {
        TrainConfig {
            steps: 600,
            batch: 32,
            lr: 3e-3,
            seed,
            sampling,
            log_every: 100,
        }
    }

    #[test]
    fn the_loss_goes_down_on_a_tiny_problem() {
        let (x, y) = problem(512);
        let data = Dataset::new(&x, 6, &y, 2).unwrap();
        let mse = |mlp: &Mlp| {
            let out = mlp.predict(&x).unwrap();
            out.iter()
                .zip(&y)
                .map(|(a, b)| (a - b) * (a - b))
                .sum::<f32>()
                / y.len() as f32
        };
        for sampling in [Sampling::Uniform, Sampling::Shuffled] {
            let config = config(0, sampling);
            let untrained = mse(&Mlp::seeded(shape().config(6, 2), config.seed).unwrap());
            let trained = train_regressor(&data, &shape(), &config, 1, &|_, _, _| {}).unwrap();
            assert_eq!(trained.curve.len(), 6);
            let (first, last) = (trained.curve[0].loss, trained.curve[5].loss);
            assert!(last < first, "{sampling:?}: curve {first} → {last}");
            let after = mse(&trained.mlp);
            assert!(
                after < 0.2 * untrained,
                "{sampling:?}: MSE {untrained} → {after}"
            );
        }
    }

    #[test]
    fn a_seed_fixes_the_weights_bit_for_bit() {
        let (x, y) = problem(256);
        let data = Dataset::new(&x, 6, &y, 2).unwrap();
        let configs = [
            config(3, Sampling::Uniform),
            config(4, Sampling::Uniform),
            config(3, Sampling::Uniform),
        ];
        let side_by_side = train_many(&data, &shape(), &configs, &|_, _, _| {}).unwrap();
        let alone = train_regressor(&data, &shape(), &configs[0], 2, &|_, _, _| {}).unwrap();
        assert_eq!(
            side_by_side[0].mlp.parameters(),
            side_by_side[2].mlp.parameters()
        );
        assert_eq!(side_by_side[0].mlp.parameters(), alone.mlp.parameters());
        assert_ne!(
            side_by_side[0].mlp.parameters(),
            side_by_side[1].mlp.parameters()
        );
        assert_eq!(side_by_side[0].curve, alone.curve);
    }

    #[test]
    fn windows_stay_in_their_episode_and_every_step_ends_some() {
        // Episodes of 1, 5, 2 and 13 steps; each row's input holds its own index.
        let lengths = [1usize, 5, 2, 13];
        let mut episodes = Vec::new();
        for &length in &lengths {
            let start = episodes.last().map_or(0, |e: &Range<usize>| e.end);
            episodes.push(start..start + length);
        }
        let rows: usize = lengths.iter().sum();
        let x: Vec<f32> = (0..rows).flat_map(|r| [r as f32, 1.0]).collect();
        let y: Vec<f32> = (0..rows).map(|r| r as f32 + 0.5).collect();
        let data = Dataset::new(&x, 2, &y, 1)
            .unwrap()
            .with_episodes(&episodes)
            .unwrap();
        let episode_of = |row: usize| episodes.iter().position(|e| e.contains(&row)).unwrap();
        for sampling in [Sampling::Uniform, Sampling::Shuffled] {
            let draw = |seed: u64| {
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                let mut sampler = WindowSampler::new(sampling, &data, 4).unwrap();
                let mut batch = Batch::new(8, 4, &data);
                let mut windows = Vec::new();
                for _ in 0..40 {
                    batch.fill(&data, &mut sampler, &mut rng);
                    windows.push(batch.clone());
                }
                windows
            };
            let batches = draw(3);
            let mut ends = vec![false; rows];
            for batch in &batches {
                for s in 0..batch.samples {
                    let mask = &batch.mask[s * 4..(s + 1) * 4];
                    let real = mask.iter().filter(|&&m| m == 1.0).count();
                    // Padding first, then the real steps: 0…0 1…1.
                    assert!(mask[4 - real..].iter().all(|&m| m == 1.0) && real >= 1);
                    let row_at = |p: usize| batch.inputs[(s * 4 + p) * 2] as usize;
                    let last = row_at(3);
                    ends[last] = true;
                    let episode = episode_of(last);
                    for p in 0..4 {
                        if mask[p] == 0.0 {
                            assert_eq!(&batch.inputs[(s * 4 + p) * 2..][..2], &[0.0, 0.0]);
                            assert_eq!(batch.targets[s * 4 + p], 0.0);
                        } else {
                            let row = row_at(p);
                            assert_eq!(
                                episode_of(row),
                                episode,
                                "{sampling:?}: window crosses episodes"
                            );
                            assert_eq!(row + 3 - p, last, "consecutive steps");
                            assert_eq!(batch.targets[s * 4 + p], row as f32 + 0.5);
                        }
                    }
                    // As long as the episode allows, up to the window.
                    let wanted = (last + 1 - episodes[episode].start).min(4);
                    assert_eq!(real, wanted);
                }
            }
            assert!(
                ends.iter().all(|&e| e),
                "{sampling:?}: some step ends no window"
            );
            let again = draw(3);
            assert!(
                batches
                    .iter()
                    .zip(&again)
                    .all(|(a, b)| a.inputs == b.inputs && a.mask == b.mask),
                "a seed fixes the windows"
            );
        }
        assert!(Dataset::new(&x, 2, &y, 1)
            .unwrap()
            .with_episodes(&[0..3, 4..rows])
            .is_err());
        let no_episodes = Dataset::new(&x, 2, &y, 1).unwrap();
        assert!(WindowSampler::new(Sampling::Uniform, &no_episodes, 4).is_err());
    }

    #[test]
    fn windows_of_one_are_the_rows_the_row_sampler_draws() {
        // The MLP's batches must not change with the window machinery.
        let (x, y) = problem(50);
        let episodes = [0..20, 20..50];
        let data = Dataset::new(&x, 6, &y, 2)
            .unwrap()
            .with_episodes(&episodes)
            .unwrap();
        for sampling in [Sampling::Uniform, Sampling::Shuffled] {
            let mut a = ChaCha8Rng::seed_from_u64(8);
            let mut b = ChaCha8Rng::seed_from_u64(8);
            let mut rows = BatchSampler::new(sampling, data.rows());
            let mut windows = WindowSampler::new(sampling, &data, 1).unwrap();
            for _ in 0..200 {
                let row = rows.next(&mut a);
                assert_eq!(windows.next(&mut b), row..row + 1);
            }
        }
    }

    #[test]
    fn bad_datasets_and_configs_are_refused() {
        assert!(Dataset::new(&[1.0; 5], 2, &[1.0; 2], 1).is_err());
        assert!(Dataset::new(&[1.0; 4], 2, &[1.0; 3], 1).is_err());
        assert!(Dataset::new(&[], 2, &[], 1).is_err());
        let (x, y) = problem(8);
        let data = Dataset::new(&x, 6, &y, 2).unwrap();
        let mut bad = config(0, Sampling::Uniform);
        bad.lr = f32::NAN;
        assert!(train_regressor(&data, &shape(), &bad, 1, &|_, _, _| {}).is_err());
    }
}
