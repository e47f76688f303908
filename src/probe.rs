//! The task-progression probe (paper §IV-C): a shallow MLP trained on the
//! train split's features to predict progress n / (L − 1); its loss is the
//! mean squared error on the test split's episodes. A PVR whose features
//! tell how far along a task is scores low; the constant predictor (the
//! train split's mean progress) says what "low" means.
//!
//! One probe is trained over all tasks of the split together (one latent
//! space, as the paper probes a PVR), once per seed; losses are reported per
//! task and averaged over tasks, as the entanglement metrics are.

use crate::cache::Features;
use crate::policy::{train_many, Dataset, MlpShape, OutputActivation, Sampling, TrainConfig};
use crate::{Error, Result};

/// The probe's training settings.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ProbeConfig {
    pub hidden: Vec<usize>,
    pub steps: usize,
    pub batch: usize,
    pub lr: f32,
    pub seeds: Vec<u64>,
}

impl Default for ProbeConfig {
    fn default() -> Self {
        use crate::defaults;
        ProbeConfig {
            hidden: defaults::PROBE_HIDDEN.to_vec(),
            steps: defaults::PROBE_STEPS,
            batch: defaults::PROBE_BATCH,
            lr: defaults::PROBE_LR,
            seeds: (0..defaults::PROBE_SEEDS).collect(),
        }
    }
}

/// The probe stage (`pvrkit probe`): which cache, which splits, which settings.
#[derive(Clone, Debug)]
pub struct ProbeRequest {
    pub cache: std::path::PathBuf,
    pub train_split: String,
    pub test_split: String,
    /// Tasks to probe; empty: every task of the cache.
    pub tasks: Vec<String>,
    /// Keep episodes whose expert failed (by default they are left out:
    /// their progress labels reach 1 without the task being done).
    pub include_failed: bool,
    pub config: ProbeConfig,
}

impl ProbeRequest {
    /// Trained on `train`, measured on `test`, the default settings.
    pub fn new(cache: std::path::PathBuf) -> Self {
        ProbeRequest {
            cache,
            train_split: crate::defaults::PROBE_TRAIN_SPLIT.into(),
            test_split: crate::defaults::PROBE_TEST_SPLIT.into(),
            tasks: Vec::new(),
            include_failed: false,
            config: ProbeConfig::default(),
        }
    }
}

/// What the probe stage found, as `pvrkit probe --json` writes it.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ProbeReport {
    #[serde(flatten)]
    pub provenance: crate::cache::Provenance,
    pub train_split: String,
    pub test_split: String,
    pub config: ProbeConfig,
    /// Whether episodes whose expert failed were kept.
    pub include_failed: bool,
    /// Episodes left out because their expert failed.
    pub failed_left_out: usize,
    #[serde(flatten)]
    pub result: ProbeResult,
    /// Width of the features probed.
    #[serde(skip)]
    pub dim: usize,
}

/// Loads both splits of the cache and runs the probe; `observer` sees
/// (seed index, steps done, training loss) now and then.
pub fn run(
    request: &ProbeRequest,
    observer: &(dyn Fn(usize, usize, f32) + Sync),
) -> Result<ProbeReport> {
    use crate::cache::{Cache, Selection};
    let cache = Cache::open(&request.cache)?;
    let selection = |split: &str| Selection {
        splits: Some(vec![split.to_string()]),
        tasks: (!request.tasks.is_empty()).then(|| request.tasks.clone()),
    };
    let mut train = cache.load(&selection(&request.train_split))?;
    let mut test = cache.load(&selection(&request.test_split))?;
    let mut failed_left_out = 0;
    if !request.include_failed {
        let (kept, left_out) = train.successful_only();
        train = kept;
        failed_left_out += left_out;
        let (kept, left_out) = test.successful_only();
        test = kept;
        failed_left_out += left_out;
    }
    for (split, features) in [(&request.train_split, &train), (&request.test_split, &test)] {
        if features.episodes.is_empty() {
            return Err(Error::BadCache {
                path: cache.dir.clone(),
                reason: format!("split '{split}' holds no episode"),
            });
        }
    }
    let result = progression_probe(&train, &test, &request.config, observer)?;
    Ok(ProbeReport {
        provenance: crate::cache::Provenance::of(&cache),
        train_split: request.train_split.clone(),
        test_split: request.test_split.clone(),
        config: request.config.clone(),
        include_failed: request.include_failed,
        failed_left_out,
        result,
        dim: train.dim,
    })
}

/// Test-split losses of one task.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct TaskLoss {
    pub task: String,
    pub test_episodes: usize,
    pub test_frames: usize,
    /// One MSE per seed, in seed order.
    pub per_seed: Vec<f64>,
    pub mean: f64,
    /// Sample standard deviation over seeds (0 for one seed).
    pub std: f64,
    /// MSE of predicting the train split's mean progress everywhere.
    pub constant: f64,
}

/// The probe's result over every task.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ProbeResult {
    pub tasks: Vec<TaskLoss>,
    /// Per-seed losses averaged over tasks.
    pub per_seed: Vec<f64>,
    pub mean: f64,
    pub std: f64,
    pub constant: f64,
    pub train_frames: usize,
    pub final_train_loss: Vec<f32>,
}

fn mean_and_std(values: &[f64]) -> (f64, f64) {
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let std = if values.len() < 2 {
        0.0
    } else {
        (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
    };
    (mean, std)
}

/// Trains the probe on `train` and measures it on `test`. `observer` gets
/// (seed index, steps done, training loss) now and then.
pub fn progression_probe(
    train: &Features,
    test: &Features,
    config: &ProbeConfig,
    observer: &(dyn Fn(usize, usize, f32) + Sync),
) -> Result<ProbeResult> {
    if train.rows() == 0 || test.rows() == 0 {
        return Err(Error::InvalidArgument(format!(
            "the probe needs frames in both splits: train has {}, test has {}",
            train.rows(),
            test.rows()
        )));
    }
    if train.dim != test.dim {
        return Err(Error::InvalidArgument(format!(
            "train features are {}-d, test features {}-d",
            train.dim, test.dim
        )));
    }
    if config.seeds.is_empty() {
        return Err(Error::InvalidArgument(
            "the probe needs at least one seed".into(),
        ));
    }
    let train_tasks = train.tasks();
    if let Some(missing) = test.tasks().into_iter().find(|t| !train_tasks.contains(t)) {
        return Err(Error::InvalidArgument(format!(
            "task {missing} has test episodes but no train episode to fit the probe on"
        )));
    }
    let data = Dataset::new(&train.values, train.dim, &train.progress, 1)?;
    let configs: Vec<TrainConfig> = config
        .seeds
        .iter()
        .map(|&seed| TrainConfig {
            steps: config.steps,
            batch: config.batch,
            lr: config.lr,
            seed,
            sampling: Sampling::Uniform,
            log_every: (config.steps / 50).max(1),
        })
        .collect();
    let shape = MlpShape {
        hidden: config.hidden.clone(),
        output_activation: OutputActivation::Identity,
        norm_width: None,
    };
    let trained = train_many(&data, &shape, &configs, observer)?;
    let predictions: Vec<Vec<f32>> = trained
        .iter()
        .map(|t| t.mlp.predict(&test.values))
        .collect::<Result<_>>()?;
    let constant_prediction =
        train.progress.iter().map(|&p| f64::from(p)).sum::<f64>() / train.rows() as f64;

    let mut tasks = Vec::new();
    for task in test.tasks() {
        let episodes: Vec<_> = test.episodes.iter().filter(|e| e.task == task).collect();
        let rows: Vec<usize> = episodes.iter().flat_map(|e| e.rows.clone()).collect();
        let squared_error = |prediction: &dyn Fn(usize) -> f64| {
            rows.iter()
                .map(|&row| (prediction(row) - f64::from(test.progress[row])).powi(2))
                .sum::<f64>()
                / rows.len() as f64
        };
        let per_seed: Vec<f64> = predictions
            .iter()
            .map(|p| squared_error(&|row| f64::from(p[row])))
            .collect();
        let (mean, std) = mean_and_std(&per_seed);
        tasks.push(TaskLoss {
            task,
            test_episodes: episodes.len(),
            test_frames: rows.len(),
            constant: squared_error(&|_| constant_prediction),
            per_seed,
            mean,
            std,
        });
    }
    let task_count = tasks.len() as f64;
    let per_seed: Vec<f64> = (0..config.seeds.len())
        .map(|s| tasks.iter().map(|t| t.per_seed[s]).sum::<f64>() / task_count)
        .collect();
    let (mean, std) = mean_and_std(&per_seed);
    Ok(ProbeResult {
        constant: tasks.iter().map(|t| t.constant).sum::<f64>() / task_count,
        train_frames: train.rows(),
        final_train_loss: trained
            .iter()
            .map(|t| t.curve.last().map_or(f32::NAN, |p| p.loss))
            .collect(),
        tasks,
        per_seed,
        mean,
        std,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cache::EpisodeSpan;
    use rand::{Rng, SeedableRng};

    /// A synthetic split: `episodes` per task, lengths 20..40, features made by `feature(progress, rng)`.
    fn split(
        name: &str,
        episodes: usize,
        seed: u64,
        feature: &dyn Fn(f32, &mut rand_chacha::ChaCha8Rng) -> Vec<f32>,
    ) -> Features {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut out = Features::default();
        for task in ["a", "b"] {
            for e in 0..episodes {
                let length = rng.random_range(20..40);
                let start = out.rows();
                for n in 0..length {
                    let progress = n as f32 / (length - 1) as f32;
                    let row = feature(progress, &mut rng);
                    out.dim = row.len();
                    out.values.extend(row);
                    out.step.push(n as u32);
                    out.progress.push(progress);
                    out.proprio.push([0.0; 4]);
                    out.action.push([0.0; 4]);
                    out.success.push(false);
                }
                out.episodes.push(EpisodeSpan {
                    id: format!("{task}/{name}/{e}"),
                    task: task.into(),
                    split: name.into(),
                    seed: e as u64,
                    rows: start..out.rows(),
                });
            }
        }
        out
    }

    fn quick() -> ProbeConfig {
        ProbeConfig {
            hidden: vec![32],
            steps: 600,
            batch: 64,
            lr: 3e-3,
            seeds: vec![0, 1],
        }
    }

    fn no_progress(_: usize, _: usize, _: f32) {}

    #[test]
    fn features_that_encode_progress_beat_the_constant_predictor_by_far() {
        let encode = |p: f32, rng: &mut rand_chacha::ChaCha8Rng| -> Vec<f32> {
            (0..8)
                .map(|k| (p * (k as f32 + 1.0)).cos() + 0.01 * rng.random::<f32>())
                .collect()
        };
        let result = progression_probe(
            &split("train", 6, 1, &encode),
            &split("test", 3, 2, &encode),
            &quick(),
            &no_progress,
        )
        .unwrap();
        assert!(
            result.mean < result.constant / 10.0,
            "{} vs constant {}",
            result.mean,
            result.constant
        );
        assert!(
            (result.constant - 1.0 / 12.0).abs() < 0.03,
            "uniform progress has variance ~1/12: {}",
            result.constant
        );
    }

    #[test]
    fn noise_does_not_beat_the_constant_predictor() {
        let noise = |_: f32, rng: &mut rand_chacha::ChaCha8Rng| -> Vec<f32> {
            (0..8).map(|_| rng.random::<f32>()).collect()
        };
        let result = progression_probe(
            &split("train", 6, 1, &noise),
            &split("test", 3, 2, &noise),
            &quick(),
            &no_progress,
        )
        .unwrap();
        assert!(
            result.mean > result.constant * 0.9,
            "{} vs constant {}",
            result.mean,
            result.constant
        );
    }

    #[test]
    fn a_seed_gives_the_same_losses() {
        let encode =
            |p: f32, _: &mut rand_chacha::ChaCha8Rng| -> Vec<f32> { vec![p, 1.0 - p, p * p] };
        let (train, test) = (split("train", 3, 1, &encode), split("test", 2, 2, &encode));
        let a = progression_probe(&train, &test, &quick(), &no_progress).unwrap();
        let b = progression_probe(&train, &test, &quick(), &no_progress).unwrap();
        assert_eq!(a, b);
    }
}
