//! Training an [`Mlp`] on a regression dataset held in memory: the engine of
//! `pvrkit train` (features → actions) and of the progression probe
//! (features → progress).
//!
//! Everything random comes from the project's own seeded RNG
//! (`ChaCha8Rng`): the initialisation from stream 0 of the seed, the batches
//! from stream 1, so a seed fixes the result bit for bit — also across thread
//! counts (see `mlp::Trainer`), which lets several seeds train side by side.
//!
//! The loop ([`run_steps`]) is every [`Learner`]'s: the fused MLP, the candle
//! MLP, and policies that learn from windows of consecutive steps of one
//! episode ([`WindowSampler`], [`Batch`]); a window of 1 draws exactly the rows
//! the row sampler always drew, so the MLP's batches are what they were.

use std::ops::Range;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::candle_mlp::CandleMlp;
use super::mlp::{Mlp, MlpConfig, OutputActivation, Trainer};
use super::{Engine, Learner};
use crate::{Error, Result};

/// Rows of inputs and targets, row-major.
#[derive(Clone, Copy, Debug)]
pub struct Dataset<'a> {
    pub inputs: &'a [f32],
    pub targets: &'a [f32],
    pub input_dim: usize,
    pub output_dim: usize,
    /// The rows of each episode, in order and covering every row (see
    /// [`Dataset::with_episodes`]); empty when windows are not needed.
    pub episodes: &'a [Range<usize>],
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
            episodes: &[],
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

    /// The same rows split into episodes (`episodes[k]` the rows of episode
    /// k), which windows of consecutive steps never cross.
    pub fn with_episodes(self, episodes: &'a [Range<usize>]) -> Result<Self> {
        let mut next = 0;
        for (k, rows) in episodes.iter().enumerate() {
            if rows.start != next || rows.is_empty() {
                return Err(Error::InvalidArgument(format!(
                    "episode {k} holds rows {rows:?}; episodes must be non-empty and follow \
                     each other from row 0 (the previous one ended at {next})"
                )));
            }
            next = rows.end;
        }
        if next != self.rows() {
            return Err(Error::InvalidArgument(format!(
                "the episodes cover rows 0..{next} of a dataset of {} rows",
                self.rows()
            )));
        }
        Ok(Dataset { episodes, ..self })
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
    /// The causal transformer's shape (`None` for the MLP, which `hidden` describes).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub transformer: Option<super::TransformerShape>,
    /// The MLP's LayerNorm over the first this many inputs only (`MlpConfig::norm_width`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub norm_width: Option<usize>,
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
    train_one(data, config, threads, 0, observer, None)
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
    train_each_on(data, configs, Engine::FusedCpu, observer, finish)
}

/// [`train_each`] with the given engine: the fused CPU path, or candle's
/// autograd and optimiser on a candle device (the same network, initialised
/// and fed the same batches from the seed; see `candle_mlp`).
pub fn train_each_on<T: Send>(
    data: &Dataset,
    configs: &[TrainConfig],
    engine: Engine,
    observer: Observer,
    finish: &(dyn Fn(usize, Trained) -> Result<T> + Sync),
) -> Result<Vec<T>> {
    let device = engine.candle_device()?;
    let cores = rayon::current_num_threads();
    let one = |index: usize, config: &TrainConfig, threads: usize| {
        let trained = train_one(data, config, threads, index, observer, device.as_ref())?;
        finish(index, trained)
    };
    if device.as_ref().is_some_and(|d| !d.is_cpu()) {
        // One GPU: the seeds take turns on it.
        return configs
            .iter()
            .enumerate()
            .map(|(index, config)| one(index, config, cores))
            .collect();
    }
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

/// Trains one MLP from its seed, with the fused path (`device` None) or candle on `device`.
fn train_one(
    data: &Dataset,
    config: &TrainConfig,
    threads: usize,
    index: usize,
    observer: Observer,
    device: Option<&candle_core::Device>,
) -> Result<Trained> {
    config.check()?;
    let started = Instant::now();
    let architecture = MlpConfig {
        input_dim: data.input_dim,
        hidden: config.hidden.clone(),
        output_dim: data.output_dim,
        output_activation: config.output_activation,
        norm_width: config.norm_width,
    };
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

/// The training loop every learner shares: `config.steps` batches drawn
/// from `rng`, the loss curve, and the check that the loss stays finite.
pub fn run_steps<L: Learner>(
    mut learner: L,
    data: &Dataset,
    config: &TrainConfig,
    rng: &mut ChaCha8Rng,
    index: usize,
    observer: Observer,
) -> Result<(L::Trained, Vec<LossPoint>)> {
    config.check()?;
    let mut sampler = WindowSampler::new(config.sampling, data, learner.window())?;
    let mut batch = Batch::new(config.batch, learner.window(), data);
    let mut curve = Vec::with_capacity(config.steps / config.log_every + 1);
    let (mut sum, mut count) = (0.0f64, 0usize);
    for step in 1..=config.steps {
        batch.fill(data, &mut sampler, rng);
        let loss = learner.step(&batch)?;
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
    Ok((learner.finish()?, curve))
}

/// One training batch: `samples` windows of `window` consecutive steps of
/// one episode, each ending at its sampled step. A window that would reach
/// back before its episode's first step is shorter; it sits at the end of
/// its slot, after zeros whose `mask` is 0 (the causal transformer predicts
/// at every position, the last one included). With `window` 1 these are
/// plain rows, all real.
#[derive(Clone, Debug)]
pub struct Batch {
    pub samples: usize,
    pub window: usize,
    /// `samples × window × input_dim`.
    pub inputs: Vec<f32>,
    /// `samples × window × output_dim`.
    pub targets: Vec<f32>,
    /// `samples × window`: 1 for a real step, 0 for padding.
    pub mask: Vec<f32>,
}

impl Batch {
    /// The inputs and targets of a batch of single steps (window 1), for
    /// policies that see one step at a time; an error naming `policy` otherwise.
    pub fn single_steps(&self, policy: &str) -> Result<(&[f32], &[f32])> {
        if self.window != 1 {
            return Err(Error::InvalidArgument(format!(
                "{policy} trains on single steps, got windows of {}",
                self.window
            )));
        }
        Ok((&self.inputs, &self.targets))
    }

    fn new(samples: usize, window: usize, data: &Dataset) -> Self {
        Batch {
            samples,
            window,
            inputs: vec![0.0; samples * window * data.input_dim],
            targets: vec![0.0; samples * window * data.output_dim],
            mask: vec![0.0; samples * window],
        }
    }

    /// Draws the next batch.
    fn fill(&mut self, data: &Dataset, sampler: &mut WindowSampler, rng: &mut ChaCha8Rng) {
        let (di, dt, w) = (data.input_dim, data.output_dim, self.window);
        for b in 0..self.samples {
            let rows = sampler.next(rng);
            let pad = w - rows.len();
            let (first, last) = (b * w, (b + 1) * w);
            self.inputs[first * di..(first + pad) * di].fill(0.0);
            self.targets[first * dt..(first + pad) * dt].fill(0.0);
            self.mask[first..first + pad].fill(0.0);
            self.mask[first + pad..last].fill(1.0);
            self.inputs[(first + pad) * di..last * di]
                .copy_from_slice(&data.inputs[rows.start * di..rows.end * di]);
            self.targets[(first + pad) * dt..last * dt]
                .copy_from_slice(&data.targets[rows.start * dt..rows.end * dt]);
        }
    }
}

/// Draws windows: the last step as [`BatchSampler`] draws rows (so every
/// step ends windows, and windows of 1 are exactly the rows it draws), then
/// up to `window − 1` steps before it within its episode.
pub struct WindowSampler {
    rows: BatchSampler,
    window: usize,
    /// The first row of each row's episode (empty for windows of 1).
    episode_start: Vec<usize>,
}

impl WindowSampler {
    pub fn new(sampling: Sampling, data: &Dataset, window: usize) -> Result<Self> {
        if window == 0 {
            return Err(Error::InvalidArgument(
                "a training window holds at least one step".into(),
            ));
        }
        let mut episode_start = Vec::new();
        if window > 1 {
            if data.episodes.is_empty() {
                return Err(Error::InvalidArgument(format!(
                    "windows of {window} steps need the dataset's episodes (Dataset::with_episodes)"
                )));
            }
            episode_start.reserve(data.rows());
            for rows in data.episodes {
                episode_start.extend(std::iter::repeat_n(rows.start, rows.len()));
            }
        }
        Ok(WindowSampler {
            rows: BatchSampler::new(sampling, data.rows()),
            window,
            episode_start,
        })
    }

    /// The rows of the next window, in step order.
    pub fn next(&mut self, rng: &mut ChaCha8Rng) -> Range<usize> {
        let last = self.rows.next(rng);
        if self.window == 1 {
            return last..last + 1;
        }
        let first = (last + 1)
            .saturating_sub(self.window)
            .max(self.episode_start[last]);
        first..last + 1
    }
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
            transformer: None,
            norm_width: None,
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
                norm_width: None,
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
        assert!(train_regressor(&data, &bad, 1, &|_, _, _| {}).is_err());
    }
}
