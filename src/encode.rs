//! The encode stage (`pvrkit encode`): an archive's frames through one frozen
//! PVR into its feature cache, as a typed request → plan → execute, so the CLI,
//! the study runner and any scheduler call the same code.
//!
//! [`plan`] reads the archive's metadata, checks that the selected episodes share
//! one rendering (camera, frame size, render quality), loads the encoder, opens or
//! creates the cache for that key and takes its one-writer lock. [`execute`]
//! encodes the episodes whose source file is new or changed (each source's SHA-256
//! is stored with its features) and writes each one atomically, so a killed run
//! loses at most the episode in flight.

use std::collections::{HashMap, HashSet};
use std::path::PathBuf;
use std::time::Instant;

use crate::archive::{Archive, Episode, EpisodeFile, EpisodeSummary};
use crate::cache::{self, Cache, CacheKey, EpisodeRows, Rendering, Source, WriterLock};
use crate::device::DeviceRequest;
use crate::encoders::{self, LoadedPvr, Placement, Precision, RgbImage};
use crate::{defaults, Error, Result};

/// What to encode, with what, into which cache.
#[derive(Clone, Debug)]
pub struct EncodeRequest {
    pub archive: PathBuf,
    /// PVR registry id.
    pub pvr: String,
    /// Weights file; `None`: as [`encoders::load`] finds it.
    pub weights: Option<PathBuf>,
    /// Camera whose frames to encode; `None`: the archive's first camera.
    pub camera: Option<String>,
    /// Frames per forward pass (a video PVR's windows of N_f frames: at least one window).
    pub batch: usize,
    /// Only shard K of N (1-based): episodes are split by a hash of their id.
    pub shard: Option<(u64, u64)>,
    pub splits: Vec<String>,
    /// Tasks to encode; empty: every task of the archive.
    pub tasks: Vec<String>,
    /// Skip cut-off archive files instead of encoding the steps they still hold.
    pub skip_damaged: bool,
    /// Where the encoder runs (`--device`).
    pub device: DeviceRequest,
    /// The encoder's precision (`--dtype`); part of the cache key unless f32.
    pub precision: Precision,
    /// Wait while another process writes the cache, instead of refusing.
    pub wait_for_lock: bool,
    pub cache: PathBuf,
}

/// An episode to encode unless its cached features are from the same file.
struct Planned {
    file: EpisodeFile,
    summary: EpisodeSummary,
}

impl Planned {
    fn steps(&self) -> u64 {
        self.summary
            .outcome
            .as_ref()
            .map_or(0, |outcome| u64::from(outcome.length))
    }
}

/// A checked request: the encoder loaded, the cache opened and locked.
pub struct Plan {
    request: EncodeRequest,
    episodes: Vec<Planned>,
    /// The ids of every episode of the archive (of any shard).
    in_archive: HashSet<String>,
    camera: String,
    pub pvr: LoadedPvr,
    /// The device and precision the encoder runs at.
    pub placement: Placement,
    pub cache: Cache,
    /// Steps of the planned episodes, as their metadata says (for progress).
    pub total_steps: u64,
    _lock: WriterLock,
}

/// What [`execute`] reports as it goes.
pub trait Observer {
    /// `steps` more steps are done (encoded, or found unchanged).
    fn steps_done(&mut self, steps: u64);
    /// Something the user should know that does not stop the run.
    fn warning(&mut self, message: String);
}

/// What a run did.
#[derive(Clone, Debug, PartialEq)]
pub struct Outcome {
    pub encoded: usize,
    pub unchanged: usize,
    pub skipped: usize,
    pub frames: u64,
    /// Bytes of the cache files written.
    pub bytes: u64,
    pub seconds: f64,
    /// Of `seconds`, those spent in the encoder's forward passes (with its
    /// preprocessing): the inference time behind Table III's T_p.
    pub encoder_seconds: f64,
    /// Cached episodes of this selection that the archive no longer holds (kept).
    pub leftover: Vec<String>,
    /// The run's inference time; `None` when it encoded nothing.
    pub timing: Option<EncodeTiming>,
}

/// The inference time of one encode run: what Table III's T_p is computed
/// from (`<study>/timing/encode/<pvr>.json`, written by a study's encode item
/// when it encoded something).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EncodeTiming {
    pub pvr: String,
    /// Steps encoded: one feature (one window of `window` frames) each.
    pub steps: u64,
    pub window: usize,
    /// Seconds in the encoder's forward passes, preprocessing included.
    pub encoder_seconds: f64,
    /// Frames per forward pass asked for (`--batch`), and the windows that made.
    pub batch_frames: usize,
    pub batch_windows: usize,
    pub device: String,
    /// The encoder's precision (f32 in files written before it was recorded).
    #[serde(default)]
    pub precision: Precision,
    /// CPU threads the forward passes ran on.
    pub threads: usize,
    /// What ran the large matmuls on the CPU (`kernels::gemm::Backend`):
    /// OpenBLAS's build string or `gemm crate`; empty in files written before
    /// it was recorded.
    #[serde(default)]
    pub matmul: String,
    pub host: String,
}

impl EncodeTiming {
    /// Adds another shard's steps and inference time (the shards of one
    /// encode run alike: the rest is this one's).
    pub fn add_shard(&mut self, other: &EncodeTiming) {
        self.steps += other.steps;
        self.encoder_seconds += other.encoder_seconds;
    }

    /// T_p: seconds of inference per step.
    pub fn seconds_per_step(&self) -> f64 {
        self.encoder_seconds / self.steps.max(1) as f64
    }

    /// The timing of `plan`'s run that ended with `outcome`; `None` when it encoded nothing.
    fn of(plan: &Plan, outcome: &Outcome) -> Option<Self> {
        let (pvr, request, at) = (&plan.pvr, &plan.request, &plan.placement);
        (outcome.frames > 0 && outcome.encoded > 0).then(|| EncodeTiming {
            pvr: pvr.id.clone(),
            steps: outcome.frames,
            window: pvr.window(),
            encoder_seconds: outcome.encoder_seconds,
            batch_frames: request.batch,
            batch_windows: windows_per_pass(request.batch, pvr.window()),
            device: crate::device::name(&at.device).to_string(),
            precision: at.precision,
            threads: rayon::current_num_threads(),
            matmul: if at.fast_cpu() {
                crate::kernels::gemm::Backend::current().describe()
            } else {
                String::new()
            },
            host: crate::process::hostname(),
        })
    }
}

/// Windows per forward pass for `batch` frames: as many frames as an image
/// PVR's pass (memory), and at least one window.
fn windows_per_pass(batch: usize, window: usize) -> usize {
    (batch / window.max(1)).max(1)
}

/// How many episodes the request selects from the archive, and how many of
/// them the cache holds in a file written after their archive file: the
/// done-check a study reads from disk (no hashing; `execute` compares each
/// episode's SHA-256).
pub fn coverage(request: &EncodeRequest) -> (usize, usize) {
    let Ok(archive) = Archive::open(&request.archive) else {
        return (0, 0);
    };
    let stored = Cache::open(&request.cache)
        .and_then(|cache| cache.stored())
        .unwrap_or_default();
    let stored = crate::cache::stored_by_id(&stored);
    let modified = |path: &std::path::Path| std::fs::metadata(path).and_then(|m| m.modified()).ok();
    let mut selected = 0;
    let mut covered = 0;
    for file in request.selected(&archive.episodes) {
        let id = file.id();
        selected += 1;
        let fresh = stored.get(&id).is_some_and(|episode| {
            matches!((modified(&episode.path), modified(&file.path)), (Some(a), Some(b)) if a >= b)
        });
        covered += fresh as usize;
    }
    (selected, covered)
}

/// A cached episode found to hold its source's features, but older than the
/// source file (a copy that did not keep modification times, a touched
/// archive): dated now, so that [`coverage`] — the done-check, which compares
/// times rather than hashing every episode — counts it again. Best effort: a
/// read-only cache stays as it is, and is only re-checked next time.
fn mark_checked(cached: &std::path::Path, source: &std::path::Path) {
    let modified = |path: &std::path::Path| std::fs::metadata(path).and_then(|m| m.modified()).ok();
    if let (Some(cached_at), Some(source_at)) = (modified(cached), modified(source)) {
        if cached_at < source_at {
            let _ = std::fs::File::options()
                .write(true)
                .open(cached)
                .and_then(|file| file.set_modified(std::time::SystemTime::now()));
        }
    }
}

/// The lock a run of shard `k` of `n` holds while it writes its episodes.
fn shard_lock_name(k: u64, n: u64) -> String {
    format!("_cache.shard-{k}-of-{n}.lock")
}

impl EncodeRequest {
    /// Every episode of `archive` through `pvr` into `cache`, with the defaults
    /// of `pvrkit encode` for the rest.
    pub fn new(archive: PathBuf, pvr: &str, cache: PathBuf) -> Self {
        EncodeRequest {
            archive,
            pvr: pvr.to_string(),
            weights: None,
            camera: None,
            batch: defaults::ENCODE_BATCH,
            shard: None,
            splits: defaults::ENCODE_SPLITS
                .iter()
                .map(|s| s.to_string())
                .collect(),
            tasks: Vec::new(),
            skip_damaged: false,
            device: DeviceRequest::Cpu,
            precision: Precision::F32,
            wait_for_lock: false,
            cache,
        }
    }

    /// Whether an episode of `task` and `split` belongs to the tasks and splits asked for.
    fn selects(&self, task: &str, split: &str) -> bool {
        self.splits.iter().any(|s| s == split)
            && (self.tasks.is_empty() || self.tasks.iter().any(|t| t == task))
    }

    /// The archive's episodes of the tasks, splits and shard asked for, in
    /// archive order. Shard K of N holds every N-th of the episodes the tasks
    /// and splits select, from the K-th on: shards differ in size by one
    /// episode at most, and together hold each episode once.
    pub fn selected<'a>(&self, episodes: &'a [EpisodeFile]) -> Vec<&'a EpisodeFile> {
        let chosen = episodes.iter().filter(|f| self.selects(&f.task, &f.split));
        match self.shard {
            None => chosen.collect(),
            Some((k, n)) => chosen
                .skip(k.saturating_sub(1) as usize)
                .step_by(n.max(1) as usize)
                .collect(),
        }
    }
}

/// Checks the request against the archive, loads the encoder and opens the cache.
pub fn plan(request: EncodeRequest) -> Result<Plan> {
    if request.batch == 0 {
        return Err(Error::InvalidArgument("--batch must be at least 1".into()));
    }
    let archive = Archive::open(&request.archive)?;
    if let Some(unknown) = request.tasks.iter().find(|t| !archive.tasks().contains(t)) {
        return Err(Error::InvalidArgument(format!(
            "{}: no task '{unknown}' in this archive (it has {})",
            archive.root.display(),
            archive.tasks().join(", ")
        )));
    }
    if let Some((k, n)) = request.shard {
        if k == 0 || k > n {
            return Err(Error::InvalidArgument(format!(
                "--shard {k}/{n}: K must be 1 to N"
            )));
        }
    }
    let mut episodes = Vec::new();
    for file in request.selected(&archive.episodes) {
        let summary = EpisodeSummary::read(&file.path)?;
        episodes.push(Planned {
            file: file.clone(),
            summary,
        });
    }
    let Some(first) = episodes.first() else {
        return Err(Error::InvalidArgument(format!(
            "{}: no episode in split(s) {}{}",
            archive.root.display(),
            request.splits.join(","),
            request
                .shard
                .map(|(k, n)| format!(" of shard {k}/{n}"))
                .unwrap_or_default()
        )));
    };
    let camera = request
        .camera
        .clone()
        .unwrap_or_else(|| first.summary.meta.cameras[0].clone());
    let rendering = Rendering::of_episode(&first.summary.meta, &camera);
    for episode in &episodes {
        if let Some(mismatch) = rendering.mismatch(&episode.summary.meta) {
            return Err(Error::BadEpisode {
                path: episode.file.path.clone(),
                reason: format!(
                    "{mismatch}; one cache holds one camera, frame size and render quality \
                     (here those of {})",
                    first.file.path.display()
                ),
            });
        }
    }

    let placement = Placement::new(request.device.candle()?, request.precision)?;
    let pvr = encoders::load(&request.pvr, request.weights.as_deref(), &placement)?;
    let key = CacheKey {
        pvr: pvr.id.clone(),
        weights_sha256: pvr.weights_sha256.clone(),
        preprocessing: pvr.preprocessing.clone(),
        camera: rendering.camera,
        image_size: rendering.image_size,
        render_quality: rendering.render_quality,
    };
    let archive_id = crate::archive::identity::read(&archive.root)?.map(|identity| identity.id);
    // The lock comes first: a second writer must not write the manifest of
    // its key into a cache another one is filling with features of its own.
    crate::atomic::create_dir_all(&request.cache)?;
    let take = |path: PathBuf| {
        if request.wait_for_lock {
            WriterLock::acquire_file_waiting(path)
        } else {
            WriterLock::acquire_file(path)
        }
    };
    // A shard holds the cache's own lock only while the manifest is made, so
    // shards started together take turns for it (and one started while a
    // whole encode runs waits for that to end, then finds its work done).
    let whole_cache = match request.shard {
        Some(_) => WriterLock::acquire_file_waiting(request.cache.join(cache::LOCK_FILE))?,
        None => take(request.cache.join(cache::LOCK_FILE))?,
    };
    let cache = Cache::open_or_create(
        &request.cache,
        &key,
        pvr.encoder.feature_dim(),
        &archive.root,
        archive_id.as_deref(),
    )?;
    // Shards write disjoint episode files of a cache whose key is now fixed:
    // each holds a lock of its own, so that the shards of one encode run side
    // by side (a study's shard items), and two runs of one shard take turns.
    let lock = match request.shard {
        Some((k, n)) => {
            let shard_lock = take(request.cache.join(shard_lock_name(k, n)))?;
            drop(whole_cache);
            shard_lock
        }
        None => whole_cache,
    };
    let total_steps = episodes.iter().map(Planned::steps).sum();
    Ok(Plan {
        camera: key.camera,
        in_archive: archive.episodes.iter().map(EpisodeFile::id).collect(),
        request,
        episodes,
        pvr,
        placement,
        cache,
        total_steps,
        _lock: lock,
    })
}

/// Encodes every planned episode whose cached features are missing or from
/// another version of its file.
pub fn execute(plan: Plan, observer: &mut dyn Observer) -> Result<Outcome> {
    let stored = plan.cache.stored()?;
    let stored: HashMap<String, &cache::StoredEpisode> = cache::stored_by_id(&stored);
    let started = Instant::now();
    let mut outcome = Outcome {
        encoded: 0,
        unchanged: 0,
        skipped: 0,
        frames: 0,
        bytes: 0,
        seconds: 0.0,
        encoder_seconds: 0.0,
        leftover: Vec::new(),
        timing: None,
    };
    for episode in &plan.episodes {
        let id = episode.file.id();
        let path = &episode.file.path;
        // Planned from the archive's listing: a file gone since is named as such.
        let sha256 = cache::file_sha256(path).map_err(|e| e.vanished(path, "encode"))?;
        if let Some(cached) = stored
            .get(&id)
            .filter(|s| s.source_sha256.as_deref() == Some(sha256.as_str()))
        {
            mark_checked(&cached.path, path);
            outcome.unchanged += 1;
            observer.steps_done(episode.steps());
            continue;
        }
        let read = Episode::read(path).map_err(|e| e.vanished(path, "encode"))?;
        if let Some(truncation) = &read.truncation {
            if plan.request.skip_damaged {
                observer.warning(format!(
                    "warning: {}: cut off at byte {}; skipped (--skip-damaged)",
                    path.display(),
                    truncation.offset
                ));
                outcome.skipped += 1;
                continue;
            }
            observer.warning(format!(
                "warning: {}: cut off at byte {}; encoding the {} step(s) it still holds",
                path.display(),
                truncation.offset,
                truncation.steps_recovered
            ));
        }
        if read.steps.is_empty() {
            observer.warning(format!(
                "warning: {}: no complete step; skipped",
                path.display()
            ));
            outcome.skipped += 1;
            continue;
        }
        let rows = encode_episode(
            &plan.pvr,
            &read,
            &episode.file,
            &plan.camera,
            plan.request.batch,
            &mut |steps, seconds| {
                outcome.encoder_seconds += seconds;
                observer.steps_done(steps as u64)
            },
        )?;
        outcome.bytes += plan.cache.write_episode(
            &rows,
            &Source {
                sha256,
                truncated: read.truncation.is_some(),
            },
        )?;
        outcome.frames += rows.len() as u64;
        outcome.encoded += 1;
    }
    outcome.seconds = started.elapsed().as_secs_f64();
    // Cached episodes the archive lacks belong to no shard: the first says them.
    let reports_leftovers = plan.request.shard.is_none_or(|(k, _)| k == 1);
    outcome.leftover = stored
        .keys()
        .filter(|id| reports_leftovers && !plan.in_archive.contains(*id))
        .filter(|id| {
            let mut parts = id.split('/');
            let (task, split) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""));
            plan.request.selects(task, split)
        })
        .cloned()
        .collect();
    outcome.leftover.sort();
    outcome.timing = EncodeTiming::of(&plan, &outcome);
    Ok(outcome)
}

/// Runs every step of one camera through the encoder, the windows of about
/// `batch` frames at a time, into the episode's cache rows.
pub fn encode_episode(
    pvr: &LoadedPvr,
    episode: &Episode,
    file: &EpisodeFile,
    camera: &str,
    batch: usize,
    on_steps: &mut dyn FnMut(usize, f64),
) -> Result<EpisodeRows> {
    let bad = |reason: String| Error::BadEpisode {
        path: file.path.clone(),
        reason,
    };
    let camera_index = episode
        .meta
        .cameras
        .iter()
        .position(|name| name == camera)
        .ok_or_else(|| bad(format!("no camera '{camera}'")))?;
    let dim = pvr.encoder.feature_dim();
    let camera_frames: Vec<&RgbImage> = episode
        .steps
        .iter()
        .map(|r| &r.frames[camera_index])
        .collect();
    let mut features = Vec::with_capacity(episode.steps.len() * dim);
    let batch = windows_per_pass(batch, pvr.window());
    for start in (0..camera_frames.len()).step_by(batch) {
        let steps = start..(start + batch).min(camera_frames.len());
        let windows = steps.len();
        let frames = encoders::window_frames(&camera_frames, pvr.window(), steps);
        let started = Instant::now();
        let output = pvr.encode(&frames)?;
        let seconds = started.elapsed().as_secs_f64();
        if let Some(index) = output.iter().position(|v| !v.is_finite()) {
            return Err(Error::NonFiniteFeature {
                episode: format!("{} ({})", file.id(), file.path.display()),
                step: features.len() / dim + index / dim,
                index: index % dim,
            });
        }
        features.extend_from_slice(&output);
        on_steps(windows, seconds);
    }
    let vector4 = |values: &[f32], what: &str, n: usize| -> Result<[f32; 4]> {
        values.try_into().map_err(|_| {
            bad(format!(
                "step {n}: {what} has {} values, expected 4",
                values.len()
            ))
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_split_the_episodes_evenly_and_together_cover_them_once() {
        let episodes: Vec<EpisodeFile> = (0..11)
            .map(|seed| EpisodeFile {
                task: if seed % 2 == 0 { "a" } else { "b" }.into(),
                split: "train".into(),
                seed,
                path: PathBuf::from(format!("{seed}.mcap")),
            })
            .collect();
        let request = |shard| EncodeRequest {
            shard,
            tasks: vec!["a".into(), "b".into()],
            ..EncodeRequest::new("archive".into(), "pixels", "cache".into())
        };
        let whole: Vec<String> = request(None)
            .selected(&episodes)
            .iter()
            .map(|f| f.id())
            .collect();
        let mut joined = Vec::new();
        for k in 1..=3 {
            let shard = request(Some((k, 3))).selected(&episodes);
            assert!((3..=4).contains(&shard.len()), "shard {k}: {}", shard.len());
            joined.extend(shard.iter().map(|f| f.id()));
        }
        joined.sort();
        let mut expected = whole.clone();
        expected.sort();
        assert_eq!(joined, expected, "each episode in exactly one shard");
        // The tasks filter comes first: shards split what is selected.
        let only_a = EncodeRequest {
            tasks: vec!["a".into()],
            ..request(Some((2, 2)))
        };
        let ids: Vec<u64> = only_a.selected(&episodes).iter().map(|f| f.seed).collect();
        assert_eq!(ids, [2, 6, 10]);
    }
}
