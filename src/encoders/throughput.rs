//! How fast an encoder turns frames into features here (`pvrkit pvr bench`):
//! whole batches of frames through [`LoadedPvr::encode`] — preprocessing,
//! the upload to the device, the forward pass and the features back — as
//! `encode` runs them. The GPU check compares it with PyTorch doing the same.

use std::time::Instant;

use serde::Serialize;

use super::{LoadedPvr, Placement, RgbImage};
use crate::{Error, Result};

/// What to time.
#[derive(Clone, Debug)]
pub struct ThroughputRequest {
    /// Features per forward pass (windows of N_f frames for a video PVR).
    pub batch: usize,
    /// Timed passes (after `warmup` untimed ones).
    pub iterations: usize,
    pub warmup: usize,
    /// Side of the square synthetic frames, in pixels.
    pub size: u32,
}

/// What [`measure`] found.
#[derive(Clone, Debug, Serialize)]
pub struct Throughput {
    pub pvr: String,
    pub device: String,
    pub precision: String,
    pub batch: usize,
    /// Frames per feature (1 for image PVRs).
    pub window: usize,
    pub size: u32,
    pub iterations: usize,
    /// The median pass, and the fastest.
    pub median_seconds: f64,
    pub min_seconds: f64,
    /// Features per second at the median pass.
    pub features_per_second: f64,
}

/// Times `pvr` (loaded at `at`) on synthetic frames.
pub fn measure(pvr: &LoadedPvr, at: &Placement, request: &ThroughputRequest) -> Result<Throughput> {
    if request.batch == 0 || request.iterations == 0 || request.size == 0 {
        return Err(Error::InvalidArgument(
            "--batch, --iterations and --size must be at least 1".into(),
        ));
    }
    let window = pvr.window();
    let frames: Vec<RgbImage> = (0..request.batch * window)
        .map(|index| synthetic_frame(request.size, index))
        .collect();
    for _ in 0..request.warmup {
        pvr.encode(&frames)?;
    }
    let mut seconds = Vec::with_capacity(request.iterations);
    for _ in 0..request.iterations {
        let started = Instant::now();
        pvr.encode(&frames)?;
        seconds.push(started.elapsed().as_secs_f64());
    }
    seconds.sort_by(f64::total_cmp);
    let median = seconds[seconds.len() / 2];
    Ok(Throughput {
        pvr: pvr.id.clone(),
        device: crate::device::name(&at.device).to_string(),
        precision: at.precision.to_string(),
        batch: request.batch,
        window,
        size: request.size,
        iterations: request.iterations,
        median_seconds: median,
        min_seconds: seconds[0],
        features_per_second: request.batch as f64 / median,
    })
}

/// A frame of smooth gradients that differs from one index to the next.
fn synthetic_frame(size: u32, index: usize) -> RgbImage {
    let mut data = Vec::with_capacity((size * size * 3) as usize);
    for y in 0..size {
        for x in 0..size {
            let base = (x + 2 * y) as usize + 7 * index;
            data.extend_from_slice(&[base as u8, (base / 2) as u8, (255 - base % 256) as u8]);
        }
    }
    RgbImage {
        width: size,
        height: size,
        data,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bench_times_whole_batches_and_refuses_empty_ones() {
        let at = Placement::cpu();
        let pixels = super::super::load("pixels16", None, &at).unwrap();
        let request = ThroughputRequest {
            batch: 4,
            iterations: 3,
            warmup: 1,
            size: 32,
        };
        let measured = measure(&pixels, &at, &request).unwrap();
        assert_eq!(
            (measured.batch, measured.window, measured.iterations),
            (4, 1, 3)
        );
        assert!(measured.min_seconds <= measured.median_seconds);
        assert!(measured.features_per_second > 0.0);
        assert_eq!(measured.device, "cpu");
        let empty = ThroughputRequest {
            batch: 0,
            ..request
        };
        assert!(measure(&pixels, &at, &empty).is_err());
    }
}
