//! The PVR zoo: frozen image encoders (candle), their preprocessing and checkpoint layouts.
//!
//! `load(id, weights, device)` gives a ready [`Encoder`] for any id of
//! [`ids()`]: the registry (registry.rs) says which architecture, which
//! preprocessing and which checkpoint layout; checkpoint.rs reads the file and
//! normalises its keys; the entry's model [`Family`] (resnet.rs / vit.rs /
//! clip.rs / pixels.rs, one file each) builds the encoder that runs the batch.

pub mod checkpoint;
pub mod clip;
pub mod closed_form;
mod fast_resnet;
mod fast_vit;
mod ops;
pub mod pixels;
pub mod placement;
pub mod preprocess;
pub mod registry;
pub mod resnet;
pub mod throughput;
pub mod timesformer;
pub mod video;
pub mod videomae;
pub mod vit;
pub mod vivit;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Tensor};

pub use crate::image::RgbImage;
use crate::{Error, Result};
pub use placement::{Placement, Precision};
use preprocess::Preprocess;
use registry::{Entry, Weights};

/// A frozen encoder: one feature per step, computed from a window of the
/// step's frame and the ones before it (one frame for image PVRs, a frame
/// buffer of N_f for video PVRs). Callers go through [`LoadedPvr::encode`],
/// which checks what comes back, and build windows with [`window_frames`].
pub trait Encoder: Send + Sync {
    fn feature_dim(&self) -> usize;
    /// Frames one feature is computed from, oldest first and the step's own
    /// frame last: 1 for image PVRs.
    fn window(&self) -> usize {
        1
    }
    /// Encodes a batch of windows (one forward pass): `frames` holds the
    /// windows one after the other, `window()` frames each. Returns row-major
    /// `windows × feature_dim` values.
    fn encode(&self, frames: &[RgbImage]) -> Result<Vec<f32>>;
}

/// A model family (ResNet, ViT, CLIP, the pixels baseline): what its
/// configuration expects of a checkpoint and how it becomes an [`Encoder`].
/// Each family implements it in its own file on its config type; the
/// registry's [`registry::Arch`] lists the families, its entries their configs.
pub trait Family {
    /// Length of one feature.
    fn feature_dim(&self) -> usize;

    /// Frames one feature is computed from: 1 for image networks, N_f for video ones.
    fn window(&self) -> usize {
        1
    }

    /// Canonical names and shapes of the tensors the model needs (none for
    /// models without weights).
    fn expected(&self) -> Vec<(String, Vec<usize>)>;

    /// The architecture in words, for `pvr list` (e.g. "ResNet-50 + fc 2048→1024").
    fn describe(&self) -> String;

    /// What the feature is, as `encoders::describe` records it for the cache
    /// key (e.g. "global average pool").
    fn output(&self) -> &'static str;

    /// Entry `id`'s encoder from canonical, checked `tensors`, behind the
    /// entry's `preprocess` (a network's encoder: `encoders::network`).
    fn encoder(
        &self,
        id: &str,
        tensors: &BTreeMap<String, Tensor>,
        preprocess: Option<&Preprocess>,
        at: &Placement,
    ) -> Result<Box<dyn Encoder>>;

    /// The tensors of a [`Weights::Seeded`] entry `id`, from the project's
    /// seeded RNG. Families without a seeded initialisation refuse.
    fn seeded(&self, id: &str, _seed: u64) -> Result<BTreeMap<String, Tensor>> {
        Err(Error::InvalidArgument(format!(
            "PVR {id}: {} has no seeded initialisation",
            self.describe()
        )))
    }
}

/// The frames of the windows ending at each step of `steps`, one window after
/// the other, for an encoder of `window` frames: oldest first, the step's own
/// frame last, and before the episode's first frame padded by repeating it (the
/// paper's frame buffer). With `window` 1 these are the steps' own frames.
pub fn window_frames(
    frames: &[&RgbImage],
    window: usize,
    steps: std::ops::Range<usize>,
) -> Vec<RgbImage> {
    let mut out = Vec::with_capacity(steps.len() * window);
    for step in steps {
        for back in (0..window).rev() {
            out.push(frames[step.saturating_sub(back)].clone());
        }
    }
    out
}

/// An encoder ready to run, with what identifies its outputs.
pub struct LoadedPvr {
    pub id: String,
    pub encoder: Box<dyn Encoder>,
    /// SHA-256 of the weights file (hex); `None` for built-in baselines.
    pub weights_sha256: Option<String>,
    pub weights_path: Option<PathBuf>,
    /// Everything besides the weights that affects the outputs: architecture,
    /// preprocessing, output definition, seed.
    pub preprocessing: serde_json::Value,
}

impl LoadedPvr {
    /// What identifies its outputs, as [`identify`] finds it without building.
    pub fn identity(&self) -> PvrIdentity {
        PvrIdentity {
            weights_path: self.weights_path.clone(),
            weights_sha256: self.weights_sha256.clone(),
            preprocessing: self.preprocessing.clone(),
        }
    }

    /// Frames one feature is computed from (1 for image PVRs).
    pub fn window(&self) -> usize {
        self.encoder.window()
    }

    /// One feature per window of `frames` (see [`Encoder::encode`]), checked:
    /// whole windows in, `windows × feature_dim` values out.
    pub fn encode(&self, frames: &[RgbImage]) -> Result<Vec<f32>> {
        let (window, dim) = (self.encoder.window(), self.encoder.feature_dim());
        if frames.len() % window != 0 {
            return Err(Error::InvalidArgument(format!(
                "encoder {} takes windows of {window} frames, got {} frames",
                self.id,
                frames.len()
            )));
        }
        let windows = frames.len() / window;
        let out = self.encoder.encode(frames)?;
        if out.len() != windows * dim {
            return Err(Error::InvalidArgument(format!(
                "encoder {} returned {} values for {windows} window(s) of dimension {dim}",
                self.id,
                out.len(),
            )));
        }
        Ok(out)
    }
}

/// The ids of every PVR, in registry order.
pub fn ids() -> Vec<&'static str> {
    registry::entries().iter().map(|e| e.id).collect()
}

/// The registry entry of `id`, or an error listing the valid ids.
pub fn entry(id: &str) -> Result<Entry> {
    registry::entry(id).ok_or_else(|| Error::UnknownPvr {
        id: id.to_string(),
        valid: ids().join(", "),
    })
}

/// The environment variable naming the directory of `<id>.{safetensors,pth,pt,bin}` weights.
pub const WEIGHTS_ENV: &str = "PVRKIT_WEIGHTS";
const WEIGHT_EXTENSIONS: [&str; 4] = ["safetensors", "pth", "pt", "bin"];

/// Candidate weight files for `id` in `dir` (or `$PVRKIT_WEIGHTS`), in search order.
pub fn weight_candidates(id: &str, dir: Option<&Path>) -> Vec<PathBuf> {
    let dir = dir
        .map(Path::to_path_buf)
        .or_else(|| std::env::var_os(WEIGHTS_ENV).map(PathBuf::from));
    match dir {
        Some(d) => WEIGHT_EXTENSIONS
            .iter()
            .map(|e| d.join(format!("{id}.{e}")))
            .collect(),
        None => vec![],
    }
}

/// The weights file `load` would use for `id` without `--weights`, if present.
pub fn find_weights(id: &str, dir: Option<&Path>) -> Option<PathBuf> {
    weight_candidates(id, dir).into_iter().find(|p| p.is_file())
}

/// What identifies a PVR's outputs besides the frames: what `load` records
/// in [`LoadedPvr`] and the cache key holds, without building the network.
#[derive(Clone, Debug, PartialEq)]
pub struct PvrIdentity {
    pub weights_path: Option<PathBuf>,
    pub weights_sha256: Option<String>,
    pub preprocessing: serde_json::Value,
}

/// The identity of PVR `id` with `weights` (as [`load`] finds them) at
/// `precision`: hashes the weights file, builds nothing.
pub fn identify(id: &str, weights: Option<&Path>, precision: Precision) -> Result<PvrIdentity> {
    let entry = entry(id)?;
    let weights_path = weights_file(&entry, weights)?;
    Ok(PvrIdentity {
        weights_sha256: weights_path
            .as_deref()
            .map(crate::digest::file_sha256)
            .transpose()?,
        weights_path,
        preprocessing: precision.mark(describe(&entry)),
    })
}

/// The weights file of `entry`: `weights`, else `$PVRKIT_WEIGHTS/<id>.{safetensors,pth,pt,bin}`;
/// `None` for built-in PVRs (which refuse one).
fn weights_file(entry: &Entry, weights: Option<&Path>) -> Result<Option<PathBuf>> {
    let id = entry.id;
    match &entry.weights {
        Weights::None | Weights::Seeded { .. } => match weights {
            Some(w) => Err(Error::InvalidArgument(format!(
                "PVR {id} is built in and takes no weights (got {})",
                w.display()
            ))),
            None => Ok(None),
        },
        Weights::File { published } => match weights {
            Some(p) => Ok(Some(p.to_path_buf())),
            None => find_weights(id, None)
                .map(Some)
                .ok_or_else(|| weights_not_found(id, &weight_candidates(id, None), published)),
        },
    }
}

/// That no weights file for `id` was found among `looked` (empty: no
/// directory to look in), and where `published` has them.
fn weights_not_found(id: &str, looked: &[PathBuf], published: &str) -> Error {
    let names: Vec<String> = looked.iter().map(|p| p.display().to_string()).collect();
    Error::WeightsNotFound {
        id: id.to_string(),
        looked: if names.is_empty() {
            format!("no --weights FILE was given and ${WEIGHTS_ENV} is not set")
        } else {
            format!("none of {} exists", names.join(", "))
        },
        hint: format!(
            "the authors publish the weights at {published}; pass --weights FILE or put \
             the file at ${WEIGHTS_ENV}/{id}.pth"
        ),
    }
}

/// Loads PVR `id` onto `at` (a device and precision), with weights from
/// `weights` or else `$PVRKIT_WEIGHTS/<id>.{safetensors,pth,pt,bin}`.
pub fn load(id: &str, weights: Option<&Path>, at: &Placement) -> Result<LoadedPvr> {
    let entry = entry(id)?;
    let path = weights_file(&entry, weights)?;
    let tensors = match (&path, &entry.weights) {
        (Some(path), _) => read_weights(&entry, path)?,
        (None, Weights::Seeded { seed }) => entry.arch.family().seeded(id, *seed)?,
        (None, _) => BTreeMap::new(),
    };
    let encoder = build(&entry, &tensors, at)?;
    let weights_sha256 = path
        .as_deref()
        .map(crate::digest::file_sha256)
        .transpose()?;
    Ok(LoadedPvr {
        id: id.to_string(),
        encoder,
        weights_sha256,
        weights_path: path,
        preprocessing: at.precision.mark(describe(&entry)),
    })
}

/// Reads `path` in `entry`'s published layout and checks it against the architecture.
pub fn read_weights(entry: &Entry, path: &Path) -> Result<BTreeMap<String, Tensor>> {
    let layout = entry.layout.ok_or_else(|| {
        Error::InvalidArgument(format!("PVR {} is built in and takes no weights", entry.id))
    })?;
    let checkpoint = checkpoint::Checkpoint::open(path)?;
    let expected = entry.arch.family().expected();
    let published = checkpoint.load(layout.nesting).and_then(|(nesting, raw)| {
        let (tensors, _) = layout.normalise(nesting, raw)?;
        checkpoint::check(entry.id, path, &expected, &tensors)?;
        Ok(tensors)
    });
    match published {
        Ok(tensors) => Ok(tensors),
        // A file already in canonical names at the root (from `pvr convert` or
        // `pvr synth-weights`) fits too; otherwise the published layout's error says most.
        Err(error) => match checkpoint.load(&[""]) {
            Ok((_, root)) if checkpoint::check(entry.id, path, &expected, &root).is_ok() => {
                Ok(root)
            }
            _ => Err(error),
        },
    }
}

/// Builds `entry`'s encoder from canonical, checked tensors.
pub fn build(
    entry: &Entry,
    tensors: &BTreeMap<String, Tensor>,
    at: &Placement,
) -> Result<Box<dyn Encoder>> {
    entry
        .arch
        .family()
        .encoder(entry.id, tensors, entry.preprocess.as_ref(), at)
}

/// What identifies an entry's outputs besides its weights.
pub fn describe(entry: &Entry) -> serde_json::Value {
    let family = entry.arch.family();
    let mut described = serde_json::json!({
        "pvr": entry.id,
        "arch": entry.arch,
        "preprocess": entry.preprocess,
        "weights": entry.weights,
        "output": family.output(),
        "feature_dim": family.feature_dim(),
    });
    // Only video PVRs name their frame buffer, so image PVRs' keys stay as they were.
    if family.window() > 1 {
        described["frame_buffer"] = serde_json::json!(video::FrameBuffer::paper(family.window()));
    }
    described
}

/// A candle error of PVR `id` while `context` ("building ResNet", "forward pass").
pub(crate) fn model_error(id: &str, context: &str, source: candle_core::Error) -> Error {
    Error::Model {
        id: id.to_string(),
        context: context.to_string(),
        source,
    }
}

/// A neural encoder: entry `id`'s `preprocess`, then `forward`, one batched
/// pass of the family's network from normalised `[N, 3, H, W]` images to
/// `[N, dim]` features. Refuses an entry without preprocessing.
pub(crate) fn network(
    id: &str,
    preprocess: Option<&Preprocess>,
    dim: usize,
    at: &Placement,
    forward: impl Fn(&Tensor) -> candle_core::Result<Tensor> + Send + Sync + 'static,
) -> Result<Box<dyn Encoder>> {
    let preprocess = preprocess
        .cloned()
        .ok_or_else(|| Error::InvalidArgument(format!("PVR {id} has no preprocessing")))?;
    Ok(Box::new(Network {
        id: id.to_string(),
        preprocess,
        forward: Box::new(forward),
        at: at.clone(),
        dim,
    }))
}

type Forward = Box<dyn Fn(&Tensor) -> candle_core::Result<Tensor> + Send + Sync>;

/// A neural PVR: preprocessing, then one batched forward pass.
struct Network {
    id: String,
    preprocess: Preprocess,
    forward: Forward,
    at: Placement,
    dim: usize,
}

impl Encoder for Network {
    fn feature_dim(&self) -> usize {
        self.dim
    }

    fn encode(&self, frames: &[RgbImage]) -> Result<Vec<f32>> {
        if frames.is_empty() {
            return Ok(vec![]);
        }
        let (data, w, h) = self.preprocess.apply_batch(frames)?;
        let run = || -> candle_core::Result<Vec<f32>> {
            let x = Tensor::from_vec(
                data,
                (frames.len(), 3, h as usize, w as usize),
                &self.at.device,
            )?
            .to_dtype(self.at.dtype())?;
            let y = (self.forward)(&x)?;
            y.to_dtype(DType::F32)?.flatten_all()?.to_vec1()
        };
        run().map_err(|e| model_error(&self.id, "forward pass", e))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(value: u8) -> RgbImage {
        RgbImage {
            width: 1,
            height: 1,
            data: vec![value; 3],
        }
    }

    #[test]
    fn windows_end_at_their_step_and_repeat_the_first_frame_before_the_episode() {
        let frames: Vec<RgbImage> = (0..4).map(frame).collect();
        let refs: Vec<&RgbImage> = frames.iter().collect();
        let values = |window, steps| -> Vec<u8> {
            window_frames(&refs, window, steps)
                .iter()
                .map(|f| f.data[0])
                .collect()
        };
        assert_eq!(values(1, 0..4), [0, 1, 2, 3]);
        assert_eq!(values(3, 0..4), [0, 0, 0, 0, 0, 1, 0, 1, 2, 1, 2, 3]);
        assert_eq!(values(2, 2..3), [1, 2]);
    }

    #[test]
    fn arch_serialises_as_the_family_kind_then_its_config() {
        // Part of every cache key: a change here invalidates existing caches.
        let json = |id: &str| serde_json::to_string(&entry(id).unwrap().arch).unwrap();
        assert_eq!(json("pixels"), r#"{"kind":"pixels"}"#);
        assert_eq!(json("pixels16"), r#"{"kind":"pixels","side":16}"#);
        assert_eq!(
            json("random-resnet18"),
            r#"{"kind":"resnet","bottleneck":false,"blocks":[2,2,2,2],"stem":64,"planes":[64,128,256,512],"fc":null}"#
        );
        assert_eq!(
            json("clip-vitb16"),
            r#"{"kind":"clip","image":224,"patch":16,"dim":768,"depth":12,"heads":12,"mlp":3072,"proj_dim":512,"quick_gelu":false}"#
        );
        assert!(json("clip-vitb16-openai").ends_with(r#""quick_gelu":true}"#));
        assert!(json("dinov2-vitb14").starts_with(r#"{"kind":"vit","image":224,"patch":14,"#));
    }

    #[test]
    fn only_video_pvrs_name_a_frame_buffer_and_its_length_is_in_the_key() {
        assert!(describe(&entry("dino-vitb16").unwrap())
            .get("frame_buffer")
            .is_none());
        let frames = |id: &str| describe(&entry(id).unwrap())["frame_buffer"]["frames"].clone();
        assert_eq!(frames("timesformer-k400"), 8);
        assert_eq!(frames("videomae-k400"), 16);
        assert_eq!(frames("vivit-k400"), 32);
        let mut shorter = entry("timesformer-k400").unwrap();
        let registry::Arch::Timesformer(config) = &mut shorter.arch else {
            panic!("timesformer-k400 is a TimeSformer")
        };
        config.frames = 4;
        let (long, short) = (
            describe(&entry("timesformer-k400").unwrap()),
            describe(&shorter),
        );
        assert_eq!(short["frame_buffer"]["frames"], 4);
        assert_ne!(long, short);
    }

    #[test]
    fn a_family_without_seeded_weights_refuses_naming_the_entry() {
        let msg = pixels::PixelsConfig::new(32)
            .seeded("pixels", 0)
            .unwrap_err()
            .to_string();
        assert!(msg.contains("pixels") && msg.contains("no seeded"), "{msg}");
        let resnet = registry::entry("random-resnet18").unwrap();
        let tensors = resnet.arch.family().seeded(resnet.id, 0).unwrap();
        assert_eq!(tensors.len(), resnet.arch.family().expected().len());
    }

    #[test]
    fn an_encoder_at_f16_runs_its_model_at_f16_and_returns_f32_features_near_the_f32_ones() {
        // What `encode --dtype f16` runs: frames in, the network in candle ops at f16.
        let f32 = load("random-resnet18", None, &Placement::cpu()).unwrap();
        let at = Placement::new(candle_core::Device::Cpu, Precision::F16).unwrap();
        let f16 = load("random-resnet18", None, &at).unwrap();
        assert_eq!(f16.preprocessing["precision"], "f16");
        let frames = vec![RgbImage {
            width: 32,
            height: 32,
            data: (0..32 * 32 * 3).map(|i| (i * 7 % 256) as u8).collect(),
        }];
        let (full, half) = (f32.encode(&frames).unwrap(), f16.encode(&frames).unwrap());
        let scale = full.iter().fold(0f32, |m, v| m.max(v.abs()));
        let error = full
            .iter()
            .zip(&half)
            .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(error > 0.0, "the same features: f16 did not run");
        assert!(error < 1e-2 * scale, "f16 error {error} of scale {scale}");
    }

    #[test]
    fn missing_weights_read_as_a_sentence_either_way() {
        let nowhere = weights_not_found("r3m-resnet50", &[], "https://example.org").to_string();
        assert!(
            nowhere.starts_with(
                "no weights for PVR r3m-resnet50: no --weights FILE was given and \
                 $PVRKIT_WEIGHTS is not set; the authors publish"
            ),
            "{nowhere}"
        );
        let looked = [
            PathBuf::from("w/r3m-resnet50.pth"),
            PathBuf::from("w/r3m-resnet50.pt"),
        ];
        let absent = weights_not_found("r3m-resnet50", &looked, "x").to_string();
        assert!(
            absent.contains(": none of w/r3m-resnet50.pth, w/r3m-resnet50.pt exists; "),
            "{absent}"
        );
    }

    /// An encoder of 2-frame windows that returns one value too few.
    struct Broken;
    impl Encoder for Broken {
        fn feature_dim(&self) -> usize {
            4
        }
        fn window(&self) -> usize {
            2
        }
        fn encode(&self, frames: &[RgbImage]) -> Result<Vec<f32>> {
            Ok(vec![0.0; frames.len() / 2 * 4 - 1])
        }
    }

    #[test]
    fn a_loaded_pvr_checks_whole_windows_in_and_one_feature_per_window_out() {
        let pvr = LoadedPvr {
            id: "broken".into(),
            encoder: Box::new(Broken),
            weights_sha256: None,
            weights_path: None,
            preprocessing: serde_json::Value::Null,
        };
        let frames: Vec<RgbImage> = (0..4).map(frame).collect();
        let short = pvr.encode(&frames).unwrap_err().to_string();
        assert!(
            short.contains("returned 7 values for 2 window(s) of dimension 4"),
            "{short}"
        );
        let partial = pvr.encode(&frames[..3]).unwrap_err().to_string();
        assert!(partial.contains("windows of 2 frames, got 3"), "{partial}");

        let pixels = load("pixels", None, &Placement::cpu()).unwrap();
        let frames: Vec<RgbImage> = (0..2u8)
            .map(|v| RgbImage {
                width: 64,
                height: 64,
                data: vec![v; 64 * 64 * 3],
            })
            .collect();
        assert_eq!(pixels.encode(&frames).unwrap().len(), 2 * 32 * 32 * 3);
    }
}
