//! Training on a dataset held in memory, for every learner: the loop
//! ([`run_steps`]), its batches of rows or of windows of consecutive steps of
//! one episode ([`WindowSampler`], [`Batch`]), the loss curve.
//!
//! Everything random comes from the project's own seeded RNG
//! (`ChaCha8Rng`): a learner's initialisation from stream 0 of the seed, the
//! batches from stream 1, so a seed fixes the result bit for bit. A window
//! of 1 draws exactly the rows the row sampler always drew, so the MLP's
//! batches are what they were.

use std::ops::Range;

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::seam::Policy;
use crate::{Error, Result};

/// A policy being trained: one optimiser step per batch, then the trained
/// policy. The engine draws the batches (rows, or windows of consecutive
/// steps of one episode) and keeps the loss curve.
pub trait Learner {
    type Trained;
    /// Consecutive steps per sample: 1 for a policy of single rows.
    fn window(&self) -> usize;
    /// One optimiser step on `batch`; returns the batch's loss before the update.
    fn step(&mut self, batch: &Batch) -> Result<f32>;
    fn finish(self) -> Result<Self::Trained>;
}

/// A trained policy of any kind and how it got there.
#[derive(Debug)]
pub struct TrainedPolicy {
    pub policy: Box<dyn Policy>,
    pub curve: Vec<LossPoint>,
    pub seconds: f64,
}

impl TrainedPolicy {
    pub(crate) fn new(policy: Box<dyn Policy>, curve: Vec<LossPoint>, seconds: f64) -> Self {
        TrainedPolicy {
            policy,
            curve,
            seconds,
        }
    }
}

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
    pub steps: usize,
    pub batch: usize,
    pub lr: f32,
    pub seed: u64,
    pub sampling: Sampling,
    /// A loss-curve point every this many steps.
    pub log_every: usize,
}

impl TrainConfig {
    pub(crate) fn check(&self) -> Result<()> {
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

/// Called at every loss-curve point with (index of the config, steps done, loss).
pub type Observer<'a> = &'a (dyn Fn(usize, usize, f32) + Sync);

/// Runs `one(index, config, threads)` for every config (typically one per
/// seed): side by side, one core each, where `side_by_side` allows it and there
/// are at least as many configs as cores (small matmuls scale poorly across
/// cores), else one after the other with every core. A learner whose bits do
/// not depend on its thread count gives the same results either way.
pub fn for_each_config<T: Send>(
    configs: &[TrainConfig],
    side_by_side: bool,
    one: impl Fn(usize, &TrainConfig, usize) -> Result<T> + Sync,
) -> Result<Vec<T>> {
    let cores = rayon::current_num_threads();
    if side_by_side && configs.len() >= 2 && configs.len() >= cores {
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

    pub(crate) fn new(samples: usize, window: usize, data: &Dataset) -> Self {
        Batch {
            samples,
            window,
            inputs: vec![0.0; samples * window * data.input_dim],
            targets: vec![0.0; samples * window * data.output_dim],
            mask: vec![0.0; samples * window],
        }
    }

    /// Draws the next batch.
    pub(crate) fn fill(
        &mut self,
        data: &Dataset,
        sampler: &mut WindowSampler,
        rng: &mut ChaCha8Rng,
    ) {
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
pub(crate) struct BatchSampler {
    sampling: Sampling,
    rows: usize,
    order: Vec<usize>,
    next: usize,
}

impl BatchSampler {
    pub(crate) fn new(sampling: Sampling, rows: usize) -> Self {
        BatchSampler {
            sampling,
            rows,
            order: Vec::new(),
            next: 0,
        }
    }

    pub(crate) fn next(&mut self, rng: &mut ChaCha8Rng) -> usize {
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
