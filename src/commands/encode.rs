//! `pvrkit encode`: an archive's frames through one frozen PVR into a
//! Parquet feature cache, incrementally and safely (see `pvrkit::cache`).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context};
use clap::Args;
use pvrkit::archive::{Archive, Episode, EpisodeFile, EpisodeSummary};
use pvrkit::cache::{self, Cache, CacheKey, EpisodeRows, Rendering, Source, WriterLock};
use pvrkit::encoders::{self, LoadedPvr, RgbImage};
use pvrkit::Error;
use sha2::{Digest, Sha256};

use super::progress;

#[derive(Args)]
pub struct EncodeArgs {
    /// The archive to encode (`pvrkit record --out`).
    #[arg(long)]
    pub archive: PathBuf,
    /// PVR id (`pvrkit pvr list`), e.g. `random-resnet18`, `mocov2-resnet50`.
    #[arg(long)]
    pub pvr: String,
    /// Weights file [default: $PVRKIT_WEIGHTS/<pvr>.{safetensors,pth,pt}].
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Camera whose frames to encode [default: the archive's first camera].
    #[arg(long)]
    pub camera: Option<String>,
    /// Frames per forward pass.
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    /// Encode only shard K of N (1-based, e.g. 2/4): episodes are split by a
    /// hash of their id, so N machines can share the work and the shards
    /// together make the same dataset as one run.
    #[arg(long, value_parser = parse_shard)]
    pub shard: Option<(u64, u64)>,
    /// Comma-separated splits to encode.
    #[arg(long, value_delimiter = ',', default_value = "train,test")]
    pub splits: Vec<String>,
    /// Comma-separated tasks to encode [default: every task of the archive].
    #[arg(long, value_delimiter = ',')]
    pub tasks: Vec<String>,
    /// Skip cut-off archive files instead of encoding the frames they still hold.
    #[arg(long)]
    pub skip_damaged: bool,
    /// Run the encoder on the first CUDA GPU (needs a build with `--features cuda`).
    #[arg(long)]
    pub cuda: bool,
    /// The cache directory of this PVR/weights/camera (created if missing).
    #[arg(long)]
    pub cache: PathBuf,
}

fn parse_shard(text: &str) -> Result<(u64, u64), String> {
    let (k, n) = text
        .split_once('/')
        .ok_or_else(|| format!("'{text}' is not K/N"))?;
    let k: u64 = k
        .trim()
        .parse()
        .map_err(|_| format!("'{k}' is not a number"))?;
    let n: u64 = n
        .trim()
        .parse()
        .map_err(|_| format!("'{n}' is not a number"))?;
    if n == 0 || k == 0 || k > n {
        return Err(format!("shard {k}/{n}: need 1 <= K <= N"));
    }
    Ok((k, n))
}

/// The shard (1-based) an episode belongs to among `shards`.
pub fn shard_of(episode_id: &str, shards: u64) -> u64 {
    let digest = Sha256::digest(episode_id.as_bytes());
    let mut first = [0u8; 8];
    first.copy_from_slice(&digest[..8]);
    u64::from_le_bytes(first) % shards + 1
}

fn device(cuda: bool) -> anyhow::Result<candle_core::Device> {
    if cuda {
        candle_core::Device::new_cuda(0)
            .context("--cuda: no CUDA device (is this a build with `--features cuda`?)")
    } else {
        Ok(candle_core::Device::Cpu)
    }
}

/// An episode to (maybe) encode, with what the archive says of it.
struct Planned {
    file: EpisodeFile,
    summary: EpisodeSummary,
}

pub fn run(args: EncodeArgs) -> anyhow::Result<ExitCode> {
    if args.batch == 0 {
        bail!("--batch must be at least 1");
    }
    let archive = Archive::open(&args.archive)?;
    if let Some(unknown) = args.tasks.iter().find(|t| !archive.tasks().contains(t)) {
        bail!(
            "{}: no task '{unknown}' in this archive (it has {})",
            archive.root.display(),
            archive.tasks().join(", ")
        );
    }
    let mut planned = Vec::new();
    for file in &archive.episodes {
        let in_shard = args.shard.is_none_or(|(k, n)| shard_of(&file.id(), n) == k);
        let in_tasks = args.tasks.is_empty() || args.tasks.contains(&file.task);
        if args.splits.contains(&file.split) && in_tasks && in_shard {
            let summary = EpisodeSummary::read(&file.path)?;
            planned.push(Planned {
                file: file.clone(),
                summary,
            });
        }
    }
    let Some(first) = planned.first() else {
        bail!(
            "{}: no episode in split(s) {}{}",
            archive.root.display(),
            args.splits.join(","),
            args.shard
                .map(|(k, n)| format!(" of shard {k}/{n}"))
                .unwrap_or_default()
        );
    };
    let camera = args
        .camera
        .clone()
        .unwrap_or_else(|| first.summary.meta.cameras[0].clone());
    let rendering = Rendering::of_episode(&first.summary.meta, &camera);
    for episode in &planned {
        if let Some(mismatch) = rendering.mismatch(&episode.summary.meta) {
            bail!(
                "{}: {mismatch}; one cache holds one camera, frame size and render quality \
                 (here those of {})",
                episode.file.path.display(),
                first.file.path.display(),
            );
        }
    }
    let Rendering {
        camera,
        image_size,
        render_quality,
    } = rendering;

    let device = device(args.cuda)?;
    let pvr = encoders::load(&args.pvr, args.weights.as_deref(), &device)?;
    let key = CacheKey {
        pvr: pvr.id.clone(),
        weights_sha256: pvr.weights_sha256.clone(),
        preprocessing: pvr.preprocessing.clone(),
        camera: camera.clone(),
        image_size,
        render_quality,
    };
    let cache = Cache::open_or_create(&args.cache, &key, pvr.encoder.feature_dim(), &archive.root)?;
    let _lock = WriterLock::acquire(&cache.dir)?;
    let stored = cache.stored()?;
    let stored = cache::stored_by_id(&stored);

    let total_frames: u64 = planned
        .iter()
        .map(|p| {
            p.summary
                .outcome
                .as_ref()
                .map_or(0, |o| u64::from(o.length))
        })
        .sum();
    let bar = progress::bar(total_frames, "frames");
    bar.set_prefix(format!("encode {}", pvr.id));
    let started = Instant::now();
    let (mut encoded, mut unchanged, mut skipped, mut frames, mut bytes) = (0, 0, 0, 0u64, 0u64);
    for episode in &planned {
        let id = episode.file.id();
        let sha256 = cache::file_sha256(&episode.file.path)?;
        if stored
            .get(&id)
            .is_some_and(|s| s.source_sha256.as_deref() == Some(sha256.as_str()))
        {
            unchanged += 1;
            bar.inc(
                episode
                    .summary
                    .outcome
                    .as_ref()
                    .map_or(0, |o| u64::from(o.length)),
            );
            continue;
        }
        let read = Episode::read(&episode.file.path)?;
        if let Some(truncation) = &read.truncation {
            if args.skip_damaged {
                progress::warn(
                    &bar,
                    format!(
                        "warning: {}: cut off at byte {}; skipped (--skip-damaged)",
                        episode.file.path.display(),
                        truncation.offset
                    ),
                );
                skipped += 1;
                continue;
            }
            progress::warn(
                &bar,
                format!(
                    "warning: {}: cut off at byte {}; encoding the {} step(s) it still holds",
                    episode.file.path.display(),
                    truncation.offset,
                    truncation.steps_recovered
                ),
            );
        }
        if read.steps.is_empty() {
            progress::warn(
                &bar,
                format!(
                    "warning: {}: no complete step; skipped",
                    episode.file.path.display()
                ),
            );
            skipped += 1;
            continue;
        }
        let rows = encode_episode(&pvr, &read, &episode.file, &camera, args.batch, &mut |n| {
            bar.inc(n as u64)
        })?;
        bytes += cache.write_episode(
            &rows,
            &Source {
                sha256,
                truncated: read.truncation.is_some(),
            },
        )?;
        frames += rows.len() as u64;
        encoded += 1;
    }
    bar.finish_and_clear();
    let seconds = started.elapsed().as_secs_f64();
    let leftover: Vec<&String> = {
        let planned_ids: std::collections::HashSet<String> =
            planned.iter().map(|p| p.file.id()).collect();
        let mut ids: Vec<&String> = stored
            .keys()
            .filter(|id| !planned_ids.contains(*id) && in_selection(id, &args))
            .collect();
        ids.sort();
        ids
    };
    if !leftover.is_empty() {
        eprintln!(
            "warning: {} cached episode(s) no longer in the archive, kept: {}",
            leftover.len(),
            leftover
                .iter()
                .take(5)
                .map(|s| s.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    if encoded == 0 {
        println!(
            "{}: nothing to encode: {unchanged} episode(s) unchanged, {skipped} skipped in {}",
            pvr.id,
            cache.dir.display()
        );
    } else {
        println!(
            "{}: encoded {encoded} episode(s) ({unchanged} unchanged, {skipped} skipped): {frames} frames in {seconds:.1} s, {:.1} frames/s, {:.2} MB written to {}",
            pvr.id,
            frames as f64 / seconds.max(1e-9),
            bytes as f64 / 1e6,
            cache.dir.display()
        );
    }
    Ok(ExitCode::SUCCESS)
}

/// Whether a stored id belongs to the tasks, splits and shard of this run.
fn in_selection(id: &str, args: &EncodeArgs) -> bool {
    let mut parts = id.split('/');
    let (task, split) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""));
    args.splits.iter().any(|s| s == split)
        && (args.tasks.is_empty() || args.tasks.iter().any(|t| t == task))
        && args.shard.is_none_or(|(k, n)| shard_of(id, n) == k)
}

/// Runs every frame of one camera through the encoder, in batches.
pub fn encode_episode(
    pvr: &LoadedPvr,
    episode: &Episode,
    file: &EpisodeFile,
    camera: &str,
    batch: usize,
    on_frames: &mut dyn FnMut(usize),
) -> anyhow::Result<EpisodeRows> {
    let camera_index = episode
        .meta
        .cameras
        .iter()
        .position(|name| name == camera)
        .with_context(|| format!("{}: no camera '{camera}'", file.path.display()))?;
    let dim = pvr.encoder.feature_dim();
    let camera_frames: Vec<&RgbImage> = episode
        .steps
        .iter()
        .map(|r| &r.frames[camera_index])
        .collect();
    let mut features = Vec::with_capacity(episode.steps.len() * dim);
    for start in (0..camera_frames.len()).step_by(batch) {
        let steps = start..(start + batch).min(camera_frames.len());
        let windows = steps.len();
        let frames = encoders::window_frames(&camera_frames, pvr.window(), steps);
        let output = pvr.encode(&frames)?;
        if let Some(index) = output.iter().position(|v| !v.is_finite()) {
            return Err(Error::NonFiniteFeature {
                episode: format!("{} ({})", file.id(), file.path.display()),
                step: features.len() / dim + index / dim,
                index: index % dim,
            }
            .into());
        }
        features.extend_from_slice(&output);
        on_frames(windows);
    }
    let vector4 = |values: &[f32], what: &str, n: usize| -> anyhow::Result<[f32; 4]> {
        values.try_into().map_err(|_| {
            anyhow::anyhow!(
                "{}: step {n}: {what} has {} values, expected 4",
                file.path.display(),
                values.len()
            )
        })
    };
    let mut proprio = Vec::with_capacity(episode.steps.len());
    let mut action = Vec::with_capacity(episode.steps.len());
    for (n, record) in episode.steps.iter().enumerate() {
        proprio.push(vector4(&record.step.proprio, "proprio", n)?);
        action.push(vector4(&record.step.action, "action", n)?);
    }
    Ok(EpisodeRows {
        episode_id: file.id(),
        task: file.task.clone(),
        split: file.split.clone(),
        seed: file.seed,
        proprio,
        action,
        success: episode.steps.iter().map(|r| r.step.success).collect(),
        features,
        dim,
    })
}
