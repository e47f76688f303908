//! What the video PVRs (timesformer.rs, videomae.rs, vivit.rs) share: the
//! frame-buffer encoder, the tubelet embedding, the fixed sin/cos position
//! table, and the pre-norm layers in Hugging Face's names
//! (`layernorm_before`, `attention.attention.*`, `attention.output.dense`,
//! `layernorm_after`, `intermediate.dense`, `output.dense`), built into the
//! same [`Block`] as the image ViTs.

use std::collections::BTreeMap;

use super::placement::Placement;
use candle_core::{DType, IndexOp, Tensor};

use super::fast_vit::{run_blocks as run_fast, FastBlock, LastBlock};
use super::preprocess::Preprocess;
use super::vit::{get, Activation, Block, LayerNorm, Linear};
use super::{model_error, Encoder, Family, RgbImage};
use crate::{Error, Result};

/// What a feature is computed from, besides the frames themselves: recorded
/// in the cache key (via [`super::describe`]) so that a cache of another
/// buffer is refused.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct FrameBuffer {
    /// N_f: the step's own frame and the N_f − 1 before it.
    pub frames: usize,
    /// Steps between buffered frames (1: consecutive steps).
    pub stride: usize,
    /// What stands in for frames before the episode's first.
    pub padding: &'static str,
}

impl FrameBuffer {
    /// The paper's buffer: the newest N_f consecutive frames, the episode's
    /// first frame repeated before its start (what `encoders::window_frames` builds).
    pub const fn paper(frames: usize) -> Self {
        FrameBuffer {
            frames,
            stride: 1,
            padding: "repeat the episode's first frame",
        }
    }
}

/// A video network's forward pass: `[B, N_f, 3, H, W]` normalised frames
/// (oldest first) → `[B, D]` features.
type VideoForward = Box<dyn Fn(&Tensor) -> candle_core::Result<Tensor> + Send + Sync>;

/// A video PVR: every frame of every window preprocessed as the model's
/// processor does, then one batched forward pass over the windows.
struct VideoNetwork {
    id: String,
    preprocess: Preprocess,
    at: Placement,
    frames: usize,
    dim: usize,
    forward: VideoForward,
}

/// Entry `id`'s encoder: the `built` model of `family` (its N_f and feature
/// dimension) and its `forward` pass, behind the entry's preprocessing.
pub(crate) fn encoder<M: Send + Sync + 'static>(
    id: &str,
    family: &dyn Family,
    built: candle_core::Result<M>,
    forward: fn(&M, &Tensor) -> candle_core::Result<Tensor>,
    preprocess: Option<&Preprocess>,
    at: &Placement,
) -> Result<Box<dyn Encoder>> {
    let model =
        built.map_err(|e| model_error(id, &format!("building {}", family.describe()), e))?;
    let preprocess = preprocess
        .cloned()
        .ok_or_else(|| Error::InvalidArgument(format!("PVR {id} has no preprocessing")))?;
    Ok(Box::new(VideoNetwork {
        id: id.to_string(),
        preprocess,
        at: at.clone(),
        frames: family.window(),
        dim: family.feature_dim(),
        forward: Box::new(move |x| forward(&model, x)),
    }))
}

impl Encoder for VideoNetwork {
    fn feature_dim(&self) -> usize {
        self.dim
    }

    fn window(&self) -> usize {
        self.frames
    }

    fn encode(&self, frames: &[RgbImage]) -> Result<Vec<f32>> {
        if frames.is_empty() {
            return Ok(vec![]);
        }
        let windows = frames.len() / self.frames;
        let (data, w, h) = self.preprocess.apply_batch(frames)?;
        let run = || -> candle_core::Result<Vec<f32>> {
            let x = Tensor::from_vec(
                data,
                (windows, self.frames, 3, h as usize, w as usize),
                &self.at.device,
            )?
            .to_dtype(self.at.dtype())?;
            let y = (self.forward)(&x)?;
            y.to_dtype(DType::F32)?.flatten_all()?.to_vec1()
        };
        run().map_err(|e| model_error(&self.id, "forward pass", e))
    }
}

/// Canonical names and shapes of the tubelet (or per-frame patch, `kt` 0)
/// embedding, `embeddings.patch_embeddings.projection`.
pub(crate) fn embedding_expected(d: usize, kt: usize, p: usize) -> Vec<(String, Vec<usize>)> {
    let prefix = "embeddings.patch_embeddings.projection";
    let kernel = if kt == 0 {
        vec![d, 3, p, p]
    } else {
        vec![d, 3, kt, p, p]
    };
    vec![
        (format!("{prefix}.weight"), kernel),
        (format!("{prefix}.bias"), vec![d]),
    ]
}

/// Canonical names and shapes of the layers `encoder.layer.0..depth`.
pub(crate) fn encoder_expected(
    depth: usize,
    d: usize,
    m: usize,
    qkv: QkvNames,
) -> Vec<(String, Vec<usize>)> {
    (0..depth)
        .flat_map(|i| layer_expected(&format!("encoder.layer.{i}"), d, m, qkv))
        .collect()
}

/// `prefix.{weight,bias}` of a LayerNorm of width `d`.
pub(crate) fn norm_expected(prefix: &str, d: usize) -> Vec<(String, Vec<usize>)> {
    vec![
        (format!("{prefix}.weight"), vec![d]),
        (format!("{prefix}.bias"), vec![d]),
    ]
}

/// Checks a clip's shape against the model's: `[B, frames, 3, image, image]`.
pub(crate) fn check_clip(x: &Tensor, frames: usize, image: usize) -> candle_core::Result<usize> {
    let (b, t, c, h, w) = x.dims5()?;
    if t != frames || c != 3 || h != image || w != image {
        candle_core::bail!(
            "expected clips of [B, {frames}, 3, {image}, {image}], got {:?}",
            x.dims()
        );
    }
    Ok(b)
}

/// A 3-D convolution whose kernel equals its stride, `(kt, p, p)`, as one
/// matmul over flattened `(c, t, y, x)` tubelets: `[B, T, 3, H, W]` →
/// `[B, (T/kt)·(H/p)·(W/p), D]`, tokens in `(t, y, x)` order like the
/// convolution's flattened output. `kt` 1 with `T` 1 is a ViT's patch embedding.
pub(crate) struct Tubelets {
    linear: Linear,
    kt: usize,
    p: usize,
}

impl Tubelets {
    /// From the convolution's `[D, 3, kt, p, p]` (or `[D, 3, p, p]`) weight.
    pub fn new(
        weight: Tensor,
        bias: Tensor,
        kt: usize,
        p: usize,
        at: &Placement,
    ) -> candle_core::Result<Self> {
        let dim = weight.dim(0)?;
        let weight = weight.reshape((dim, 3 * kt * p * p))?;
        Ok(Tubelets {
            linear: Linear::new(weight, Some(bias), at)?,
            kt,
            p,
        })
    }

    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let (b, t, _, h, w) = x.dims5()?;
        let (kt, p) = (self.kt, self.p);
        let (gt, gy, gx) = (t / kt, h / p, w / p);
        let tubelets = x
            .reshape(vec![b, gt, kt, 3, gy, p, gx, p])?
            .permute([0, 1, 4, 6, 3, 2, 5, 7])?
            .contiguous()?
            .reshape((b, gt * gy * gx, 3 * kt * p * p))?;
        self.linear.forward(&tubelets)
    }
}

/// The fixed sin/cos position table of VideoMAE (and the original
/// Transformer): `[positions, dim]`, angle `pos / 10000^(2⌊j/2⌋/dim)`, sine in
/// even channels, cosine in odd ones; computed in f64 as the reference does.
pub fn sinusoid_table(positions: usize, dim: usize) -> Vec<f32> {
    let mut table = Vec::with_capacity(positions * dim);
    for pos in 0..positions {
        for j in 0..dim {
            let angle = pos as f64 / 10000f64.powf(2.0 * (j / 2) as f64 / dim as f64);
            table.push(if j % 2 == 0 { angle.sin() } else { angle.cos() } as f32);
        }
    }
    table
}

/// How a layer's checkpoint holds its query, key and value projections.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum QkvNames {
    /// `qkv.{weight,bias}`, the three side by side (TimeSformer).
    Fused,
    /// `{query,key,value}.{weight,bias}` (ViViT).
    Separate,
    /// `{query,key,value}.weight`, `q_bias`, `v_bias`: no key bias (VideoMAE).
    SeparateQvBias,
}

/// Canonical names and shapes of one attention module (`attention` or
/// TimeSformer's `temporal_attention`) under `prefix`.
pub(crate) fn attention_expected(
    prefix: &str,
    d: usize,
    qkv: QkvNames,
) -> Vec<(String, Vec<usize>)> {
    let mut v = Vec::new();
    let mut add = |n: &str, s: Vec<usize>| v.push((format!("{prefix}.{n}"), s));
    match qkv {
        QkvNames::Fused => {
            add("attention.qkv.weight", vec![3 * d, d]);
            add("attention.qkv.bias", vec![3 * d]);
        }
        QkvNames::Separate => {
            for p in ["query", "key", "value"] {
                add(&format!("attention.{p}.weight"), vec![d, d]);
                add(&format!("attention.{p}.bias"), vec![d]);
            }
        }
        QkvNames::SeparateQvBias => {
            for p in ["query", "key", "value"] {
                add(&format!("attention.{p}.weight"), vec![d, d]);
            }
            add("attention.q_bias", vec![d]);
            add("attention.v_bias", vec![d]);
        }
    }
    add("output.dense.weight", vec![d, d]);
    add("output.dense.bias", vec![d]);
    v
}

/// Canonical names and shapes of one pre-norm layer under `prefix` (attention,
/// its norms and the MLP of width `m`).
pub(crate) fn layer_expected(
    prefix: &str,
    d: usize,
    m: usize,
    qkv: QkvNames,
) -> Vec<(String, Vec<usize>)> {
    let mut v = attention_expected(&format!("{prefix}.attention"), d, qkv);
    let mut add = |n: &str, s: Vec<usize>| v.push((format!("{prefix}.{n}"), s));
    for norm in ["layernorm_before", "layernorm_after"] {
        add(&format!("{norm}.weight"), vec![d]);
        add(&format!("{norm}.bias"), vec![d]);
    }
    add("intermediate.dense.weight", vec![m, d]);
    add("intermediate.dense.bias", vec![m]);
    add("output.dense.weight", vec![d, m]);
    add("output.dense.bias", vec![d]);
    v
}

/// `prefix.{weight,bias}` as a linear layer.
pub(crate) fn linear(
    w: &BTreeMap<String, Tensor>,
    prefix: &str,
    at: &Placement,
) -> candle_core::Result<Linear> {
    Linear::new(
        get(w, &format!("{prefix}.weight"))?,
        Some(get(w, &format!("{prefix}.bias"))?),
        at,
    )
}

/// `prefix.{weight,bias}` as a LayerNorm.
pub(crate) fn layer_norm(
    w: &BTreeMap<String, Tensor>,
    prefix: &str,
    eps: f64,
    at: &Placement,
) -> candle_core::Result<LayerNorm> {
    LayerNorm::new(
        get(w, &format!("{prefix}.weight"))?,
        get(w, &format!("{prefix}.bias"))?,
        eps,
        at,
    )
}

/// The attention module under `prefix` as (fused qkv, output projection).
pub(crate) fn attention(
    w: &BTreeMap<String, Tensor>,
    prefix: &str,
    qkv: QkvNames,
    at: &Placement,
) -> candle_core::Result<(Linear, Linear)> {
    let get = |n: &str| get(w, &format!("{prefix}.attention.{n}"));
    let fused = match qkv {
        QkvNames::Fused => linear(w, &format!("{prefix}.attention.qkv"), at)?,
        QkvNames::Separate | QkvNames::SeparateQvBias => {
            let weight = Tensor::cat(
                &[
                    get("query.weight")?,
                    get("key.weight")?,
                    get("value.weight")?,
                ],
                0,
            )?;
            let bias = if qkv == QkvNames::Separate {
                Tensor::cat(
                    &[get("query.bias")?, get("key.bias")?, get("value.bias")?],
                    0,
                )?
            } else {
                let q = get("q_bias")?;
                let zeros = q.zeros_like()?;
                Tensor::cat(&[q, zeros, get("v_bias")?], 0)?
            };
            Linear::new(weight, Some(bias), at)?
        }
    };
    Ok((fused, linear(w, &format!("{prefix}.output.dense"), at)?))
}

/// The pre-norm layer under `prefix` as an image ViT's [`Block`].
pub(crate) fn layer_block(
    w: &BTreeMap<String, Tensor>,
    prefix: &str,
    qkv: QkvNames,
    eps: f64,
    at: &Placement,
) -> candle_core::Result<Block> {
    let (fused, proj) = attention(w, &format!("{prefix}.attention"), qkv, at)?;
    Ok(Block {
        norm1: layer_norm(w, &format!("{prefix}.layernorm_before"), eps, at)?,
        qkv: fused,
        proj,
        ls1: None,
        norm2: layer_norm(w, &format!("{prefix}.layernorm_after"), eps, at)?,
        fc1: linear(w, &format!("{prefix}.intermediate.dense"), at)?,
        fc2: linear(w, &format!("{prefix}.output.dense"), at)?,
        ls2: None,
    })
}

/// The layers `encoder.layer.0..depth` as blocks.
pub(crate) fn encoder_blocks(
    w: &BTreeMap<String, Tensor>,
    depth: usize,
    qkv: QkvNames,
    eps: f64,
    at: &Placement,
) -> candle_core::Result<Vec<Block>> {
    (0..depth)
        .map(|i| layer_block(w, &format!("encoder.layer.{i}"), qkv, eps, at))
        .collect()
}

/// A stack of pre-norm layers; on the CPU they run on plain buffers
/// (fast_vit.rs, the image ViTs' fast path), elsewhere in candle ops.
pub(crate) struct Layers {
    blocks: Vec<Block>,
    fast: Option<Vec<FastBlock>>,
    heads: usize,
    act: Activation,
}

impl Layers {
    pub fn new(
        blocks: Vec<Block>,
        heads: usize,
        act: Activation,
        at: &Placement,
    ) -> candle_core::Result<Self> {
        let fast = if at.fast_cpu() {
            Some(
                blocks
                    .iter()
                    .map(Block::fast)
                    .collect::<candle_core::Result<_>>()?,
            )
        } else {
            None
        };
        Ok(Layers {
            blocks,
            fast,
            heads,
            act,
        })
    }

    /// The same layers in candle ops only (to test one path against the other).
    pub fn without_fast_path(mut self) -> Self {
        self.fast = None;
        self
    }

    /// `[B, L, D]` tokens through every layer.
    pub fn forward(&self, x: Tensor) -> candle_core::Result<Tensor> {
        self.run(x, LastBlock::AllTokens)
    }

    /// `[B, L, D]` tokens through every layer → `[B, D]`: the first (class)
    /// token only, which the fast path's last block computes alone.
    pub fn class_tokens(&self, x: Tensor) -> candle_core::Result<Tensor> {
        self.run(x, LastBlock::ClassToken)?.i((.., 0))
    }

    fn run(&self, x: Tensor, last: LastBlock) -> candle_core::Result<Tensor> {
        let Some(fast) = &self.fast else {
            let mut x = x;
            for block in &self.blocks {
                x = block.forward(&x, self.heads, self.act)?;
            }
            return Ok(x);
        };
        let (b, l, d) = x.dims3()?;
        let mut h: Vec<f32> = x.flatten_all()?.to_vec1()?;
        run_fast(fast, &mut h, b, l, self.heads, self.act, last);
        Tensor::from_vec(h, (b, l, d), x.device())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sinusoid_table_is_sine_then_cosine_of_the_same_angle() {
        let t = sinusoid_table(3, 4);
        // Position 0: sin 0, cos 0.
        assert_eq!(&t[..4], &[0.0, 1.0, 0.0, 1.0]);
        // Position 2, channels 2 and 3: angle 2 / 10000^(2/4) = 0.02.
        assert!((t[8 + 2] - 0.02f64.sin() as f32).abs() < 1e-7);
        assert!((t[8 + 3] - 0.02f64.cos() as f32).abs() < 1e-7);
    }

    #[test]
    fn tubelets_are_the_convolution_with_kernel_equal_to_stride() {
        // [D=2, 3, kt=2, 2, 2] weights, a [1, 2, 3, 4, 4] clip: 4 tokens.
        let dev = candle_core::Device::Cpu;
        let weight = Tensor::arange(0f32, 48.0, &dev)
            .unwrap()
            .reshape((2, 3, 2, 2, 2))
            .unwrap();
        let bias = Tensor::new(&[0.5f32, -1.0], &dev).unwrap();
        let x = Tensor::arange(0f32, 96.0, &dev)
            .unwrap()
            .affine(0.01, -0.3)
            .unwrap()
            .reshape((1, 2, 3, 4, 4))
            .unwrap();
        let tokens = Tubelets::new(weight.clone(), bias.clone(), 2, 2, &Placement::cpu())
            .unwrap()
            .forward(&x)
            .unwrap();
        assert_eq!(tokens.dims(), [1, 4, 2]);
        // The convolution by its definition: out[d, y, x] = b[d] + Σ w[d, c, t, i, j] · in[c, t, 2y+i, 2x+j].
        let w: Vec<f32> = weight.flatten_all().unwrap().to_vec1().unwrap();
        let v: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
        let got: Vec<f32> = tokens.flatten_all().unwrap().to_vec1().unwrap();
        for (token, (gy, gx)) in [(0, 0), (0, 1), (1, 0), (1, 1)].into_iter().enumerate() {
            for d in 0..2 {
                let mut acc = [0.5f32, -1.0][d];
                for c in 0..3 {
                    for t in 0..2 {
                        for i in 0..2 {
                            for j in 0..2 {
                                let wi = (((d * 3 + c) * 2 + t) * 2 + i) * 2 + j;
                                let xi = ((t * 3 + c) * 4 + 2 * gy + i) * 4 + 2 * gx + j;
                                acc += w[wi] * v[xi];
                            }
                        }
                    }
                }
                assert!(
                    (got[token * 2 + d] - acc).abs() < 1e-4,
                    "token {token} channel {d}"
                );
            }
        }
    }
}
