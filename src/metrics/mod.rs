//! Temporal entanglement of PVR features (paper §IV, with its two slips fixed;
//! DESIGN.md "Metrics").
//!
//! - Short-range: the cosine similarity of consecutive *task-centred*
//!   features, f̃ = f − f̄_task, where f̄_task is the mean over every frame of
//!   every episode of that task in the split.
//! - Long-range: the cosine similarity of every pair n ≠ m of *raw* features
//!   within an episode, averaged over the N(N−1) pairs (the paper's formula
//!   divides by N, which is not what its reported values mean).
//!
//! Both are averaged over steps within an episode, then over the episodes of
//! a task, then over tasks, so every episode and every task weighs the same
//! whatever its length. The long-range sum uses Σ_{n≠m} u_n·u_m = |Σ u_n|² − N
//! for unit vectors u_n, so it costs O(N d) per episode instead of O(N² d).

use std::borrow::Cow;

use rayon::prelude::*;

use crate::augment::Augmentation;
use crate::cache::{Cache, Features, Provenance, Selection};
use crate::{Error, Result};

/// The metrics stage (`pvrkit metrics`): which cache, split, tasks and inputs.
#[derive(Clone, Debug)]
pub struct MetricsRequest {
    pub cache: std::path::PathBuf,
    pub split: String,
    /// Tasks to measure; empty: every task of the split.
    pub tasks: Vec<String>,
    pub measured: Measured,
}

impl MetricsRequest {
    /// The PVR's own features on the train split, every task (the defaults of `pvrkit metrics`).
    pub fn new(cache: std::path::PathBuf) -> Self {
        MetricsRequest {
            cache,
            split: crate::defaults::METRICS_SPLIT.into(),
            tasks: Vec::new(),
            measured: Measured {
                augmentation: Augmentation::None,
                only_augmentation: false,
            },
        }
    }
}

/// What the metrics stage found, as `pvrkit metrics --json` writes it.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct MetricsReport {
    #[serde(flatten)]
    pub provenance: Provenance,
    pub split: String,
    pub augment: Augmentation,
    pub only_augmentation: bool,
    #[serde(flatten)]
    pub entanglement: Entanglement,
}

/// Loads the requested episodes of the cache and measures their entanglement.
pub fn measure(request: &MetricsRequest) -> Result<MetricsReport> {
    let cache = Cache::open(&request.cache)?;
    let selection = Selection {
        splits: Some(vec![request.split.clone()]),
        tasks: (!request.tasks.is_empty()).then(|| request.tasks.clone()),
    };
    let features = cache.load(&selection)?;
    let bad = |reason: String| Error::BadCache {
        path: cache.dir.clone(),
        reason,
    };
    if let Some(missing) = request.tasks.iter().find(|t| !features.tasks().contains(t)) {
        return Err(bad(format!(
            "no episode of task '{missing}' in split '{}' (tasks there: {})",
            request.split,
            cache
                .load(&Selection::split(&request.split))
                .map(|all| all.tasks().join(", "))
                .unwrap_or_default()
        )));
    }
    if features.episodes.is_empty() {
        return Err(bad(format!("split '{}' holds no episode", request.split)));
    }
    Ok(MetricsReport {
        provenance: Provenance::of(&cache),
        split: request.split.clone(),
        augment: request.measured.augmentation,
        only_augmentation: request.measured.only_augmentation,
        entanglement: entanglement(&features, request.measured)?,
    })
}

/// Entanglement of one task.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct TaskEntanglement {
    pub task: String,
    pub episodes: usize,
    pub frames: usize,
    pub short_range: f64,
    pub long_range: f64,
    /// Consecutive pairs left out of the short-range mean because a
    /// task-centred vector of the pair is zero (its cosine is undefined).
    pub undefined_pairs: usize,
    /// Frames left out of the long-range mean because their vector is zero.
    pub undefined_frames: usize,
}

/// Entanglement of every task and the average over tasks.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Entanglement {
    pub tasks: Vec<TaskEntanglement>,
    pub short_range: f64,
    pub long_range: f64,
    pub episodes: usize,
    pub frames: usize,
    /// Summed over tasks (see [`TaskEntanglement`]).
    pub undefined_pairs: usize,
    pub undefined_frames: usize,
    /// Width of the vectors measured (after augmentation).
    pub dim: usize,
}

/// What to measure: the features, the features with an augmentation, or the
/// augmentation vector alone.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Measured {
    pub augmentation: Augmentation,
    pub only_augmentation: bool,
}

/// Cosine similarity of two feature vectors, summed in f64; None when either
/// is zero (its direction is undefined).
pub fn cosine(a: &[f32], b: &[f32]) -> Option<f64> {
    let (ab, aa, bb) = (dot(a, b), dot(a, a), dot(b, b));
    (aa > 0.0 && bb > 0.0).then(|| ab / (aa * bb).sqrt())
}

/// Dot product summed in f64: products of two f32 are exact in f64, so the
/// sums below lose nothing to the cancellation in |a − μ|² = |a|² − 2a·μ + |μ|².
fn dot<T: Copy + Into<f64>>(a: &[f32], b: &[T]) -> f64 {
    const LANES: usize = 8;
    let mut sum = [0f64; LANES];
    let mut chunks_a = a.chunks_exact(LANES);
    let mut chunks_b = b.chunks_exact(LANES);
    for (x, y) in (&mut chunks_a).zip(&mut chunks_b) {
        for lane in 0..LANES {
            sum[lane] += f64::from(x[lane]) * y[lane].into();
        }
    }
    let tail: f64 = chunks_a
        .remainder()
        .iter()
        .zip(chunks_b.remainder())
        .map(|(&x, &y)| f64::from(x) * y.into())
        .sum();
    sum.iter().sum::<f64>() + tail
}

fn nothing_defined(episode: &str, what: &str) -> Error {
    Error::InvalidArgument(format!(
        "episode {episode}: every {what} vector has norm 0, so no cosine similarity is defined"
    ))
}

/// One episode's vectors (augmented as asked), row-major.
fn episode_vectors(
    features: &Features,
    rows: std::ops::Range<usize>,
    measured: Measured,
) -> Cow<'_, [f32]> {
    let raw = &features.values[rows.start * features.dim..rows.end * features.dim];
    match (measured.augmentation, measured.only_augmentation) {
        (Augmentation::None, _) => Cow::Borrowed(raw),
        (kind, only) => Cow::Owned(kind.apply_episode(raw, features.dim, only)),
    }
}

/// Short- and long-range entanglement of every task in `features`.
pub fn entanglement(features: &Features, measured: Measured) -> Result<Entanglement> {
    if features.episodes.is_empty() {
        return Err(Error::InvalidArgument(
            "no episode selected: the split is empty".into(),
        ));
    }
    if measured.only_augmentation && measured.augmentation == Augmentation::None {
        return Err(Error::InvalidArgument(
            "measuring the augmentation alone needs an augmentation (te, te-paper-eq or flare)"
                .into(),
        ));
    }
    let dim = if measured.only_augmentation {
        measured.augmentation.extra_dim(features.dim)
    } else {
        measured.augmentation.output_dim(features.dim)
    };
    let mut tasks = Vec::new();
    for task in features.tasks() {
        let episodes: Vec<_> = features
            .episodes
            .iter()
            .filter(|e| e.task == task)
            .collect();
        if episodes.len() < 2 {
            return Err(Error::InvalidArgument(format!(
                "task {task} has {} episode in this split; entanglement needs at least 2 \
                 (the task mean of a single episode would centre away its own trajectory)",
                episodes.len()
            )));
        }
        if let Some(short) = episodes.iter().find(|e| e.rows.len() < 2) {
            return Err(Error::InvalidArgument(format!(
                "episode {} has {} frame; entanglement needs at least 2 frames per episode",
                short.id,
                short.rows.len()
            )));
        }
        let vectors: Vec<Cow<[f32]>> = episodes
            .par_iter()
            .map(|e| episode_vectors(features, e.rows.clone(), measured))
            .collect();

        // The task mean over all frames of all its episodes.
        let frames: usize = episodes.iter().map(|e| e.rows.len()).sum();
        let mut mean = vec![0f64; dim];
        for episode in &vectors {
            for row in episode.chunks_exact(dim) {
                for (m, v) in mean.iter_mut().zip(row) {
                    *m += f64::from(*v);
                }
            }
        }
        let mean: Vec<f64> = mean.iter().map(|m| m / frames as f64).collect();

        let per_episode: Vec<EpisodeEntanglement> = episodes
            .par_iter()
            .zip(&vectors)
            .map(|(episode, vectors)| episode_entanglement(&episode.id, vectors, dim, &mean))
            .collect::<Result<_>>()?;
        let count = per_episode.len() as f64;
        tasks.push(TaskEntanglement {
            task: task.clone(),
            episodes: episodes.len(),
            frames,
            short_range: per_episode.iter().map(|p| p.short_range).sum::<f64>() / count,
            long_range: per_episode.iter().map(|p| p.long_range).sum::<f64>() / count,
            undefined_pairs: per_episode.iter().map(|p| p.undefined_pairs).sum(),
            undefined_frames: per_episode.iter().map(|p| p.undefined_frames).sum(),
        });
    }
    let count = tasks.len() as f64;
    Ok(Entanglement {
        short_range: tasks.iter().map(|t| t.short_range).sum::<f64>() / count,
        long_range: tasks.iter().map(|t| t.long_range).sum::<f64>() / count,
        episodes: tasks.iter().map(|t| t.episodes).sum(),
        frames: tasks.iter().map(|t| t.frames).sum(),
        undefined_pairs: tasks.iter().map(|t| t.undefined_pairs).sum(),
        undefined_frames: tasks.iter().map(|t| t.undefined_frames).sum(),
        tasks,
        dim,
    })
}

/// One episode's entanglement and what was left out of it.
struct EpisodeEntanglement {
    short_range: f64,
    long_range: f64,
    undefined_pairs: usize,
    undefined_frames: usize,
}

/// Short- and long-range entanglement of one episode's `rows × dim` vectors,
/// from per-row dot products only (no centred copies): (a−μ)·(b−μ) = a·b − a·μ − b·μ + μ·μ.
///
/// A zero vector has no direction, so a cosine with it is undefined: it is
/// left out and counted, the means are over the defined cosines. (FLARE's
/// differences are exactly zero at step 0, where the history repeats the
/// first frame.) An episode with no defined cosine at all is an error.
fn episode_entanglement(
    id: &str,
    vectors: &[f32],
    dim: usize,
    task_mean: &[f64],
) -> Result<EpisodeEntanglement> {
    let rows: Vec<&[f32]> = vectors.chunks_exact(dim).collect();
    let mean_squared: f64 = task_mean.iter().map(|m| m * m).sum();
    let squared: Vec<f64> = rows.iter().map(|row| dot(row, row)).collect();
    let with_mean: Vec<f64> = rows.iter().map(|row| dot(row, task_mean)).collect();
    // Below this, a centred vector is zero up to rounding.
    let tiny = |n: usize| 1e-12 * squared[n].max(mean_squared);
    let centred_squared = |n: usize| squared[n] - 2.0 * with_mean[n] + mean_squared;
    let (mut short, mut pairs, mut undefined_pairs) = (0.0, 0usize, 0usize);
    for n in 0..rows.len() - 1 {
        let (a, b) = (centred_squared(n), centred_squared(n + 1));
        if a <= tiny(n) || b <= tiny(n + 1) {
            undefined_pairs += 1;
            continue;
        }
        let centred_dot =
            dot(rows[n], rows[n + 1]) - with_mean[n] - with_mean[n + 1] + mean_squared;
        short += centred_dot / (a * b).sqrt();
        pairs += 1;
    }
    if pairs == 0 {
        return Err(nothing_defined(id, "task-centred"));
    }
    let mut unit_sum = vec![0f64; dim];
    let mut defined = 0usize;
    for (n, row) in rows.iter().enumerate() {
        if squared[n] == 0.0 {
            continue;
        }
        defined += 1;
        let inverse_norm = 1.0 / squared[n].sqrt();
        for (s, v) in unit_sum.iter_mut().zip(row.iter()) {
            *s += f64::from(*v) * inverse_norm;
        }
    }
    if defined < 2 {
        return Err(nothing_defined(id, "raw"));
    }
    // The mean cosine over all ordered pairs of defined frames.
    let count = defined as f64;
    let sum_squared: f64 = unit_sum.iter().map(|s| s * s).sum();
    Ok(EpisodeEntanglement {
        short_range: short / pairs as f64,
        long_range: (sum_squared - count) / (count * (count - 1.0)),
        undefined_pairs,
        undefined_frames: rows.len() - defined,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cache::EpisodeSpan;

    #[test]
    fn cosine_of_known_vectors() {
        assert_eq!(cosine(&[1.0, 0.0], &[0.0, 2.0]), Some(0.0));
        assert!((cosine(&[1.0, 2.0], &[2.0, 4.0]).unwrap() - 1.0).abs() < 1e-12);
        assert!((cosine(&[1.0, 0.0], &[-3.0, 0.0]).unwrap() + 1.0).abs() < 1e-12);
        assert_eq!(cosine(&[0.0, 0.0], &[1.0, 1.0]), None);
    }

    /// Features from episodes given as lists of rows.
    fn features(episodes: &[(&str, Vec<Vec<f32>>)]) -> Features {
        let dim = episodes[0].1[0].len();
        let mut out = Features {
            dim,
            ..Default::default()
        };
        for (index, (task, rows)) in episodes.iter().enumerate() {
            let start = out.step.len();
            for (n, row) in rows.iter().enumerate() {
                out.values.extend_from_slice(row);
                out.step.push(n as u32);
                out.progress.push(0.0);
                out.proprio.push([0.0; 4]);
                out.action.push([0.0; 4]);
                out.success.push(false);
            }
            out.episodes.push(EpisodeSpan {
                id: format!("{task}/train/{index}"),
                task: task.to_string(),
                split: "train".into(),
                seed: index as u64,
                rows: start..out.step.len(),
            });
        }
        out
    }

    const PLAIN: Measured = Measured {
        augmentation: Augmentation::None,
        only_augmentation: false,
    };

    /// Brute force over all pairs, straight from the definitions.
    fn brute_force(features: &Features) -> (f64, f64) {
        let cos = |a: &[f64], b: &[f64]| {
            let d: f64 = a.iter().zip(b).map(|(x, y)| x * y).sum();
            d / (a.iter().map(|x| x * x).sum::<f64>().sqrt()
                * b.iter().map(|x| x * x).sum::<f64>().sqrt())
        };
        let (mut shorts, mut longs) = (Vec::new(), Vec::new());
        for task in features.tasks() {
            let episodes: Vec<_> = features
                .episodes
                .iter()
                .filter(|e| e.task == task)
                .collect();
            let rows = |e: &EpisodeSpan| -> Vec<Vec<f64>> {
                e.rows
                    .clone()
                    .map(|r| features.row(r).iter().map(|&v| v as f64).collect())
                    .collect()
            };
            let all: Vec<Vec<f64>> = episodes.iter().flat_map(|e| rows(e)).collect();
            let mean: Vec<f64> = (0..features.dim)
                .map(|k| all.iter().map(|r| r[k]).sum::<f64>() / all.len() as f64)
                .collect();
            let (mut s, mut l) = (0.0, 0.0);
            for e in &episodes {
                let r = rows(e);
                let c: Vec<Vec<f64>> = r
                    .iter()
                    .map(|row| row.iter().zip(&mean).map(|(a, b)| a - b).collect())
                    .collect();
                s += (0..r.len() - 1).map(|n| cos(&c[n], &c[n + 1])).sum::<f64>()
                    / (r.len() - 1) as f64;
                let mut pairs = 0.0;
                for n in 0..r.len() {
                    for m in 0..r.len() {
                        if n != m {
                            pairs += cos(&r[n], &r[m]);
                        }
                    }
                }
                l += pairs / (r.len() * (r.len() - 1)) as f64;
            }
            shorts.push(s / episodes.len() as f64);
            longs.push(l / episodes.len() as f64);
        }
        (
            shorts.iter().sum::<f64>() / shorts.len() as f64,
            longs.iter().sum::<f64>() / longs.len() as f64,
        )
    }

    #[test]
    fn constant_features_are_fully_entangled() {
        // Each episode constant, the two episodes different: centred features
        // are constant within an episode too.
        let f = features(&[
            ("a", vec![vec![1.0, 2.0, 3.0]; 5]),
            ("a", vec![vec![3.0, 1.0, 0.0]; 4]),
        ]);
        let result = entanglement(&f, PLAIN).unwrap();
        assert!((result.long_range - 1.0).abs() < 1e-12);
        assert!((result.short_range - 1.0).abs() < 1e-12);
    }

    #[test]
    fn zero_vectors_are_left_out_and_counted() {
        // FLARE alone: its differences are zero at step 0 of every episode.
        let ramp = |offset: f32| -> Vec<Vec<f32>> {
            (0..6)
                .map(|n| vec![offset + n as f32, (n * n) as f32, 1.0])
                .collect()
        };
        let ramps = features(&[("t", ramp(0.0)), ("t", ramp(3.0))]);
        let flare_alone = Measured {
            augmentation: Augmentation::Flare,
            only_augmentation: true,
        };
        let result = entanglement(&ramps, flare_alone).unwrap();
        assert_eq!(result.undefined_frames, 2, "step 0 of both episodes");
        assert!(result.short_range.is_finite() && result.long_range.is_finite());
        let plain = entanglement(&ramps, PLAIN).unwrap();
        assert_eq!((plain.undefined_pairs, plain.undefined_frames), (0, 0));

        // A row of zeros among plain features: its pairs and frame are left out.
        let mut rows = ramp(1.0);
        rows[2] = vec![0.0; 3];
        let with_zero = features(&[("t", rows.clone()), ("t", ramp(5.0))]);
        let result = entanglement(&with_zero, PLAIN).unwrap();
        assert_eq!(result.undefined_frames, 1);
        let dropped: Vec<Vec<f32>> = rows
            .iter()
            .enumerate()
            .filter(|(n, _)| *n != 2)
            .map(|(_, r)| r.clone())
            .collect();
        let long_without = {
            let f = features(&[("t", dropped), ("t", ramp(5.0))]);
            entanglement(&f, PLAIN).unwrap().tasks[0].long_range
        };
        // The long-range mean over the defined frames equals that of the
        // episode without the zero frame (the task mean differs, long range
        // does not use it).
        assert!((result.tasks[0].long_range - long_without).abs() < 1e-12);

        // Nothing defined at all is an error naming the episode.
        let zeros = features(&[("t", vec![vec![0.0; 3]; 3]), ("t", vec![vec![0.0; 3]; 3])]);
        let error = entanglement(&zeros, PLAIN).unwrap_err().to_string();
        assert!(
            error.contains("t/train/0") && error.contains("no cosine"),
            "{error}"
        );
    }

    #[test]
    fn orthogonal_frames_have_zero_long_range_similarity() {
        let basis = |k: usize| {
            (0..4)
                .map(|i| if i == k { 1.0 } else { 0.0 })
                .collect::<Vec<f32>>()
        };
        let f = features(&[
            ("a", (0..4).map(basis).collect()),
            ("a", (0..4).rev().map(basis).collect()),
        ]);
        let result = entanglement(&f, PLAIN).unwrap();
        assert!(result.long_range.abs() < 1e-12, "{}", result.long_range);
    }

    #[test]
    fn a_hand_computed_example_matches_exactly() {
        // Task mean of the 4 frames below is (1, 1); centred: (1,0),(0,1) | (-1,0),(0,-1).
        let f = features(&[
            ("a", vec![vec![2.0, 1.0], vec![1.0, 2.0]]),
            ("a", vec![vec![0.0, 1.0], vec![1.0, 0.0]]),
        ]);
        let result = entanglement(&f, PLAIN).unwrap();
        // Consecutive centred pairs are orthogonal in both episodes.
        assert!(result.short_range.abs() < 1e-12);
        // Raw: cos((2,1),(1,2)) = 4/5; cos((0,1),(1,0)) = 0; mean over episodes = 0.4.
        assert!(
            (result.long_range - 0.4).abs() < 1e-12,
            "{}",
            result.long_range
        );
    }

    #[test]
    fn centring_is_per_task_not_per_episode() {
        // Each episode drifts along +x from its own offset. Centred per
        // episode, consecutive frames point opposite ways around the middle;
        // centred per task (episodes far apart), they stay aligned.
        let drift = |offset: f32| {
            (0..4)
                .map(|n| vec![offset + n as f32 * 0.1, 1.0])
                .collect::<Vec<_>>()
        };
        let f = features(&[("a", drift(0.0)), ("a", drift(10.0))]);
        let result = entanglement(&f, PLAIN).unwrap();
        assert!(
            result.short_range > 0.9,
            "per-task centring keeps episodes apart: {}",
            result.short_range
        );
        let (short, long) = brute_force(&f);
        assert!(
            (result.short_range - short).abs() < 1e-6 && (result.long_range - long).abs() < 1e-6
        );
    }

    #[test]
    fn the_fast_sums_match_brute_force_on_random_data() {
        let mut state = 7u64;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 33) as f32 / (1u64 << 31) as f32) - 0.5
        };
        let mut episodes = Vec::new();
        for (task, length) in [("a", 5), ("a", 9), ("b", 3), ("b", 7), ("b", 4)] {
            episodes.push((
                task,
                (0..length)
                    .map(|_| (0..6).map(|_| next()).collect())
                    .collect(),
            ));
        }
        let f = features(&episodes);
        let result = entanglement(&f, PLAIN).unwrap();
        let (short, long) = brute_force(&f);
        assert!(
            (result.short_range - short).abs() < 1e-6,
            "{} vs {short}",
            result.short_range
        );
        assert!(
            (result.long_range - long).abs() < 1e-6,
            "{} vs {long}",
            result.long_range
        );
    }

    #[test]
    fn a_task_with_one_episode_and_one_frame_episodes_are_errors() {
        let f = features(&[("a", vec![vec![1.0, 0.0], vec![0.0, 1.0]])]);
        let error = entanglement(&f, PLAIN).unwrap_err().to_string();
        assert!(
            error.contains("task a") && error.contains("at least 2"),
            "{error}"
        );
        let f = features(&[
            ("a", vec![vec![1.0, 0.0]]),
            ("a", vec![vec![0.0, 1.0], vec![1.0, 1.0]]),
        ]);
        let error = entanglement(&f, PLAIN).unwrap_err().to_string();
        assert!(
            error.contains("a/train/0") && error.contains("1 frame"),
            "{error}"
        );
    }

    #[test]
    fn te_alone_is_the_same_for_every_pvr() {
        let f = features(&[
            ("a", vec![vec![1.0, 0.0]; 6]),
            ("a", vec![vec![0.0, 1.0]; 6]),
        ]);
        let g = features(&[
            ("a", vec![vec![5.0, 2.0, 1.0]; 6]),
            ("a", vec![vec![0.0, 1.0, 9.0]; 6]),
        ]);
        let only = Measured {
            augmentation: Augmentation::Te,
            only_augmentation: true,
        };
        let a = entanglement(&f, only).unwrap();
        let b = entanglement(&g, only).unwrap();
        assert_eq!(a.dim, 64);
        assert!(
            (a.short_range - b.short_range).abs() < 1e-12
                && (a.long_range - b.long_range).abs() < 1e-12
        );
        // TE makes consecutive steps of constant features distinguishable.
        let with_te = entanglement(
            &f,
            Measured {
                augmentation: Augmentation::Te,
                only_augmentation: false,
            },
        )
        .unwrap();
        assert!(with_te.long_range < 1.0);
    }
}
