//! The PVR zoo: frozen image encoders (candle), their preprocessing and checkpoint layouts.
//!
//! `load(id, weights, device)` gives a ready [`Encoder`] for any id of
//! [`ids()`]: the registry (registry.rs) says which architecture, which
//! preprocessing and which checkpoint layout; checkpoint.rs reads the file and
//! normalises its keys; resnet.rs / vit.rs / clip.rs / pixels.rs run the batch.

pub mod checkpoint;
pub mod clip;
pub mod closed_form;
mod fast_resnet;
mod fast_vit;
mod ops;
pub mod pixels;
pub mod preprocess;
pub mod registry;
pub mod resnet;
mod vecmath;
pub mod vit;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};

pub use crate::image::RgbImage;
use crate::{Error, Result};
use registry::{Arch, Entry, Weights};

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

/// The environment variable naming the directory of `<id>.{safetensors,pth,pt}` weights.
pub const WEIGHTS_ENV: &str = "PVRKIT_WEIGHTS";
const WEIGHT_EXTENSIONS: [&str; 3] = ["safetensors", "pth", "pt"];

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

/// Loads PVR `id` onto `device`, with weights from `weights` or else
/// `$PVRKIT_WEIGHTS/<id>.{safetensors,pth,pt}`.
pub fn load(id: &str, weights: Option<&Path>, device: &Device) -> Result<LoadedPvr> {
    let entry = entry(id)?;
    let (tensors, path) = match &entry.weights {
        Weights::None | Weights::Seeded { .. } => {
            if let Some(w) = weights {
                return Err(Error::InvalidArgument(format!(
                    "PVR {id} is built in and takes no weights (got {})",
                    w.display()
                )));
            }
            let tensors = match (&entry.weights, &entry.arch) {
                (Weights::Seeded { seed }, Arch::Resnet(c)) => {
                    resnet::seeded_init(c, *seed).map_err(|e| model_error(id, "seeded init", e))?
                }
                _ => BTreeMap::new(),
            };
            (tensors, None)
        }
        Weights::File { published } => {
            let path = match weights {
                Some(p) => p.to_path_buf(),
                None => find_weights(id, None).ok_or_else(|| {
                    let looked = weight_candidates(id, None);
                    Error::WeightsNotFound {
                        id: id.to_string(),
                        looked: if looked.is_empty() {
                            format!("no --weights FILE given and ${WEIGHTS_ENV} is not set")
                        } else {
                            looked.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
                        },
                        hint: format!("the authors publish the weights at {published}; pass --weights FILE or put the file at ${WEIGHTS_ENV}/{id}.pth"),
                    }
                })?,
            };
            (read_weights(&entry, &path)?, Some(path))
        }
    };
    let encoder = build(&entry, &tensors, device)?;
    let weights_sha256 = path
        .as_deref()
        .map(crate::digest::file_sha256)
        .transpose()?;
    Ok(LoadedPvr {
        id: id.to_string(),
        encoder,
        weights_sha256,
        weights_path: path,
        preprocessing: describe(&entry),
    })
}

/// Reads `path` in `entry`'s published layout and checks it against the architecture.
pub fn read_weights(entry: &Entry, path: &Path) -> Result<BTreeMap<String, Tensor>> {
    let layout = entry.layout.ok_or_else(|| {
        Error::InvalidArgument(format!("PVR {} is built in and takes no weights", entry.id))
    })?;
    let checkpoint = checkpoint::Checkpoint::open(path)?;
    let expected = entry.arch.expected();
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
    device: &Device,
) -> Result<Box<dyn Encoder>> {
    let id = entry.id;
    let net = match &entry.arch {
        Arch::Pixels => return Ok(Box::new(pixels::Pixels)),
        Arch::Resnet(c) => Net::Resnet(
            resnet::ResNet::new(c, tensors, device)
                .map_err(|e| model_error(id, "building ResNet", e))?,
        ),
        Arch::Vit(c) => Net::Vit(
            c.build(tensors, device)
                .map_err(|e| model_error(id, "building ViT", e))?,
        ),
        Arch::Clip(c) => Net::Vit(
            c.build(tensors, device)
                .map_err(|e| model_error(id, "building CLIP", e))?,
        ),
    };
    let preprocess = entry
        .preprocess
        .clone()
        .ok_or_else(|| Error::InvalidArgument(format!("PVR {id} has no preprocessing")))?;
    Ok(Box::new(Network {
        id: id.to_string(),
        preprocess,
        net,
        device: device.clone(),
        dim: entry.arch.feature_dim(),
    }))
}

/// What identifies an entry's outputs besides its weights.
pub fn describe(entry: &Entry) -> serde_json::Value {
    let output = match &entry.arch {
        Arch::Pixels => "32x32 area-averaged RGB, (y, x, c), /255",
        Arch::Resnet(c) if c.fc.is_some() => "fc(global average pool)",
        Arch::Resnet(_) => "global average pool",
        Arch::Vit(_) => "class token after the final norm",
        Arch::Clip(_) => "ln_post(class token) @ proj",
    };
    serde_json::json!({
        "pvr": entry.id,
        "arch": entry.arch,
        "preprocess": entry.preprocess,
        "weights": entry.weights,
        "output": output,
        "feature_dim": entry.arch.feature_dim(),
    })
}

fn model_error(id: &str, context: &str, source: candle_core::Error) -> Error {
    Error::Model {
        id: id.to_string(),
        context: context.to_string(),
        source,
    }
}

enum Net {
    Resnet(resnet::ResNet),
    Vit(vit::VisionTransformer),
}

/// A neural PVR: preprocessing, then one batched forward pass.
struct Network {
    id: String,
    preprocess: preprocess::Preprocess,
    net: Net,
    device: Device,
    dim: usize,
}

impl Network {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        match &self.net {
            Net::Resnet(m) => m.forward(x),
            Net::Vit(m) => m.forward(x),
        }
    }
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
                &self.device,
            )?;
            let y = self.forward(&x)?;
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

        let pixels = load("pixels", None, &Device::Cpu).unwrap();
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
