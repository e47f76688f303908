//! Training an [`Mlp`] on a regression dataset held in memory: the engine of
//! `pvrkit train` (features → actions) and of the progression probe
//! (features → progress).
//!
//! Everything random comes from the project's own seeded RNG
//! (`ChaCha8Rng`): the initialisation from stream 0 of the seed, the batches
//! from stream 1, so a seed fixes the result bit for bit — also across thread
//! counts (see `mlp::Trainer`), which lets several seeds train side by side.

use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::mlp::{Mlp, MlpConfig, OutputActivation, Trainer};
use crate::{Error, Result};

/// Rows of inputs and targets, row-major.
#[derive(Clone, Copy, Debug)]
pub struct Dataset<'a> {
    pub inputs: &'a [f32],
    pub targets: &'a [f32],
    pub input_dim: usize,
    pub output_dim: usize,
}

impl<'a> Dataset<'a> {
    pub fn new(
        inputs: &'a [f32],
        input_dim: usize,
        targets: &'a [f32],
        output_dim: usize,
    ) -> Result<Self> {
        let whole = |len: usize, dim: usize| dim > 0 && len % dim == 0;
        if !whole(inputs.len(), input_dim) || !whole(targets.len(), output_dim) {
            return Err(Error::InvalidArgument(format!(
                "dataset of {} input values ({input_dim}-d) and {} target values ({output_dim}-d) is not whole rows",
                inputs.len(),
                targets.len()
            )));
        }
        let data = Dataset {
            inputs,
            targets,
            input_dim,
            output_dim,
        };
        if inputs.len() / input_dim != targets.len() / output_dim {
            return Err(Error::InvalidArgument(format!(
                "dataset has {} input rows but {} target rows",
                inputs.len() / input_dim,
                targets.len() / output_dim
            )));
        }
        if data.rows() == 0 {
            return Err(Error::InvalidArgument(
                "dataset has no rows to train on".into(),
            ));
        }
        Ok(data)
    }

    pub fn rows(&self) -> usize {
        self.inputs.len() / self.input_dim
    }
}

/// How batches are drawn from the rows.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Sampling {
    /// Each row of each batch uniformly at random, with replacement (a replay
    /// buffer, as PVM-Robotics samples its demonstrations).
    Uniform,
    /// Epochs: a fresh permutation of all rows, cut into batches.
    Shuffled,
}

/// Everything that determines a training run besides the data.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainConfig {
    pub hidden: Vec<usize>,
    pub output_activation: OutputActivation,
    pub steps: usize,
    pub batch: usize,
    pub lr: f32,
    pub seed: u64,
    pub sampling: Sampling,
    /// A loss-curve point every this many steps.
    pub log_every: usize,
}

impl TrainConfig {
    fn check(&self) -> Result<()> {
        if self.steps == 0 || self.batch == 0 || self.log_every == 0 {
            return Err(Error::InvalidArgument(format!(
                "steps ({}), batch ({}) and log interval ({}) must be at least 1",
                self.steps, self.batch, self.log_every
            )));
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return Err(Error::InvalidArgument(format!(
                "learning rate {} is not a positive number",
                self.lr
            )));
        }
        Ok(())
    }
}

/// One point of a loss curve: the mean training loss of the batches of
/// steps `step − interval + 1 ..= step`.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LossPoint {
    pub step: usize,
    pub loss: f32,
}

/// A trained network and how it got there.
#[derive(Clone, Debug)]
pub struct Trained {
    pub mlp: Mlp,
    pub curve: Vec<LossPoint>,
    pub seconds: f64,
}

/// Called at every loss-curve point with (index of the config, steps done, loss).
pub type Observer<'a> = &'a (dyn Fn(usize, usize, f32) + Sync);

/// Trains one network, using up to `threads` cores for each step.
pub fn train_regressor(
    data: &Dataset,
    config: &TrainConfig,
    threads: usize,
    observer: Observer,
) -> Result<Trained> {
    train_one(data, config, threads, 0, observer)
}

/// Trains one network per config (typically one per seed). With at least as
/// many configs as cores, the networks train side by side, one core each
/// (small matmuls scale poorly across cores); otherwise one after the other
/// with every core. The results are the same either way.
pub fn train_many(
    data: &Dataset,
    configs: &[TrainConfig],
    observer: Observer,
) -> Result<Vec<Trained>> {
    train_each(data, configs, observer, &|_, trained| Ok(trained))
}

/// [`train_many`], handing each network to `finish` (with its config's
/// index) as soon as it is trained — e.g. to save it before the others end.
pub fn train_each<T: Send>(
    data: &Dataset,
    configs: &[TrainConfig],
    observer: Observer,
    finish: &(dyn Fn(usize, Trained) -> Result<T> + Sync),
) -> Result<Vec<T>> {
    let cores = rayon::current_num_threads();
    let one = |index: usize, config: &TrainConfig, threads: usize| {
        finish(index, train_one(data, config, threads, index, observer)?)
    };
    if configs.len() >= 2 && configs.len() >= cores {
        configs
            .par_iter()
            .enumerate()
            .with_max_len(1)
            .map(|(index, config)| one(index, config, 1))
            .collect()
    } else {
        configs
            .iter()
            .enumerate()
            .map(|(index, config)| one(index, config, cores))
            .collect()
    }
}

fn train_one(
    data: &Dataset,
    config: &TrainConfig,
    threads: usize,
    index: usize,
    observer: Observer,
) -> Result<Trained> {
    config.check()?;
    let started = Instant::now();
    let architecture = MlpConfig {
        input_dim: data.input_dim,
        hidden: config.hidden.clone(),
        output_dim: data.output_dim,
        output_activation: config.output_activation,
    };
    let mut init_rng = ChaCha8Rng::seed_from_u64(config.seed);
    let mut sample_rng = ChaCha8Rng::seed_from_u64(config.seed);
    sample_rng.set_stream(1);
    let mut trainer = Trainer::new(Mlp::new(architecture, &mut init_rng)?, config.lr, threads);
    let mut sampler = BatchSampler::new(config.sampling, data.rows());

    let mut inputs = vec![0.0f32; config.batch * data.input_dim];
    let mut targets = vec![0.0f32; config.batch * data.output_dim];
    let mut curve = Vec::with_capacity(config.steps / config.log_every + 1);
    let (mut sum, mut count) = (0.0f64, 0usize);
    for step in 1..=config.steps {
        for b in 0..config.batch {
            let row = sampler.next(&mut sample_rng);
            let (di, dt) = (data.input_dim, data.output_dim);
            inputs[b * di..(b + 1) * di].copy_from_slice(&data.inputs[row * di..(row + 1) * di]);
            targets[b * dt..(b + 1) * dt].copy_from_slice(&data.targets[row * dt..(row + 1) * dt]);
        }
        let loss = trainer.step(&inputs, &targets)?;
        if !loss.is_finite() {
            return Err(Error::NumericalFailure {
                function: "train",
                reason: format!(
                    "the training loss became {loss} at step {step} (seed {})",
                    config.seed
                ),
            });
        }
        sum += f64::from(loss);
        count += 1;
        if step % config.log_every == 0 || step == config.steps {
            let point = LossPoint {
                step,
                loss: (sum / count as f64) as f32,
            };
            curve.push(point);
            observer(index, step, point.loss);
            (sum, count) = (0.0, 0);
        }
    }
    Ok(Trained {
        mlp: trainer.into_mlp(),
        curve,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// Draws row indices as [`Sampling`] says.
struct BatchSampler {
    sampling: Sampling,
    rows: usize,
    order: Vec<usize>,
    next: usize,
}

impl BatchSampler {
    fn new(sampling: Sampling, rows: usize) -> Self {
        BatchSampler {
            sampling,
            rows,
            order: Vec::new(),
            next: 0,
        }
    }

    fn next(&mut self, rng: &mut ChaCha8Rng) -> usize {
        match self.sampling {
            Sampling::Uniform => rng.random_range(0..self.rows),
            Sampling::Shuffled => {
                if self.next == self.order.len() {
                    self.order = (0..self.rows).collect();
                    // Fisher–Yates, from our RNG (not rand's `shuffle`, whose algorithm may change).
                    for i in (1..self.rows).rev() {
                        let j = rng.random_range(0..=i);
                        self.order.swap(i, j);
                    }
                    self.next = 0;
                }
                self.next += 1;
                self.order[self.next - 1]
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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

    fn config(seed: u64, sampling: Sampling) -> TrainConfig {
        TrainConfig {
            hidden: vec![32, 16],
            output_activation: OutputActivation::Tanh,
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
            let architecture = MlpConfig {
                input_dim: 6,
                hidden: config.hidden.clone(),
                output_dim: 2,
                output_activation: config.output_activation,
            };
            let untrained = mse(&Mlp::seeded(architecture, config.seed).unwrap());
            let trained = train_regressor(&data, &config, 1, &|_, _, _| {}).unwrap();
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
        let side_by_side = train_many(&data, &configs, &|_, _, _| {}).unwrap();
        let alone = train_regressor(&data, &configs[0], 2, &|_, _, _| {}).unwrap();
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
    fn bad_datasets_and_configs_are_refused() {
        assert!(Dataset::new(&[1.0; 5], 2, &[1.0; 2], 1).is_err());
        assert!(Dataset::new(&[1.0; 4], 2, &[1.0; 3], 1).is_err());
        assert!(Dataset::new(&[], 2, &[], 1).is_err());
        let (x, y) = problem(8);
        let data = Dataset::new(&x, 6, &y, 2).unwrap();
        let mut bad = config(0, Sampling::Uniform);
        bad.lr = f32::NAN;
        assert!(train_regressor(&data, &bad, 1, &|_, _, _| {}).is_err());
    }
}
