//! A study: the grid of the paper's experiment as a TOML file — the archive
//! to record, the PVRs, the augmentations, seeds and training steps, the
//! evaluation — and where each stage's outputs live under the study's
//! output directory. `pvrkit study run` executes it, `pvrkit study status`
//! reads back what is done, and `pvrkit report` reads the same layout.
//!
//! The output layout is [`layout`]'s.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub mod check;
pub mod layout;
pub mod policies;
mod run;
pub mod timing;
mod work;

pub use layout::{Layout, ENCODE_TIMING_DIR, LOCK_FILE, STAGE_FILE, STUDY_FILE};

pub use run::{run, run_items, RunOutcome, RunRequest};
pub use work::{folded_work, DiskState, ItemListing, Progress, Stage, StageStatus, Work, WorkItem};

pub use self::policies::PolicyEntry;
use crate::augment::Augmentation;
use crate::defaults;
use crate::device::DeviceRequest;
use crate::encoders::Precision;
use crate::policy::train::{task_set_name, BcRequest, TaskConditioning};
use crate::policy::{ChunkExecution, PolicyKind};
use crate::stored_path::normalize;
use crate::suite::Suite;
use crate::{Error, Result};

/// A parsed study file; relative paths in it are resolved against the
/// file's directory.
#[derive(Clone, Debug, Serialize)]
pub struct Study {
    pub file: PathBuf,
    pub name: String,
    /// The output directory (`[study] out`, default `out/<name>` beside the file).
    pub out: PathBuf,
    pub workers: Option<u32>,
    pub archive: ArchiveSettings,
    pub cache: CacheSettings,
    pub pvrs: Vec<PvrSettings>,
    /// `[train]`, when the study trains the paper's MLP from it (written, or
    /// implied by a file without `[[policy]]` entries).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub train: Option<TrainSettings>,
    /// The causal-transformer runs (Table II), if any.
    pub ct: Option<TransformerSettings>,
    /// The `[[policy]]` entries of the file.
    #[serde(rename = "policy", skip_serializing_if = "Vec::is_empty")]
    pub listed: Vec<PolicyEntry>,
    /// Every policy the study trains: `[train]`'s MLP (unless the file lists
    /// `[[policy]]` entries and no `[train]`), `[ct]`'s transformer, then the
    /// `[[policy]]` entries.
    #[serde(skip)]
    pub policies: Vec<PolicyEntry>,
    /// What the file should say otherwise (one line each), for the CLI to print.
    #[serde(skip)]
    pub notes: Vec<String>,
    pub probe: ProbeSettings,
    /// `[encode]`: how each PVR's encode is split into work items.
    #[serde(skip_serializing_if = "EncodeSettings::is_default")]
    pub encode: EncodeSettings,
    pub evaluate: EvaluateSettings,
    pub inspect: InspectSettings,
    /// `[device]` (over `[study] device`): where encode, train and evaluate run.
    pub device: DeviceSettings,
}

/// Where the stages that can use a GPU run, and the encoders' precision:
/// `[study] device` for all of them, `[device]` per stage over it.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DeviceSettings {
    pub encode: DeviceRequest,
    pub train: DeviceRequest,
    pub evaluate: DeviceRequest,
    /// The encoders' precision (`f32`, `bf16`, `f16`); in the cache keys.
    #[serde(rename = "dtype")]
    pub precision: Precision,
    /// The share of one GPU a GPU item asks an executor for (Ray's
    /// `num_gpus`): 0.25 lets four items share a GPU.
    pub gpus_per_item: f64,
}

impl Default for DeviceSettings {
    fn default() -> Self {
        DeviceSettings {
            encode: DeviceRequest::Cpu,
            train: DeviceRequest::Cpu,
            evaluate: DeviceRequest::Cpu,
            precision: Precision::F32,
            gpus_per_item: 1.0,
        }
    }
}

/// `[device]` as written: each field over `[study] device`.
#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct DeviceTable {
    encode: Option<DeviceRequest>,
    train: Option<DeviceRequest>,
    evaluate: Option<DeviceRequest>,
    dtype: Option<Precision>,
    gpus_per_item: Option<f64>,
}

impl DeviceSettings {
    /// `[device]` over `[study] device` (`all`); a problem says which key.
    fn of(all: Option<DeviceRequest>, table: DeviceTable) -> std::result::Result<Self, String> {
        let all = all.unwrap_or(DeviceRequest::Cpu);
        let settings = DeviceSettings {
            encode: table.encode.unwrap_or(all),
            train: table.train.unwrap_or(all),
            evaluate: table.evaluate.unwrap_or(all),
            precision: table.dtype.unwrap_or_default(),
            gpus_per_item: table.gpus_per_item.unwrap_or(1.0),
        };
        let stages = [
            ("encode", settings.encode),
            ("train", settings.train),
            ("evaluate", settings.evaluate),
        ];
        if let Some((stage, _)) = stages.iter().find(|(_, d)| *d == DeviceRequest::Auto) {
            return Err(format!(
                "[device] {stage} = \"auto\": a study places each item on a CPU or a GPU \
                 before it runs; say \"cpu\" or \"cuda\""
            ));
        }
        if !(settings.gpus_per_item > 0.0 && settings.gpus_per_item <= 1.0) {
            return Err(format!(
                "[device] gpus_per_item = {}: expected a share of one GPU, in (0, 1]",
                settings.gpus_per_item
            ));
        }
        Ok(settings)
    }
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ArchiveSettings {
    /// The simulator suite of the tasks (`metaworld`, `fetch`); the defaults
    /// of `camera` and `max_steps` are the suite's.
    #[serde(default)]
    pub suite: Suite,
    pub tasks: Vec<String>,
    #[serde(default = "default_train_episodes")]
    pub train_episodes: u32,
    #[serde(default = "default_test_episodes")]
    pub test_episodes: u32,
    #[serde(default = "default_camera")]
    pub camera: String,
    #[serde(default = "default_image_size")]
    pub image_size: u32,
    #[serde(default = "default_max_steps")]
    pub max_steps: u32,
    /// `default` (MetaWorld's own rendering) or `fast`.
    #[serde(default = "default_render")]
    pub render: String,
    /// An archive to use (and extend) instead of `OUT/archive`, relative to
    /// the study file; other studies may share it.
    pub path: Option<PathBuf>,
    /// Record the episodes the archive lacks; `false`: their absence is an error.
    #[serde(default = "default_record")]
    pub record: bool,
}

#[derive(Clone, Debug, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct CacheSettings {
    /// The cache store (default `OUT/cache`), relative to the study file; each
    /// cache lies in it at a directory named by its key and its archive, so
    /// studies that share a store share the caches they have in common.
    pub root: Option<PathBuf>,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct PvrSettings {
    pub id: String,
    /// The checkpoint, for PVRs that have one (relative to the study file).
    pub weights: Option<PathBuf>,
    /// The augmentations of the single-task policies (the paper's MLP grid)
    /// for this PVR [default: their own, e.g. `[train] augmentations`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub augmentations: Option<Vec<Augmentation>>,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct TrainSettings {
    #[serde(default = "default_augmentations")]
    pub augmentations: Vec<Augmentation>,
    /// Seeds 0..seeds.
    #[serde(default = "default_seeds")]
    pub seeds: u64,
    #[serde(default = "default_steps")]
    pub steps: usize,
    #[serde(default = "default_batch")]
    pub batch: usize,
    #[serde(default = "default_lr")]
    pub lr: f32,
}

/// `[ct]`: one multi-task causal transformer per (PVR, augmentation, seed),
/// trained on the union of the task set's demos and evaluated on each task.
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct TransformerSettings {
    /// The PVRs (ids of `[[pvr]]` entries) [default: all of them].
    pub pvrs: Option<Vec<String>>,
    /// The task set [default: the archive's tasks].
    pub tasks: Option<Vec<String>>,
    #[serde(default = "default_ct_augmentations")]
    pub augmentations: Vec<Augmentation>,
    #[serde(default = "default_seeds")]
    pub seeds: u64,
    #[serde(default = "default_ct_steps")]
    pub steps: usize,
    #[serde(default = "default_batch")]
    pub batch: usize,
    #[serde(default = "default_lr")]
    pub lr: f32,
    #[serde(default)]
    pub task_conditioning: TaskConditioning,
    #[serde(default)]
    pub chunk_execution: ChunkExecution,
    /// The network's sizes [default: the paper's and pvrkit's, `policy/types/ct.rs`].
    pub context: Option<usize>,
    pub chunk: Option<usize>,
    pub width: Option<usize>,
    pub heads: Option<usize>,
    pub mlp_ratio: Option<usize>,
    pub dropout: Option<f32>,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ProbeSettings {
    #[serde(default = "default_probe_seeds")]
    pub seeds: u64,
    #[serde(default = "default_probe_steps")]
    pub steps: usize,
}

#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct EncodeSettings {
    /// Work items each PVR's encode is split into (`encode --shard K/N`),
    /// which run side by side under the Ray executor; absent: one per
    /// `defaults::ENCODE_SHARD_EPISODES` episodes of the archive.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub shards: Option<u64>,
}

impl EncodeSettings {
    fn is_default(&self) -> bool {
        *self == EncodeSettings::default()
    }
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct EvaluateSettings {
    /// Closed-loop episodes per run, on the test seeds.
    #[serde(default = "default_eval_episodes")]
    pub episodes: u32,
    /// Episodes per work item: a run's evaluation split into items of
    /// consecutive seeds (the Ray executor runs them side by side; the local
    /// executor joins them again); absent: one item per run.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episodes_per_item: Option<u32>,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct InspectSettings {
    /// Episodes written to OUT/inspect/ as rerun recordings (ids
    /// `<task>/<split>/<seed>`); default: the first test episode of the first task.
    pub episodes: Option<Vec<String>>,
}

// The study file's defaults are the subcommands' (crate::defaults).
fn default_ct_augmentations() -> Vec<Augmentation> {
    vec![Augmentation::None, Augmentation::Te]
}
fn default_ct_steps() -> usize {
    defaults::CT_STEPS
}
fn default_train_episodes() -> u32 {
    defaults::TRAIN_EPISODES
}
fn default_test_episodes() -> u32 {
    defaults::TEST_EPISODES
}
/// `[archive] camera` and `max_steps` default to the suite's (serde's
/// defaults cannot look at another field): filled in before parsing.
fn fill_suite_defaults(file: &mut toml::Table) {
    let Some(toml::Value::Table(archive)) = file.get_mut("archive") else {
        return;
    };
    let Some(suite) = archive
        .get("suite")
        .and_then(toml::Value::as_str)
        .and_then(|name| <Suite as clap::ValueEnum>::from_str(name, false).ok())
    else {
        return;
    };
    archive
        .entry("camera")
        .or_insert_with(|| suite.default_camera().into());
    archive
        .entry("max_steps")
        .or_insert_with(|| i64::from(suite.default_max_steps()).into());
}

fn default_camera() -> String {
    defaults::CAMERA.into()
}
fn default_image_size() -> u32 {
    defaults::IMAGE_SIZE
}
fn default_max_steps() -> u32 {
    defaults::MAX_STEPS
}
fn default_render() -> String {
    defaults::RENDER.into()
}
fn default_record() -> bool {
    true
}
fn default_augmentations() -> Vec<Augmentation> {
    vec![Augmentation::None, Augmentation::Flare, Augmentation::Te]
}
fn default_seeds() -> u64 {
    defaults::TRAIN_SEEDS
}
fn default_steps() -> usize {
    defaults::TRAIN_STEPS
}
fn default_batch() -> usize {
    defaults::TRAIN_BATCH
}
fn default_lr() -> f32 {
    defaults::TRAIN_LR
}
fn default_probe_seeds() -> u64 {
    defaults::PROBE_SEEDS
}
fn default_probe_steps() -> usize {
    defaults::PROBE_STEPS
}
fn default_eval_episodes() -> u32 {
    defaults::EVAL_EPISODES
}

/// The file as written; `Study` is this with paths resolved.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct StudyFile {
    study: Header,
    archive: ArchiveSettings,
    cache: Option<CacheSettings>,
    pvr: Vec<PvrSettings>,
    train: Option<TrainSettings>,
    ct: Option<TransformerSettings>,
    policy: Option<Vec<toml::Table>>,
    probe: Option<ProbeSettings>,
    encode: Option<EncodeSettings>,
    evaluate: Option<EvaluateSettings>,
    inspect: Option<InspectSettings>,
    device: Option<DeviceTable>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Header {
    name: String,
    out: Option<PathBuf>,
    workers: Option<u32>,
    /// Where every stage that can use a GPU runs (`[device]` per stage over it).
    device: Option<DeviceRequest>,
}

/// The most episodes of a split: train seeds count up from 0 and test seeds
/// from 1 000 000 (`archive::TEST_SEED_START`), so more would mix the two.
pub const MAX_EPISODES: u64 = crate::archive::TEST_SEED_START - crate::archive::TRAIN_SEED_START;
/// The most seeds of a training condition or the probe (the paper runs 3).
pub const MAX_SEEDS: u64 = 1000;

impl Study {
    pub fn load(file: &Path) -> Result<Study> {
        let text = std::fs::read_to_string(file).map_err(|e| Error::io(file, e))?;
        Study::parse(&text, file)
    }

    /// Parses `text` as the study file `file` (used to resolve relative
    /// paths); a file with mistakes is refused with every one of them.
    pub fn parse(text: &str, file: &Path) -> Result<Study> {
        let (study, problems) = Study::parse_listing_problems(text, file)?;
        if problems.is_empty() {
            Ok(study)
        } else {
            Err(Error::BadStudy {
                path: file.to_path_buf(),
                reason: check::list(&problems),
            })
        }
    }

    /// The study of `text` and the mistakes found in its settings (each
    /// naming its table or entry); an error where the file cannot be read as
    /// a study at all (TOML syntax, an unknown key, a missing table).
    pub fn parse_listing_problems(text: &str, file: &Path) -> Result<(Study, Vec<String>)> {
        let bad = |reason: String| Error::BadStudy {
            path: file.to_path_buf(),
            reason,
        };
        let mut problems = Vec::new();
        let mut value: toml::Table = toml::from_str(text).map_err(|e| bad(e.to_string()))?;
        fill_suite_defaults(&mut value);
        let parsed: StudyFile = value
            .try_into()
            .map_err(|e: toml::de::Error| bad(e.to_string()))?;
        let base = file.parent().unwrap_or(Path::new("."));
        let resolve = |path: &Path| {
            if path.is_absolute() {
                path.to_path_buf()
            } else {
                normalize(&base.join(path))
            }
        };
        let name = parsed.study.name;
        if name.is_empty() || name.contains(['/', '\\']) {
            problems.push(format!(
                "[study] name {name:?} must be a non-empty name without slashes"
            ));
        }
        let out = match &parsed.study.out {
            Some(out) => resolve(out),
            None => normalize(&base.join("out").join(&name)),
        };
        let mut archive = parsed.archive;
        archive.path = archive.path.as_deref().map(resolve);
        let mut cache = parsed.cache.unwrap_or_default();
        cache.root = cache.root.as_deref().map(resolve);
        if archive.tasks.is_empty() {
            problems.push("[archive] tasks is empty".into());
        }
        if !["default", "fast"].contains(&archive.render.as_str()) {
            problems.push(format!(
                "[archive] render {:?}: expected \"default\" or \"fast\"",
                archive.render
            ));
        }
        if archive.test_episodes == 0 || archive.train_episodes == 0 {
            problems.push(
                "[archive] train_episodes and test_episodes must be at least 1 (training \
                 needs train episodes, the probe and evaluation test seeds)"
                    .into(),
            );
        }
        let mut pvrs = parsed.pvr;
        if pvrs.is_empty() {
            problems.push("no [[pvr]] entries".into());
        }
        let mut seen = std::collections::HashSet::new();
        for pvr in pvrs.iter_mut() {
            if !seen.insert(pvr.id.clone()) {
                problems.push(format!("PVR {:?} is listed twice", pvr.id));
            }
            pvr.weights = pvr.weights.as_deref().map(resolve);
        }
        let train_written = parsed.train.is_some();
        let train = parsed
            .train
            .unwrap_or_else(|| toml::from_str("").expect("every [train] field has a default"));
        if train.seeds == 0 {
            problems.push("[train] needs at least one seed".into());
        }
        let mut listed = Vec::new();
        for (index, table) in parsed.policy.unwrap_or_default().into_iter().enumerate() {
            match PolicyEntry::parse(table, index + 1, &archive) {
                Ok(entry) => listed.push(entry),
                Err(problem) => problems.push(problem),
            }
        }
        let mut policies = Vec::new();
        let train = (train_written || listed.is_empty()).then_some(train);
        if let Some(train) = &train {
            policies.push(PolicyEntry::of_train(train, &archive));
        }
        let mut notes = Vec::new();
        if let Some(ct) = &parsed.ct {
            match PolicyEntry::of_ct(ct, &archive) {
                Ok(entry) => policies.push(entry),
                Err(problem) => problems.push(problem),
            }
            notes.push(format!(
                "{}: [ct] is read as [[policy]] kind = \"ct\", multi_task = true (its keys as they are)",
                file.display()
            ));
        }
        policies.extend(listed.iter().cloned());
        let ids: Vec<String> = pvrs.iter().map(|pvr| pvr.id.clone()).collect();
        problems.extend(
            policies
                .iter()
                .flat_map(|entry| entry.problems(&archive, &ids)),
        );
        let trains_something = policies.iter().any(|entry| {
            pvrs.iter()
                .filter(|pvr| entry.covers(&pvr.id))
                .any(|pvr| !augmentations_for(entry, pvr).is_empty())
        });
        if !trains_something && !policies.is_empty() {
            problems.push(String::from(
                "[train] augmentations is empty (and so is every [[pvr]] augmentations) and \
                 there is no [ct] or [[policy]]: nothing to train",
            ));
        }
        let probe: ProbeSettings = parsed
            .probe
            .unwrap_or_else(|| toml::from_str("").expect("defaults"));
        let evaluate: EvaluateSettings = parsed
            .evaluate
            .unwrap_or_else(|| toml::from_str("").expect("defaults"));
        // Counts that become lists (work items, seeds): a mistyped or damaged
        // number is an error here, not a request for gigabytes later.
        let counts = [
            (
                "[archive] train_episodes",
                archive.train_episodes as u64,
                MAX_EPISODES,
            ),
            (
                "[archive] test_episodes",
                archive.test_episodes as u64,
                MAX_EPISODES,
            ),
            (
                "[evaluate] episodes",
                evaluate.episodes as u64,
                MAX_EPISODES,
            ),
            (
                "[train] seeds",
                train.as_ref().map_or(1, |t| t.seeds),
                MAX_SEEDS,
            ),
            ("[probe] seeds", probe.seeds, MAX_SEEDS),
        ];
        for (what, count, most) in counts.iter().filter(|(_, count, most)| count > most) {
            problems.push(format!("{what} = {count}: at most {most}"));
        }
        let encode = parsed.encode.unwrap_or_default();
        let archive_episodes =
            archive.tasks.len() as u64 * u64::from(archive.train_episodes + archive.test_episodes);
        if let Some(shards) = encode.shards {
            if shards == 0 || shards > archive_episodes.max(1) {
                problems.push(format!(
                    "[encode] shards = {shards}: from 1 to the archive's {archive_episodes} \
                     episodes (each shard encodes some)"
                ));
            }
        }
        if evaluate.episodes_per_item == Some(0) {
            problems.push("[evaluate] episodes_per_item = 0: at least 1".into());
        }
        let device = DeviceSettings::of(parsed.study.device, parsed.device.unwrap_or_default())
            .unwrap_or_else(|problem| {
                problems.push(problem);
                DeviceSettings::default()
            });
        if device.train == DeviceRequest::Cuda {
            if let Some(entry) = policies.iter().find(|entry| !entry.kind.trains_on_gpu()) {
                problems.push(format!(
                    "[device] train = \"cuda\": {} policies train on the CPU only; \
                     set `train = \"cpu\"` under [device]",
                    entry.kind.name()
                ));
            }
        }
        let study = Study {
            file: file.to_path_buf(),
            name,
            out,
            workers: parsed.study.workers,
            archive,
            cache,
            pvrs,
            train,
            ct: parsed.ct,
            listed,
            policies,
            notes,
            probe,
            encode,
            evaluate,
            inspect: parsed.inspect.unwrap_or(InspectSettings { episodes: None }),
            device,
        };
        // One mistake can be found by two checks (a count and its entry's).
        let mut seen = std::collections::HashSet::new();
        problems.retain(|problem| seen.insert(problem.clone()));
        Ok((study, problems))
    }

    /// `[archive] path`, else `OUT/archive`.
    pub fn archive_dir(&self) -> PathBuf {
        self.archive
            .path
            .clone()
            .unwrap_or_else(|| self.layout().archive_dir())
    }

    /// `[cache] root`, else `OUT/cache`.
    pub fn cache_root(&self) -> PathBuf {
        self.cache
            .root
            .clone()
            .unwrap_or_else(|| self.layout().cache_dir())
    }

    /// Finds the archive's identity and each PVR's cache directory in the
    /// cache root: named by the cache key the study's settings give (PVR,
    /// weights, preprocessing, camera, frame size, render) and the archive's
    /// identity. `make_identity`: give the archive one if it has none (with
    /// its directory); otherwise an archive without one (none recorded yet)
    /// has no caches either, and its caches' directories do not exist.
    pub fn locate(&self, make_identity: bool) -> Result<Located> {
        let archive = self.archive_dir();
        let identity = if make_identity {
            if !self.archive.record && !archive.is_dir() {
                return Err(Error::BadStudy {
                    path: self.file.clone(),
                    reason: format!(
                        "[archive] path {} does not exist, and record = false",
                        archive.display()
                    ),
                });
            }
            Some(crate::archive::identity::ensure(&archive)?)
        } else if archive.is_dir() {
            // A study over an archive recorded before pvrkit kept identities
            // gives it one on first sight; a read-only one stays without.
            crate::archive::identity::ensure(&archive)
                .ok()
                .or(crate::archive::identity::read(&archive)?)
        } else {
            None
        };
        let archive_id = identity.map(|identity| identity.id);
        let mut caches = BTreeMap::new();
        let mut without_weights = BTreeMap::new();
        for pvr in &self.pvrs {
            let dir = match crate::encoders::identify(
                &pvr.id,
                pvr.weights.as_deref(),
                self.device.precision,
            ) {
                Ok(identity) => crate::cache::store_dir(
                    &self.cache_root(),
                    &self.cache_key_of(pvr, identity),
                    archive_id.as_deref(),
                ),
                // Only looking: a PVR whose checkpoint is not in place yet has no
                // cache, and its work is still listed (run needs the weights).
                Err(error @ Error::WeightsNotFound { .. }) if !make_identity => {
                    without_weights.insert(pvr.id.clone(), error.to_string());
                    self.cache_root().join(format!("{}-no-weights", pvr.id))
                }
                Err(error) => return Err(self.pvr_error(pvr, error)),
            };
            caches.insert(pvr.id.clone(), dir);
        }
        Ok(Located {
            archive_id,
            caches,
            without_weights,
        })
    }

    fn pvr_error(&self, pvr: &PvrSettings, error: Error) -> Error {
        Error::BadStudy {
            path: self.file.clone(),
            reason: format!("[[pvr]] {}: {error}", pvr.id),
        }
    }

    /// The key of the features `encode` will make for `pvr` from this
    /// study's archive (it checks the archive's episodes against the same
    /// camera, size and render).
    pub fn cache_key(&self, pvr: &PvrSettings) -> Result<crate::cache::CacheKey> {
        // The weights named (or found) for the entry: an error names the study too.
        let identity =
            crate::encoders::identify(&pvr.id, pvr.weights.as_deref(), self.device.precision)
                .map_err(|error| self.pvr_error(pvr, error))?;
        Ok(self.cache_key_of(pvr, identity))
    }

    fn cache_key_of(
        &self,
        pvr: &PvrSettings,
        identity: crate::encoders::PvrIdentity,
    ) -> crate::cache::CacheKey {
        crate::cache::CacheKey {
            pvr: pvr.id.clone(),
            weights_sha256: identity.weights_sha256,
            preprocessing: identity.preprocessing,
            camera: self.archive.camera.clone(),
            image_size: (self.archive.image_size, self.archive.image_size),
            render_quality: self.archive.render.clone(),
        }
    }

    /// The paths under the study's output directory.
    pub fn layout(&self) -> Layout<'_> {
        Layout::new(&self.out)
    }

    /// The metrics of the PVR's own features.
    pub fn metrics_file(&self, pvr: &str) -> PathBuf {
        self.layout().metrics_file(pvr)
    }

    pub fn probe_file(&self, pvr: &str) -> PathBuf {
        self.layout().probe_file(pvr)
    }

    pub fn runs_dir(&self) -> PathBuf {
        self.layout().runs_dir()
    }

    pub fn eval_dir(&self) -> PathBuf {
        self.layout().eval_dir()
    }

    pub fn report_dir(&self) -> PathBuf {
        self.layout().report_dir()
    }

    pub fn inspect_dir(&self) -> PathBuf {
        self.layout().inspect_dir()
    }

    /// The augmentations the single-task policies use on `pvr` (the paper's
    /// grid, whose inputs the metrics measure), in the order first listed.
    pub fn augmentations_of(&self, pvr: &PvrSettings) -> Vec<Augmentation> {
        let mut all = Vec::new();
        for entry in self
            .policies
            .iter()
            .filter(|e| e.pvr_augmentations && e.covers(&pvr.id))
        {
            for &augmentation in augmentations_for(entry, pvr) {
                if !all.contains(&augmentation) {
                    all.push(augmentation);
                }
            }
        }
        all
    }

    /// Every augmentation some PVR's single-task policies are trained with, in the order first listed.
    pub fn all_augmentations(&self) -> Vec<Augmentation> {
        let mut all = Vec::new();
        for pvr in &self.pvrs {
            for augmentation in self.augmentations_of(pvr) {
                if !all.contains(&augmentation) {
                    all.push(augmentation);
                }
            }
        }
        all
    }

    /// Every training cell, entry by entry: (PVR, task — a multi-task
    /// entry's task set —, augmentation, seed).
    pub fn train_cells(&self) -> Vec<TrainCell> {
        let mut cells = Vec::new();
        for (index, entry) in self.policies.iter().enumerate() {
            let tasks = if entry.multi_task {
                vec![task_set_name(&entry.tasks)]
            } else {
                entry.tasks.clone()
            };
            for pvr in self.pvrs.iter().filter(|pvr| entry.covers(&pvr.id)) {
                for task in &tasks {
                    for &augmentation in augmentations_for(entry, pvr) {
                        for seed in 0..entry.seeds {
                            cells.push(TrainCell {
                                pvr: pvr.id.clone(),
                                task: task.clone(),
                                augmentation,
                                seed,
                                policy: entry.kind,
                                entry: index,
                            });
                        }
                    }
                }
            }
        }
        cells
    }

    /// What `pvrkit train` is asked for to make the cell's run.
    pub fn train_request(&self, cell: &TrainCell) -> BcRequest {
        let mut request = self.policies[cell.entry].request(
            &cell.task,
            cell.augmentation,
            cell.seed,
            self.runs_dir(),
        );
        if self.device.train == DeviceRequest::Cuda {
            // Checked when the item runs, on the node it runs on.
            request.engine = crate::policy::Engine::CandleCuda;
        }
        request
    }

    /// How the runs that act in chunks execute them when evaluated (the
    /// first such entry's setting: one evaluation takes one).
    pub fn chunk_execution(&self) -> ChunkExecution {
        self.policies
            .iter()
            .find(|entry| entry.kind.acts_in_chunks())
            .map(|entry| entry.chunk_execution)
            .unwrap_or_default()
    }

    pub fn run_dir(&self, cell: &TrainCell) -> PathBuf {
        self.train_request(cell).run_dir(&cell.pvr, cell.seed)
    }
}

/// The name of a metrics file under `OUT/metrics/`: `<pvr>` for the plain
/// features, `<pvr>+<augmentation>` with one appended, `<augmentation>-alone`
/// for the augmentation vector alone.
pub fn metrics_name(pvr: &str, measured: crate::metrics::Measured) -> String {
    match (measured.augmentation, measured.only_augmentation) {
        (Augmentation::None, _) => pvr.to_string(),
        (augmentation, false) => format!("{pvr}+{augmentation}"),
        (augmentation, true) => format!("{augmentation}-alone"),
    }
}

/// Where a study's archive and caches are (`Study::locate`).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Located {
    /// The archive's identity; `None` before it is made.
    pub archive_id: Option<String>,
    /// Each PVR's cache directory.
    pub caches: BTreeMap<String, PathBuf>,
    /// PVRs whose checkpoint was not found (when only looking): why. Their
    /// cache directories cannot exist.
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub without_weights: BTreeMap<String, String>,
}

impl Located {
    pub fn cache_dir(&self, pvr: &str) -> PathBuf {
        self.caches.get(pvr).cloned().unwrap_or_default()
    }
}

/// `study.json`: what a study run found where. Its paths are relative to
/// the output directory holding it (`stored_path`), resolved when read.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct StudyRecord {
    pub name: String,
    pub file: PathBuf,
    pub archive: PathBuf,
    pub archive_id: Option<String>,
    pub caches: BTreeMap<String, PathBuf>,
    /// The output directory when written (absolute): the paths' hint.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub out_hint: Option<PathBuf>,
    /// The study file's settings, every default filled in.
    pub settings: serde_json::Value,
}

impl StudyRecord {
    /// The record of `study` as its output directory holds it.
    pub fn new(study: &Study, located: &Located) -> Self {
        let out = &study.out;
        let stored = |path: &Path| crate::stored_path::store(path, out).0;
        StudyRecord {
            name: study.name.clone(),
            file: stored(&study.file),
            archive: stored(&study.archive_dir()),
            archive_id: located.archive_id.clone(),
            caches: located
                .caches
                .iter()
                .map(|(pvr, dir)| (pvr.clone(), stored(dir)))
                .collect(),
            out_hint: Some(crate::stored_path::store(out, out).1),
            settings: serde_json::to_value(study).unwrap_or_default(),
        }
    }

    /// `dir/study.json`, if there is one, its paths resolved.
    pub fn read(dir: &Path) -> Result<Option<StudyRecord>> {
        let path = Layout::new(dir).study_file();
        let Some(text) = crate::atomic::read_if_exists(&path)? else {
            return Ok(None);
        };
        let mut record: StudyRecord =
            serde_json::from_str(&text).map_err(|error| Error::BadStudy {
                path,
                reason: format!("not a pvrkit study record: {error}"),
            })?;
        let hint = record.out_hint.clone();
        let resolve = |stored: &Path| {
            let hint = hint
                .as_ref()
                .map(|out| crate::stored_path::normalize(&out.join(stored)));
            crate::stored_path::resolve(stored, dir, hint.as_deref())
        };
        record.file = resolve(&record.file);
        record.archive = resolve(&record.archive);
        for cache in record.caches.values_mut() {
            *cache = resolve(cache);
        }
        Ok(Some(record))
    }
}

/// The newest modification time of the files under `dir` (None: no files),
/// leaving out what records use rather than content (locks, which their
/// holders touch, use records, and the temp files a killed writer left).
pub fn newest_file(dir: &Path) -> Option<std::time::SystemTime> {
    let mut newest = None;
    let mut pending = vec![dir.to_path_buf()];
    while let Some(dir) = pending.pop() {
        for entry in std::fs::read_dir(&dir).ok()?.flatten() {
            let path = entry.path();
            let name = entry.file_name();
            if name == crate::cache::store::USES_DIR
                || crate::cache::is_lock_name(&name)
                || crate::atomic::is_temp_name(&name)
            {
                continue;
            }
            if path.is_dir() {
                pending.push(path);
            } else if let Ok(modified) = entry.metadata().and_then(|m| m.modified()) {
                newest = newest.max(Some(modified));
            }
        }
    }
    newest
}

/// Whether `output` exists and is newer than every input (files or directories).
pub fn up_to_date(output: &Path, inputs: &[PathBuf]) -> bool {
    let Ok(written) = std::fs::metadata(output).and_then(|m| m.modified()) else {
        return false;
    };
    inputs.iter().all(|input| {
        let newest = if input.is_dir() {
            newest_file(input)
        } else {
            std::fs::metadata(input).and_then(|m| m.modified()).ok()
        };
        newest.is_some_and(|newest| newest <= written)
    })
}

impl Study {
    /// The episodes to inspect and their `.rrd` files.
    pub fn inspect_files(&self) -> Vec<(String, PathBuf)> {
        let episodes = self.inspect.episodes.clone().unwrap_or_else(|| {
            vec![format!(
                "{}/test/{}",
                self.archive.tasks[0],
                crate::archive::TEST_SEED_START
            )]
        });
        episodes
            .into_iter()
            .map(|id| {
                let file = self
                    .inspect_dir()
                    .join(format!("{}.rrd", id.replace('/', "-")));
                (id, file)
            })
            .collect()
    }
}

#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct TrainCell {
    pub pvr: String,
    /// The task, or a multi-task policy's task set (`a+b`).
    pub task: String,
    pub augmentation: Augmentation,
    pub seed: u64,
    pub policy: PolicyKind,
    /// Its entry in `Study::policies`.
    pub entry: usize,
}

/// The augmentations `entry` trains on `pvr` with: a single-task entry takes
/// the PVR's own (`[[pvr]] augmentations`) where it has them.
fn augmentations_for<'a>(entry: &'a PolicyEntry, pvr: &'a PvrSettings) -> &'a [Augmentation] {
    match &pvr.augmentations {
        Some(own) if entry.pvr_augmentations => own,
        _ => &entry.augmentations,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(super) const SMALL: &str = r#"
        [study]
        name = "small"
        [archive]
        tasks = ["drawer-open", "button-press-wall"]
        train_episodes = 2
        test_episodes = 1
        [[pvr]]
        id = "pixels"
        [[pvr]]
        id = "r3m"
        weights = "weights/r3m.pt"
        [train]
        augmentations = ["none", "te"]
        seeds = 2
        steps = 100
    "#;

    #[test]
    fn the_committed_studies_hold_the_papers_designs() {
        use crate::encoders::registry::Role;
        let load = |name: &str| {
            Study::load(
                &Path::new(env!("CARGO_MANIFEST_DIR"))
                    .join("studies")
                    .join(name),
            )
            .unwrap()
        };
        let roles = |study: &Study| -> Vec<Role> {
            study.pvrs.iter().map(|pvr| Role::of(&pvr.id)).collect()
        };
        let mlp_cells = |study: &Study| -> Vec<TrainCell> {
            study
                .train_cells()
                .into_iter()
                .filter(|cell| cell.policy == PolicyKind::default())
                .collect()
        };
        // The main experiment: Table I's 14 PVRs × 10 tasks × 3 augmentations × 5 seeds.
        let paper = load("paper.toml");
        assert_eq!(roles(&paper), [Role::TableI; 14]);
        assert_eq!(mlp_cells(&paper).len(), 14 * 10 * 3 * 5);
        // Table III: the three video PVRs × 10 tasks × {none, TE} × 5 seeds, and the
        // image ViT-B/16 encoded for its inference time but not trained again.
        let video = load("video.toml");
        assert_eq!(
            roles(&video),
            [Role::Video, Role::Video, Role::Video, Role::TableI]
        );
        let cells = mlp_cells(&video);
        assert_eq!(cells.len(), 3 * 10 * 2 * 5);
        assert!(cells.iter().all(|c| Role::of(&c.pvr) == Role::Video
            && [Augmentation::None, Augmentation::Te].contains(&c.augmentation)));
        assert_eq!(video.archive_dir(), paper.archive_dir());
        assert_eq!(video.cache_root(), paper.cache_root());
        // Fetch: Table I's PVRs (the paper names none).
        assert_eq!(roles(&load("fetch.toml")), [Role::TableI; 14]);
        // Split for a cluster: 20 encode shards of the 500 episodes; the video
        // PVRs' slow rollouts in items of 10 episodes.
        assert_eq!((paper.encode_shards(), video.encode_shards()), (20, 20));
        assert_eq!(paper.evaluate.episodes_per_item, None);
        assert_eq!(video.evaluate.episodes_per_item, Some(10));
        // The full-size cell: the paper's sizes for one task.
        let cell = load("cell.toml");
        assert_eq!(mlp_cells(&cell).len(), 2 * 2, "2 PVRs x none, TE x 1 seed");
        assert_eq!((cell.archive.image_size, cell.evaluate.episodes), (224, 50));
    }

    #[test]
    fn a_pvr_can_have_augmentations_of_its_own() {
        let text = SMALL.replace(
            "[[pvr]]\n        id = \"r3m\"",
            "augmentations = [\"te\"]\n        [[pvr]]\n        id = \"r3m\"\n        augmentations = []",
        );
        let study = Study::parse(&text, Path::new("s.toml")).unwrap();
        let cells = study.train_cells();
        // pixels: TE only, 2 tasks × 2 seeds; r3m: none.
        assert_eq!(cells.len(), 2 * 2);
        assert!(cells
            .iter()
            .all(|c| c.pvr == "pixels" && c.augmentation == Augmentation::Te));
        assert_eq!(study.all_augmentations(), [Augmentation::Te]);
        let nothing = text.replace("augmentations = [\"te\"]", "augmentations = []");
        let error = Study::parse(&nothing, Path::new("s.toml"))
            .unwrap_err()
            .to_string();
        assert!(error.contains("nothing to train"), "{error}");
    }

    #[test]
    fn counts_that_become_lists_are_bounded() {
        let parse = |text: &str| Study::parse(text, Path::new("s.toml"));
        assert!(parse(&SMALL.replace("seeds = 2", "seeds = 1000")).is_ok());
        let error = parse(&SMALL.replace("seeds = 2", "seeds = 4294967296"))
            .unwrap_err()
            .to_string();
        assert_eq!(error, "s.toml: [train] seeds = 4294967296: at most 1000");
        let error = parse(&SMALL.replace("test_episodes = 1", "test_episodes = 1000001"))
            .unwrap_err()
            .to_string();
        assert_eq!(
            error,
            "s.toml: [archive] test_episodes = 1000001: at most 1000000"
        );
    }

    #[test]
    fn a_pvr_the_zoo_lacks_is_an_error_naming_the_study_file() {
        let study = Study::parse(SMALL, Path::new("studies/small.toml")).unwrap();
        let error = study.cache_key(&study.pvrs[1]).unwrap_err().to_string();
        assert!(
            error.starts_with("studies/small.toml: [[pvr]] r3m: unknown PVR id \"r3m\""),
            "{error}"
        );
    }

    #[test]
    fn parses_with_defaults_and_resolves_paths() {
        let study = Study::parse(SMALL, Path::new("studies/small.toml")).unwrap();
        assert_eq!(study.out, Path::new("studies/out/small"));
        let elsewhere = SMALL.replace(
            "name = \"small\"",
            "name = \"small\"\nout = \"../../results/./s\"",
        );
        let study_elsewhere = Study::parse(&elsewhere, Path::new("a/studies/small.toml")).unwrap();
        assert_eq!(study_elsewhere.out, Path::new("results/s"));
        assert_eq!(study.archive.image_size, 224);
        assert_eq!(study.archive.camera, "corner");
        assert_eq!(
            study.pvrs[1].weights.as_deref(),
            Some(Path::new("studies/weights/r3m.pt"))
        );
        assert_eq!(study.train.as_ref().map(|t| t.batch), Some(128));
        assert_eq!(study.evaluate.episodes, 50);
        let cells = study.train_cells();
        assert_eq!(cells.len(), 2 * 2 * 2 * 2);
        assert_eq!(
            study.run_dir(&cells[1]),
            Path::new("studies/out/small/runs/pixels/drawer-open/none/seed1")
        );
    }

    #[test]
    fn a_fetch_study_takes_the_suites_camera_and_budget_unless_it_names_its_own() {
        let fetch = SMALL.replace(
            "tasks = [\"drawer-open\", \"button-press-wall\"]",
            "suite = \"fetch\"\ntasks = [\"push\", \"reach\"]",
        );
        let study = Study::parse(&fetch, Path::new("studies/fetch.toml")).unwrap();
        assert_eq!(study.archive.suite, Suite::Fetch);
        assert_eq!(
            (study.archive.camera.as_str(), study.archive.max_steps),
            ("overview", 50)
        );
        let items = study.work_items(&Located::default(), None);
        let Work::Record(request) = &items[0].work else {
            panic!("the first item records")
        };
        assert_eq!((request.suite, request.max_steps), (Suite::Fetch, 50));
        let own = fetch.replace("suite = \"fetch\"", "suite = \"fetch\"\nmax_steps = 40");
        let study = Study::parse(&own, Path::new("studies/fetch.toml")).unwrap();
        assert_eq!(study.archive.max_steps, 40);
        // And MetaWorld's when no suite is named.
        let study = Study::parse(SMALL, Path::new("studies/small.toml")).unwrap();
        assert_eq!(
            (study.archive.suite, study.archive.max_steps),
            (Suite::Metaworld, 175)
        );
        let studies = Path::new(env!("CARGO_MANIFEST_DIR")).join("studies/fetch.toml");
        assert_eq!(Study::load(&studies).unwrap().archive.suite, Suite::Fetch);
    }

    #[test]
    fn policy_entries_list_any_type_with_its_own_settings_and_ct_is_one_of_them() {
        let pixels_only = SMALL
            .replace("[[pvr]]\n        id = \"r3m\"", "")
            .replace("weights = \"weights/r3m.pt\"", "");
        let base = pixels_only.replace(
            "[train]\n        augmentations = [\"none\", \"te\"]\n        seeds = 2\n        steps = 100\n",
            "",
        );
        assert!(!base.contains("[train]"));
        let entries = "[[policy]]\nkind = \"mlp\"\ntasks = [\"drawer-open\"]\naugmentations = [\"te\"]\n\
                       seeds = 1\nhidden = [64]\ninput_norm = \"features\"\n\n\
                       [[policy]]\nkind = \"ct\"\nmulti_task = true\nseeds = 2\nsteps = 50\nwidth = 32\n";
        let study = Study::parse(&format!("{base}\n{entries}"), Path::new("s.toml")).unwrap();
        assert!(study.notes.is_empty());
        let cells = study.train_cells();
        // No [train]: the entries alone. The MLP: 1 task × te × 1 seed; the CT: (none, flare, te) × 2.
        assert_eq!(cells.len(), 1 + 3 * 2);
        let mlp = study.train_request(&cells[0]);
        assert_eq!(
            (mlp.tasks.as_slice(), mlp.hyperparameters.steps),
            (&["drawer-open".to_string()][..], 80_000)
        );
        let own: crate::policy::types::mlp::MlpSettings =
            mlp.hyperparameters.settings.read("mlp").unwrap();
        assert_eq!(own.hidden, [64]);
        assert_eq!(own.input_norm, crate::policy::train::InputNorm::Features);
        let ct = study.train_request(&cells[1]);
        assert_eq!(ct.tasks, ["button-press-wall", "drawer-open"]);

        // [ct] is the same entry, and says how to write it now.
        let legacy = format!("{base}\n[ct]\naugmentations = [\"none\", \"flare\", \"te\"]\nseeds = 2\nsteps = 50\nwidth = 32\n");
        let legacy = Study::parse(&legacy, Path::new("s.toml")).unwrap();
        assert_eq!(legacy.notes.len(), 1, "{:?}", legacy.notes);
        // (Without [[policy]] entries, the MLP of [train]'s defaults comes first.)
        let legacy_cells: Vec<TrainCell> = legacy
            .train_cells()
            .into_iter()
            .filter(|cell| cell.policy.acts_in_chunks())
            .collect();
        assert_eq!(legacy_cells.len(), 3 * 2);
        assert_eq!(
            legacy.train_request(&legacy_cells[0]).hyperparameters,
            ct.hyperparameters
        );
        assert_eq!(legacy.run_dir(&legacy_cells[0]), study.run_dir(&cells[1]));

        // A type's unknown key, an unknown type and a study mistake, each named.
        for (from, to, says) in [
            (
                "width = 32",
                "widht = 32",
                "[[policy]] 2 (ct): unknown field `widht`",
            ),
            ("kind = \"ct\"", "kind = \"cnn\"", "no policy type \"cnn\""),
            (
                "tasks = [\"drawer-open\"]",
                "tasks = [\"drawer-opn\"]",
                "[[policy]] 1 (mlp) task \"drawer-opn\"",
            ),
        ] {
            let text = format!("{base}\n{}", entries.replace(from, to));
            let error = Study::parse(&text, Path::new("s.toml"))
                .unwrap_err()
                .to_string();
            assert!(error.contains(says), "{error}");
        }
    }

    #[test]
    fn a_ct_section_adds_one_multi_task_transformer_per_pvr_augmentation_and_seed() {
        // Without r3m, whose weights file (and so cache key) does not exist here.
        let pixels_only = SMALL
            .replace("[[pvr]]\n        id = \"r3m\"", "")
            .replace("weights = \"weights/r3m.pt\"", "");
        let text = format!(
            "{pixels_only}\n[ct]\npvrs = [\"pixels\"]\nseeds = 2\nsteps = 50\nwidth = 32\n\
             chunk_execution = \"open-loop\"\n"
        );
        let study = Study::parse(&text, Path::new("studies/small.toml")).unwrap();
        let cells: Vec<TrainCell> = study
            .train_cells()
            .into_iter()
            .filter(|c| c.policy.acts_in_chunks())
            .collect();
        // pixels × (none, te) × 2 seeds, each on both tasks at once.
        assert_eq!(cells.len(), 4);
        assert!(cells
            .iter()
            .all(|c| c.task == "button-press-wall+drawer-open"));
        assert_eq!(
            study.run_dir(&cells[3]),
            Path::new("studies/out/small/runs/pixels/button-press-wall+drawer-open/ct-te/seed1")
        );
        let request = study.train_request(&cells[0]);
        assert_eq!(request.tasks, ["button-press-wall", "drawer-open"]);
        assert_eq!(request.hyperparameters.steps, 50);
        let own: crate::policy::types::ct::CtSettings =
            request.hyperparameters.settings.read("ct").unwrap();
        assert_eq!(own.transformer.width, 32);
        assert_eq!(study.chunk_execution(), ChunkExecution::OpenLoop);
        let ids: Vec<String> = study
            .work_items(&study.locate(false).unwrap(), None)
            .into_iter()
            .map(|item| item.id)
            .filter(|id| id.contains("ct-"))
            .collect();
        assert!(
            ids.contains(&"train/pixels/button-press-wall+drawer-open/ct-none/seed0".to_string())
        );
        assert!(
            ids.contains(&"evaluate/pixels/button-press-wall+drawer-open/ct-te/seed1".to_string())
        );

        let unknown = text.replace("pvrs = [\"pixels\"]", "pvrs = [\"vip\"]");
        let error = Study::parse(&unknown, Path::new("s.toml"))
            .unwrap_err()
            .to_string();
        assert!(error.contains("[ct] PVR \"vip\""), "{error}");
        let task = format!("{text}tasks = [\"shelf-place\"]\n");
        let error = Study::parse(&task, Path::new("s.toml"))
            .unwrap_err()
            .to_string();
        assert!(error.contains("shelf-place"), "{error}");
        let none = SMALL.replace("augmentations = [\"none\", \"te\"]", "augmentations = []");
        assert!(
            Study::parse(&none, Path::new("s.toml")).is_err(),
            "nothing to train"
        );
    }

    #[test]
    fn a_study_locates_its_caches_by_key_and_archive_identity() {
        let dir = tempfile::tempdir().unwrap();
        let study_text = |extra: &str| {
            format!(
                "[study]\nname = \"s\"\n[archive]\ntasks = [\"drawer-open\"]\npath = \"shared/archive\"\n{extra}\n\
                 [cache]\nroot = \"shared/caches\"\n[[pvr]]\nid = \"pixels\"\n[[pvr]]\nid = \"random-resnet18\"\n"
            )
        };
        let file = dir.path().join("s.toml");
        let study = Study::parse(&study_text(""), &file).unwrap();
        assert_eq!(study.archive_dir(), dir.path().join("shared/archive"));
        assert_eq!(study.cache_root(), dir.path().join("shared/caches"));

        // Before any recording: no identity, and no cache can exist.
        let before = study.locate(false).unwrap();
        assert_eq!(before.archive_id, None);
        assert!(before.cache_dir("pixels").ends_with("pixels-unrecorded"));

        let located = study.locate(true).unwrap();
        let id = located.archive_id.clone().unwrap();
        let pixels = located.cache_dir("pixels");
        let name = pixels.file_name().unwrap().to_str().unwrap();
        assert!(
            name.starts_with("pixels-") && name.len() == "pixels-".len() + 12,
            "{name}"
        );
        assert_eq!(pixels.parent().unwrap(), study.cache_root());
        assert_eq!(study.locate(false).unwrap(), located, "the same every time");

        // Another study over the same archive and settings finds the same
        // caches; other frames (another image size) give other caches.
        let twin = Study::parse(&study_text(""), &dir.path().join("twin.toml")).unwrap();
        assert_eq!(twin.locate(true).unwrap().cache_dir("pixels"), pixels);
        let smaller = Study::parse(&study_text("image_size = 64"), &file).unwrap();
        let smaller = smaller.locate(true).unwrap();
        assert_eq!(smaller.archive_id.as_deref(), Some(id.as_str()));
        assert_ne!(smaller.cache_dir("pixels"), pixels);

        // record = false needs the archive to be there.
        let elsewhere = study_text("record = false").replace("shared/archive", "missing");
        let error = Study::parse(&elsewhere, &file)
            .unwrap()
            .locate(true)
            .unwrap_err()
            .to_string();
        assert!(
            error.contains("does not exist, and record = false"),
            "{error}"
        );
    }

    #[test]
    fn refuses_mistakes_with_the_file_named() {
        let typo = SMALL.replace("train_episodes", "train_epsiodes");
        let error = Study::parse(&typo, Path::new("s.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            error.starts_with("s.toml: ") && error.contains("train_epsiodes"),
            "{error}"
        );
        let twice = SMALL.replace("\"r3m\"", "\"pixels\"");
        let error = Study::parse(&twice, Path::new("s.toml"))
            .unwrap_err()
            .to_string();
        assert!(error.contains("listed twice"), "{error}");
        let render = SMALL.replace(
            "test_episodes = 1",
            "test_episodes = 1\nrender = \"pretty\"",
        );
        assert!(Study::parse(&render, Path::new("s.toml")).is_err());
        let augmentation = SMALL.replace("\"te\"]", "\"tee\"]");
        assert!(Study::parse(&augmentation, Path::new("s.toml")).is_err());
    }
}
