//! TimeSformer (Bertasius et al., divided space–time attention) in Hugging
//! Face's layout (`TimesformerForVideoClassification`, the hub's
//! `facebook/timesformer-base-finetuned-k400`): per frame a ViT-B/16 patch
//! embedding with learned space embeddings, learned time embeddings per
//! patch; each layer first attends over time within each patch (with its own
//! norm and an extra dense layer on the residual), then over space within
//! each frame, the class token copied into every frame and its outputs
//! averaged. The feature is the class token after the final norm.

use std::collections::BTreeMap;

use super::placement::{Place, Placement};
use candle_core::{IndexOp, Tensor};
use serde::Serialize;

use super::fast_vit::{self, LastBlock};
use super::preprocess::Preprocess;
use super::video::{self, QkvNames, Tubelets};
use super::vit::{self, get, Activation, LayerNorm, Linear};
use super::{Encoder, Family};

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TimesformerConfig {
    pub image: usize,
    pub patch: usize,
    /// N_f, the frames of one clip.
    pub frames: usize,
    pub dim: usize,
    pub depth: usize,
    pub heads: usize,
    pub mlp: usize,
    pub eps: f64,
}

impl TimesformerConfig {
    /// TimeSformer-Base on Kinetics-400: 8 frames of 224 px, ViT-B/16.
    pub const fn base_k400() -> Self {
        TimesformerConfig {
            image: 224,
            patch: 16,
            frames: 8,
            dim: 768,
            depth: 12,
            heads: 12,
            mlp: 3072,
            eps: 1e-6,
        }
    }

    fn patches(&self) -> usize {
        (self.image / self.patch).pow(2)
    }

    pub fn build(
        &self,
        w: &BTreeMap<String, Tensor>,
        at: &Placement,
    ) -> candle_core::Result<Timesformer> {
        let e = |n: &str| get(w, &format!("embeddings.{n}"));
        let (d, n) = (self.dim, self.patches());
        let pos = e("position_embeddings")?.reshape((n + 1, d))?.place(at)?;
        let layers = (0..self.depth)
            .map(|i| {
                let l = format!("encoder.layer.{i}");
                let (temporal_qkv, temporal_proj) =
                    video::attention(w, &format!("{l}.temporal_attention"), QkvNames::Fused, at)?;
                Ok(Layer {
                    temporal_norm: video::layer_norm(
                        w,
                        &format!("{l}.temporal_layernorm"),
                        self.eps,
                        at,
                    )?,
                    temporal_qkv,
                    temporal_proj,
                    temporal_dense: video::linear(w, &format!("{l}.temporal_dense"), at)?,
                    spatial: video::layer_block(w, &l, QkvNames::Fused, self.eps, at)?,
                })
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        let fast = if at.fast_cpu() {
            Some(
                layers
                    .iter()
                    .map(|l| {
                        Ok(FastLayer {
                            temporal_norm: l.temporal_norm.fast()?,
                            temporal_qkv: l.temporal_qkv.fast()?,
                            temporal_proj: l.temporal_proj.fast()?,
                            temporal_dense: l.temporal_dense.fast()?,
                            spatial: l.spatial.fast()?,
                        })
                    })
                    .collect::<candle_core::Result<Vec<_>>>()?,
            )
        } else {
            None
        };
        Ok(Timesformer {
            config: self.clone(),
            fast,
            patch_embed: Tubelets::new(
                e("patch_embeddings.projection.weight")?,
                e("patch_embeddings.projection.bias")?,
                1,
                self.patch,
                at,
            )?,
            cls_pos: (e("cls_token")?.reshape(d)?.place(at)? + pos.i(0)?)?,
            space: pos.narrow(0, 1, n)?.contiguous()?,
            time: e("time_embeddings")?.reshape((self.frames, d))?.place(at)?,
            layers,
            norm: video::layer_norm(w, "layernorm", self.eps, at)?,
        })
    }
}

impl Family for TimesformerConfig {
    fn feature_dim(&self) -> usize {
        self.dim
    }

    fn window(&self) -> usize {
        self.frames
    }

    fn expected(&self) -> Vec<(String, Vec<usize>)> {
        let (d, m) = (self.dim, self.mlp);
        let mut v = vec![
            ("embeddings.cls_token".to_string(), vec![1, 1, d]),
            (
                "embeddings.position_embeddings".to_string(),
                vec![1, self.patches() + 1, d],
            ),
            (
                "embeddings.time_embeddings".to_string(),
                vec![1, self.frames, d],
            ),
        ];
        v.extend(video::embedding_expected(d, 0, self.patch));
        v.extend(video::encoder_expected(self.depth, d, m, QkvNames::Fused));
        for i in 0..self.depth {
            let l = format!("encoder.layer.{i}");
            v.extend(video::attention_expected(
                &format!("{l}.temporal_attention"),
                d,
                QkvNames::Fused,
            ));
            v.extend(video::norm_expected(&format!("{l}.temporal_layernorm"), d));
            v.push((format!("{l}.temporal_dense.weight"), vec![d, d]));
            v.push((format!("{l}.temporal_dense.bias"), vec![d]));
        }
        v.extend(video::norm_expected("layernorm", d));
        v
    }

    fn describe(&self) -> String {
        format!(
            "TimeSformer-B/{} divided space-time, {} frames",
            self.patch, self.frames
        )
    }

    fn output(&self) -> &'static str {
        "class token after the final norm"
    }

    fn encoder(
        &self,
        id: &str,
        tensors: &BTreeMap<String, Tensor>,
        preprocess: Option<&Preprocess>,
        at: &Placement,
    ) -> crate::Result<Box<dyn Encoder>> {
        video::encoder(
            id,
            self,
            self.build(tensors, at),
            Timesformer::forward,
            preprocess,
            at,
        )
    }
}

/// One divided space–time layer.
struct Layer {
    temporal_norm: LayerNorm,
    temporal_qkv: Linear,
    temporal_proj: Linear,
    temporal_dense: Linear,
    /// Spatial attention and the MLP, with their norms.
    spatial: vit::Block,
}

pub struct Timesformer {
    config: TimesformerConfig,
    patch_embed: Tubelets,
    /// The class token plus its space embedding, `[D]`.
    cls_pos: Tensor,
    /// `[patches, D]`.
    space: Tensor,
    /// `[frames, D]`.
    time: Tensor,
    layers: Vec<Layer>,
    /// The layers on plain buffers, on the CPU (fast_vit.rs's kernels).
    fast: Option<Vec<FastLayer>>,
    norm: LayerNorm,
}

/// A [`Layer`] on plain buffers.
struct FastLayer {
    temporal_norm: fast_vit::Norm,
    temporal_qkv: fast_vit::Dense,
    temporal_proj: fast_vit::Dense,
    temporal_dense: fast_vit::Dense,
    spatial: fast_vit::FastBlock,
}

/// The fast path's buffers, kept from layer to layer (fresh ones would be
/// zeroed and page-faulted in again for every layer: ~4% of a clip's time).
#[derive(Default)]
struct Scratch {
    patches: Vec<f32>,
    normed: Vec<f32>,
    qkv: Vec<f32>,
    attended: Vec<f32>,
    projected: Vec<f32>,
    hidden: Vec<f32>,
}

impl Timesformer {
    /// `[B, frames, 3, image, image]` → `[B, D]`.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.norm
            .forward(&self.encoded(x, LastBlock::ClassToken)?.i((.., 0))?)
    }

    /// What HF's model returns as `last_hidden_state`: every token after the final norm.
    pub fn last_hidden_state(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.norm.forward(&self.encoded(x, LastBlock::AllTokens)?)
    }

    /// `[B, frames, 3, image, image]` → `[B, 1 + patches·frames, D]` after the
    /// layers (before the final norm); patch tokens in (patch, frame) order.
    /// With `LastBlock::ClassToken` the fast path's last layer computes only
    /// the class token (the other rows keep the layer before's output).
    fn encoded(&self, x: &Tensor, last: LastBlock) -> candle_core::Result<Tensor> {
        let c = &self.config;
        let b = video::check_clip(x, c.frames, c.image)?;
        let (t, n, d) = (c.frames, c.patches(), c.dim);
        // Per frame: patches plus space embeddings, [B, T, N, D] …
        let frames = x.reshape((b * t, 1, 3, c.image, c.image))?;
        let patches = self
            .patch_embed
            .forward(&frames)?
            .broadcast_add(&self.space)?
            .reshape((b, t, n, d))?;
        // … then per patch over time plus time embeddings, [B, N·T, D].
        let tokens = patches
            .permute((0, 2, 1, 3))?
            .broadcast_add(&self.time)?
            .reshape((b, n * t, d))?;
        let cls = self.cls_pos.reshape((1, 1, d))?.broadcast_as((b, 1, d))?;
        let mut h = Tensor::cat(&[&cls, &tokens], 1)?;
        if let Some(fast) = &self.fast {
            let mut buffer: Vec<f32> = h.flatten_all()?.to_vec1()?;
            let mut scratch = Scratch::default();
            for (index, layer) in fast.iter().enumerate() {
                let class_only = last == LastBlock::ClassToken && index + 1 == fast.len();
                self.fast_layer(layer, &mut buffer, b, class_only, &mut scratch);
            }
            return Tensor::from_vec(buffer, (b, 1 + n * t, d), x.device());
        }
        for layer in &self.layers {
            h = self.layer(layer, &h, b)?;
        }
        Ok(h)
    }

    /// The model without its CPU fast path (candle ops only, as on a GPU).
    pub fn without_fast_path(mut self) -> Self {
        self.fast = None;
        self
    }

    /// [`Self::layer`] on plain buffers: `h` is `[B, 1 + N·T, D]`, tokens in
    /// (patch, frame) order. `class_only`: the class token's output alone (the
    /// spatial attention of its copies, its MLP); the patch rows stay as they were.
    fn fast_layer(
        &self,
        l: &FastLayer,
        h: &mut [f32],
        b: usize,
        class_only: bool,
        scratch: &mut Scratch,
    ) {
        let c = &self.config;
        let (t, n, d) = (c.frames, c.patches(), c.dim);
        let tokens = 1 + n * t;
        let Scratch {
            patches,
            normed,
            qkv,
            attended,
            projected,
            hidden,
        } = scratch;
        // Every buffer is written whole before it is read: no need to clear.
        let sized = |buffer: &mut Vec<f32>, len: usize| buffer.resize(len, 0.0);
        // Time: the patch tokens of each clip, in (patch, frame) order, are
        // already B·N sequences of T rows.
        let rows = b * n * t;
        sized(patches, rows * d);
        for (clip, out) in patches.chunks_mut(n * t * d).enumerate() {
            out.copy_from_slice(&h[(clip * tokens + 1) * d..(clip + 1) * tokens * d]);
        }
        sized(normed, rows * d);
        sized(qkv, rows * 3 * d);
        sized(attended, rows * d);
        sized(projected, rows * d);
        fast_vit::layer_norm(patches, d, &l.temporal_norm, normed);
        fast_vit::matmul_bias(normed, rows, &l.temporal_qkv, qkv);
        fast_vit::attention(qkv, b * n, t, d, c.heads, attended);
        fast_vit::matmul_bias(attended, rows, &l.temporal_proj, projected);
        fast_vit::matmul_bias(projected, rows, &l.temporal_dense, attended);
        fast_vit::residual(patches, attended, d, None);
        // Space: per frame, a copy of the class token and the frame's N patches.
        let frames = b * t;
        let seq = 1 + n;
        let srows = frames * seq;
        let spatial_in = projected;
        sized(spatial_in, srows * d);
        for clip in 0..b {
            for frame in 0..t {
                let base = (clip * t + frame) * seq * d;
                spatial_in[base..base + d]
                    .copy_from_slice(&h[clip * tokens * d..(clip * tokens + 1) * d]);
                for patch in 0..n {
                    let src = ((clip * n + patch) * t + frame) * d;
                    let dst = base + (1 + patch) * d;
                    spatial_in[dst..dst + d].copy_from_slice(&patches[src..src + d]);
                }
            }
        }
        let s = &l.spatial;
        sized(normed, srows * d);
        sized(qkv, srows * 3 * d);
        fast_vit::layer_norm(spatial_in, d, &s.norm1, normed);
        fast_vit::matmul_bias(normed, srows, &s.qkv, qkv);
        if class_only {
            // The class token's copies, one per frame: attention, projection,
            // their mean onto the class token, then its MLP.
            sized(attended, frames * d);
            fast_vit::class_token_attention(qkv, frames, seq, d, c.heads, attended);
            let spatial = &mut spatial_in[..frames * d];
            fast_vit::matmul_bias(attended, frames, &s.proj, spatial);
            let mut cls: Vec<f32> = h
                .chunks(tokens * d)
                .flat_map(|clip| clip[..d].to_vec())
                .collect();
            for (clip, cls) in cls.chunks_mut(d).enumerate() {
                for out in spatial[clip * t * d..(clip + 1) * t * d].chunks(d) {
                    cls.iter_mut()
                        .zip(out)
                        .for_each(|(c, o)| *c += o / t as f32);
                }
            }
            fast_vit::mlp_residual(s, &mut cls, b, Activation::Gelu);
            for (clip, cls) in h.chunks_mut(tokens * d).zip(cls.chunks(d)) {
                clip[..d].copy_from_slice(cls);
            }
            return;
        }
        sized(attended, srows * d);
        fast_vit::attention(qkv, frames, seq, d, c.heads, attended);
        let spatial = qkv;
        spatial.truncate(srows * d);
        fast_vit::matmul_bias(attended, srows, &s.proj, spatial);
        // Back to (patch, frame) order; the class token gains the mean of its copies' outputs.
        for clip in 0..b {
            let cls = &mut h[clip * tokens * d..(clip * tokens + 1) * d];
            for frame in 0..t {
                let out = &spatial[(clip * t + frame) * seq * d..][..d];
                cls.iter_mut()
                    .zip(out)
                    .for_each(|(c, o)| *c += o / t as f32);
            }
            for patch in 0..n {
                for frame in 0..t {
                    let dst = (clip * tokens + 1 + patch * t + frame) * d;
                    let src = ((clip * n + patch) * t + frame) * d;
                    let out = ((clip * t + frame) * seq + 1 + patch) * d;
                    for k in 0..d {
                        h[dst + k] = patches[src + k] + spatial[out + k];
                    }
                }
            }
        }
        // The MLP.
        let all = b * tokens;
        sized(normed, all * d);
        sized(hidden, all * s.fc1.out);
        sized(attended, all * d);
        fast_vit::layer_norm(h, d, &s.norm2, normed);
        fast_vit::matmul_bias(normed, all, &s.fc1, hidden);
        fast_vit::activation(Activation::Gelu, hidden);
        fast_vit::matmul_bias(hidden, all, &s.fc2, attended);
        fast_vit::residual(h, attended, d, None);
    }

    fn layer(&self, l: &Layer, h: &Tensor, b: usize) -> candle_core::Result<Tensor> {
        let c = &self.config;
        let (t, n, d) = (c.frames, c.patches(), c.dim);
        let cls = h.narrow(1, 0, 1)?;
        let patches = h.narrow(1, 1, n * t)?;
        // Time: each patch's T tokens attend to each other.
        let temporal_in = l.temporal_norm.forward(&patches.reshape((b * n, t, d))?)?;
        let temporal = vit::attention(&l.temporal_qkv, &l.temporal_proj, &temporal_in, c.heads)?
            .reshape((b, n * t, d))?;
        let patches = (patches + l.temporal_dense.forward(&temporal)?)?;
        // Space: each frame's N tokens and a copy of the class token.
        let per_frame = patches
            .reshape((b, n, t, d))?
            .permute((0, 2, 1, 3))?
            .reshape((b * t, n, d))?;
        let cls_copies = cls.broadcast_as((b, t, d))?.reshape((b * t, 1, d))?;
        let spatial_in = Tensor::cat(&[&cls_copies, &per_frame], 1)?;
        let s = &l.spatial;
        let spatial = vit::attention(&s.qkv, &s.proj, &s.norm1.forward(&spatial_in)?, c.heads)?;
        let cls_residual = spatial
            .narrow(1, 0, 1)?
            .reshape((b, t, d))?
            .mean_keepdim(1)?;
        let patch_residual = spatial
            .narrow(1, 1, n)?
            .reshape((b, t, n, d))?
            .permute((0, 2, 1, 3))?
            .reshape((b, n * t, d))?;
        let h = (Tensor::cat(&[&cls, &patches], 1)?
            + Tensor::cat(&[&cls_residual, &patch_residual], 1)?)?;
        let m = vit::mlp(&s.fc1, &s.fc2, &s.norm2.forward(&h)?, Activation::Gelu)?;
        h + m
    }
}
