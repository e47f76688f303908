//! A trained policy acting from camera frames: the run's PVR encoder (with
//! its preprocessing), the augmentation with its history, and the MLP — the
//! whole observation-to-action path in Rust, as the Python bindings and the
//! evaluation loop call it.

use std::path::Path;

use super::train::{FeaturePolicy, Run};
use crate::cache::{CacheKey, ACTION_DIM, PROPRIO_DIM};
use crate::device::DeviceRequest;
use crate::encoders::{self, LoadedPvr, Placement, Precision, PvrIdentity};
use crate::image::RgbImage;
use crate::{Error, Result};

/// Refuses an encoder other than the one whose features the run in
/// `run_dir` was trained on (same weights hash and preprocessing): PVR `id`
/// as `identity` says.
pub fn check_encoder(
    run_dir: &Path,
    key: &CacheKey,
    id: &str,
    identity: &PvrIdentity,
) -> Result<()> {
    if identity.weights_sha256 != key.weights_sha256 || identity.preprocessing != key.preprocessing
    {
        return Err(Error::RunCacheMismatch {
            run: run_dir.to_path_buf(),
            cache: identity
                .weights_path
                .clone()
                .unwrap_or_else(|| std::path::PathBuf::from(id)),
            run_key: format!("{} weights {}", key.pvr, sha_or_none(&key.weights_sha256)),
            cache_key: format!(
                "{id} weights {} (the encoder loaded now)",
                sha_or_none(&identity.weights_sha256)
            ),
        });
    }
    Ok(())
}

/// A weights hash as a person reads it: the hash, or "none" for a built-in PVR.
fn sha_or_none(sha256: &Option<String>) -> &str {
    sha256.as_deref().unwrap_or("none")
}

pub struct ImagePolicy {
    pub pvr: LoadedPvr,
    pub policy: FeaturePolicy,
    /// The episode's frame buffer, oldest first (one frame for image PVRs).
    frames: Vec<RgbImage>,
    /// Seconds `act` spent in the encoder since loading (preprocessing
    /// included): the rollouts' "encode" time, the rest of a step's act time
    /// being the policy's.
    pub encode_seconds: f64,
}

impl ImagePolicy {
    /// Loads the run in `run_dir` and its PVR, the encoder on `device` at the
    /// precision of the run's cache. `weights`: the PVR's weights file for
    /// PVRs that have one [default: as `pvrkit encode` finds it]. The encoder
    /// must be the one whose features the run was trained on (same weights
    /// hash and preprocessing), or it is refused.
    pub fn load(run_dir: &Path, weights: Option<&Path>, device: DeviceRequest) -> Result<Self> {
        let run = Run::load(run_dir)?;
        let key = &run.info.cache.key;
        let placement = Placement::new(device.candle()?, Precision::of_key(&key.preprocessing))?;
        let pvr = encoders::load(&run.info.pvr, weights, &placement)?;
        check_encoder(run_dir, &run.info.cache.key, &pvr.id, &pvr.identity())?;
        Ok(ImagePolicy {
            pvr,
            policy: FeaturePolicy::new(run),
            frames: Vec::new(),
            encode_seconds: 0.0,
        })
    }

    /// Call before every episode, with the episode's task (which a policy
    /// trained with a one-hot of its task needs).
    pub fn reset(&mut self, task: Option<&str>) -> Result<()> {
        self.frames.clear();
        self.policy.reset(task)
    }

    fn buffer_with(&self, image: &RgbImage) -> Vec<RgbImage> {
        next_buffer(&self.frames, image, self.pvr.window())
    }

    /// The PVR features of the episode's next frame (of the frame buffer it
    /// ends, for a video PVR), without acting: the buffer moves on in `act`.
    pub fn encode(&self, image: &RgbImage) -> Result<Vec<f32>> {
        self.encode_buffer(&self.buffer_with(image))
    }

    fn encode_buffer(&self, buffer: &[RgbImage]) -> Result<Vec<f32>> {
        let features = self.pvr.encode(buffer)?;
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
        let clock = std::time::Instant::now();
        let buffer = self.buffer_with(image);
        let features = self.encode_buffer(&buffer)?;
        self.encode_seconds += clock.elapsed().as_secs_f64();
        self.frames = buffer;
        self.policy.act(step, &features, proprio)
    }
}

/// The frame buffer that `image`, an episode's next frame, ends, after
/// `previous` (empty at the episode's start): the newest `window` frames, the
/// episode's first repeated before its start — what `encode` builds with
/// `encoders::window_frames`; one frame for image PVRs.
fn next_buffer(previous: &[RgbImage], image: &RgbImage, window: usize) -> Vec<RgbImage> {
    if previous.is_empty() {
        return vec![image.clone(); window];
    }
    let mut buffer = previous[1..].to_vec();
    buffer.push(image.clone());
    buffer
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn acting_buffers_the_frames_encode_windows() {
        let frames: Vec<RgbImage> = (0..6u8)
            .map(|v| RgbImage {
                width: 1,
                height: 1,
                data: vec![v; 3],
            })
            .collect();
        let refs: Vec<&RgbImage> = frames.iter().collect();
        for window in [1, 3, 8] {
            let mut buffer = Vec::new();
            for (step, frame) in frames.iter().enumerate() {
                buffer = next_buffer(&buffer, frame, window);
                assert_eq!(
                    buffer,
                    encoders::window_frames(&refs, window, step..step + 1),
                    "window {window}, step {step}"
                );
            }
        }
    }
}
