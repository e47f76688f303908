//! A trained policy acting from camera frames: the run's PVR encoder (with
//! its preprocessing), the augmentation with its history, and the MLP — the
//! whole observation-to-action path in Rust, as the Python bindings and the
//! evaluation loop call it.

use std::path::Path;

use candle_core::Device;

use super::train::{FeaturePolicy, Run};
use crate::cache::{CacheKey, ACTION_DIM, PROPRIO_DIM};
use crate::encoders::{self, LoadedPvr};
use crate::image::RgbImage;
use crate::{Error, Result};

/// Refuses an encoder other than the one whose features the run in
/// `run_dir` was trained on (same weights hash and preprocessing).
pub fn check_encoder(run_dir: &Path, key: &CacheKey, pvr: &LoadedPvr) -> Result<()> {
    if pvr.weights_sha256 != key.weights_sha256 || pvr.preprocessing != key.preprocessing {
        return Err(Error::RunCacheMismatch {
            run: run_dir.to_path_buf(),
            cache: pvr
                .weights_path
                .clone()
                .unwrap_or_else(|| std::path::PathBuf::from(&pvr.id)),
            run_key: format!("{} weights {:?}", key.pvr, key.weights_sha256),
            cache_key: format!(
                "{} weights {:?} (the encoder loaded now)",
                pvr.id, pvr.weights_sha256
            ),
        });
    }
    Ok(())
}

pub struct ImagePolicy {
    pub pvr: LoadedPvr,
    pub policy: FeaturePolicy,
}

impl ImagePolicy {
    /// Loads the run in `run_dir` and its PVR. `weights`: the PVR's weights
    /// file for PVRs that have one [default: as `pvrkit encode` finds it].
    /// The encoder must be the one whose features the run was trained on
    /// (same weights hash and preprocessing), or it is refused.
    pub fn load(run_dir: &Path, weights: Option<&Path>) -> Result<Self> {
        let run = Run::load(run_dir)?;
        let pvr = encoders::load(&run.info.pvr, weights, &Device::Cpu)?;
        check_encoder(run_dir, &run.info.cache.key, &pvr)?;
        if pvr.window() != 1 {
            // Acting needs the frame buffer `encode` builds with `window_frames`.
            return Err(Error::InvalidArgument(format!(
                "{}: {} encodes windows of {} frames; acting with a frame buffer is not built yet",
                run_dir.display(),
                pvr.id,
                pvr.window()
            )));
        }
        Ok(ImagePolicy {
            pvr,
            policy: FeaturePolicy::new(run),
        })
    }

    /// Call before every episode, with the episode's task (which a policy
    /// trained with a one-hot of its task needs).
    pub fn reset(&mut self, task: Option<&str>) -> Result<()> {
        self.policy.reset(task)
    }

    /// The PVR features of one frame.
    pub fn encode(&self, image: &RgbImage) -> Result<Vec<f32>> {
        let features = self.pvr.encode(std::slice::from_ref(image))?;
        if let Some(index) = features.iter().position(|v| !v.is_finite()) {
            return Err(Error::NonFiniteFeature {
                episode: format!("policy {}", self.policy.run.dir.display()),
                step: 0,
                index,
            });
        }
        Ok(features)
    }

    /// The action at step `step` of the episode, from its camera frame (as
    /// the archive stores frames: upright, RGB) and proprio.
    pub fn act(
        &mut self,
        image: &RgbImage,
        proprio: &[f32; PROPRIO_DIM],
        step: u32,
    ) -> Result<[f32; ACTION_DIM]> {
        let expected = self.policy.run.info.cache.key.image_size;
        if (image.width, image.height) != expected {
            return Err(Error::InvalidArgument(format!(
                "{}: trained on {}x{} frames, got {}x{}",
                self.policy.run.dir.display(),
                expected.0,
                expected.1,
                image.width,
                image.height
            )));
        }
        let features = self.encode(image)?;
        self.policy.act(step, &features, proprio)
    }
}
