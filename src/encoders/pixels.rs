//! The `pixels` baselines: each frame area-averaged to S x S RGB (`pixels`:
//! 32, 3072-d; `pixels16`: 16, 768-d), flattened row-major as (y, x,
//! channel) and scaled to [0, 1].
//!
//! Area averaging is exact box filtering: output pixel (X, Y) is the mean of the
//! input over [X·w/S, (X+1)·w/S) × [Y·h/S, (Y+1)·h/S), partial pixels
//! weighted by their covered fraction (OpenCV's INTER_AREA, PIL's BOX), so any
//! frame size works and a 128 x 128 frame averages exact 4 x 4 blocks.

use std::collections::BTreeMap;

use super::placement::Placement;
use candle_core::Tensor;
use serde::Serialize;

use crate::image::RgbImage;
use crate::Result;

use super::preprocess::{check_image, Preprocess};
use super::{Encoder, Family};

/// The side of `pixels`, the paper-era baseline.
pub const SIDE: usize = 32;

/// The baseline's family: no parameters, no weights, no preprocessing.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PixelsConfig {
    /// Output side; left out of the cache key at 32, so `pixels` caches
    /// made before there were other sides keep their key.
    #[serde(skip_serializing_if = "is_default_side")]
    pub side: usize,
}

fn is_default_side(side: &usize) -> bool {
    *side == SIDE
}

impl PixelsConfig {
    pub const fn new(side: usize) -> Self {
        PixelsConfig { side }
    }
}

impl Family for PixelsConfig {
    fn feature_dim(&self) -> usize {
        self.side * self.side * 3
    }

    fn expected(&self) -> Vec<(String, Vec<usize>)> {
        vec![]
    }

    fn describe(&self) -> String {
        format!("{0}x{0} area average", self.side)
    }

    fn output(&self) -> &'static str {
        match self.side {
            32 => "32x32 area-averaged RGB, (y, x, c), /255",
            16 => "16x16 area-averaged RGB, (y, x, c), /255",
            _ => "area-averaged RGB (side in the arch), (y, x, c), /255",
        }
    }

    fn encoder(
        &self,
        _id: &str,
        _tensors: &BTreeMap<String, Tensor>,
        _preprocess: Option<&Preprocess>,
        _at: &Placement,
    ) -> Result<Box<dyn Encoder>> {
        Ok(Box::new(Pixels { side: self.side }))
    }
}

/// The encoder: area averaging on the CPU, whatever the device.
pub struct Pixels {
    side: usize,
}

/// The box-filter weights of output sample `o` of `side` over `n` inputs:
/// (index, weight) pairs summing to 1.
fn box_taps(o: usize, side: usize, n: usize) -> Vec<(usize, f64)> {
    let scale = n as f64 / side as f64;
    let (lo, hi) = (o as f64 * scale, (o + 1) as f64 * scale);
    let mut taps = Vec::new();
    let mut i = lo.floor() as usize;
    while (i as f64) < hi && i < n {
        let covered = (hi.min(i as f64 + 1.0) - lo.max(i as f64)).max(0.0);
        if covered > 0.0 {
            taps.push((i, covered / scale));
        }
        i += 1;
    }
    taps
}

impl Pixels {
    fn encode_one(&self, image: &RgbImage, out: &mut [f32]) {
        let side = self.side;
        let (w, h) = (image.width as usize, image.height as usize);
        let xs: Vec<Vec<(usize, f64)>> = (0..side).map(|o| box_taps(o, side, w)).collect();
        let ys: Vec<Vec<(usize, f64)>> = (0..side).map(|o| box_taps(o, side, h)).collect();
        for (oy, ty) in ys.iter().enumerate() {
            for (ox, tx) in xs.iter().enumerate() {
                let mut acc = [0f64; 3];
                for &(y, wy) in ty {
                    for &(x, wx) in tx {
                        let px = &image.data[(y * w + x) * 3..(y * w + x) * 3 + 3];
                        for c in 0..3 {
                            acc[c] += wy * wx * f64::from(px[c]);
                        }
                    }
                }
                for c in 0..3 {
                    out[(oy * side + ox) * 3 + c] = (acc[c] / 255.0) as f32;
                }
            }
        }
    }
}

impl Encoder for Pixels {
    fn feature_dim(&self) -> usize {
        self.side * self.side * 3
    }

    fn encode(&self, frames: &[RgbImage]) -> Result<Vec<f32>> {
        use rayon::prelude::*;
        for f in frames {
            check_image(f)?;
        }
        let dim = self.feature_dim();
        let mut out = vec![0f32; frames.len() * dim];
        out.par_chunks_mut(dim)
            .zip(frames.par_iter())
            .for_each(|(o, f)| self.encode_one(f, o));
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn block_average_of_a_128_frame() {
        let mut data = vec![0u8; 128 * 128 * 3];
        // Top-left 4x4 block: values 0..16 in red.
        for y in 0..4 {
            for x in 0..4 {
                data[(y * 128 + x) * 3] = (y * 4 + x) as u8;
            }
        }
        let frame = RgbImage {
            width: 128,
            height: 128,
            data,
        };
        let f = Pixels { side: 32 }
            .encode(std::slice::from_ref(&frame))
            .unwrap();
        assert_eq!(f.len(), 3072);
        assert!((f[0] - 7.5 / 255.0).abs() < 1e-7);
        assert_eq!(f[1], 0.0);
        // At 16, 8x8 blocks: the 16 values over 64 pixels.
        let f = Pixels { side: 16 }.encode(&[frame]).unwrap();
        assert_eq!(f.len(), 768);
        assert!((f[0] - (120.0 / 64.0) / 255.0).abs() < 1e-7);
    }

    #[test]
    fn taps_cover_each_output_fully() {
        for side in [16, 32] {
            for n in [1, 20, 32, 37, 128, 500] {
                for o in 0..side {
                    let s: f64 = box_taps(o, side, n).iter().map(|t| t.1).sum();
                    assert!((s - 1.0).abs() < 1e-9, "side={side} n={n} o={o} s={s}");
                }
            }
        }
    }
}
