//! VideoMAE (Tong et al.) fine-tuned on Kinetics-400, in Hugging Face's layout
//! (`VideoMAEForVideoClassification`, the hub's
//! `MCG-NJU/videomae-base-finetuned-kinetics`): 2×16×16 tubelets, the fixed
//! sin/cos position table (computed, not stored), ViT-B layers whose query
//! and value projections have biases and whose key projection has none. That
//! checkpoint uses mean pooling: the feature is the mean of the last layer's
//! tokens through `fc_norm`, exactly what its classifier reads.

use std::collections::BTreeMap;

use super::placement::{Place, Placement};
use candle_core::{Device, Tensor};
use serde::Serialize;

use super::preprocess::Preprocess;
use super::video::{self, QkvNames, Tubelets};
use super::vit::{get, Activation, LayerNorm};
use super::{Encoder, Family};

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct VideoMaeConfig {
    pub image: usize,
    pub patch: usize,
    /// Frames per tubelet.
    pub tubelet: usize,
    /// N_f, the frames of one clip.
    pub frames: usize,
    pub dim: usize,
    pub depth: usize,
    pub heads: usize,
    pub mlp: usize,
    /// The layers' LayerNorm epsilon (HF's `layer_norm_eps`).
    pub eps: f64,
    /// `fc_norm`'s epsilon: PyTorch's LayerNorm default, which HF uses there.
    pub fc_norm_eps: f64,
}

impl VideoMaeConfig {
    /// VideoMAE-Base on Kinetics-400: 16 frames of 224 px, 2×16×16 tubelets.
    pub const fn base_k400() -> Self {
        VideoMaeConfig {
            image: 224,
            patch: 16,
            tubelet: 2,
            frames: 16,
            dim: 768,
            depth: 12,
            heads: 12,
            mlp: 3072,
            eps: 1e-12,
            fc_norm_eps: 1e-5,
        }
    }

    fn tokens(&self) -> usize {
        (self.frames / self.tubelet) * (self.image / self.patch).pow(2)
    }

    pub fn build(
        &self,
        w: &BTreeMap<String, Tensor>,
        at: &Placement,
    ) -> candle_core::Result<VideoMae> {
        let e = |n: &str| get(w, &format!("embeddings.patch_embeddings.projection.{n}"));
        let pos = video::sinusoid_table(self.tokens(), self.dim);
        Ok(VideoMae {
            config: self.clone(),
            embed: Tubelets::new(e("weight")?, e("bias")?, self.tubelet, self.patch, at)?,
            pos: Tensor::from_vec(pos, (self.tokens(), self.dim), &Device::Cpu)?.place(at)?,
            layers: video::Layers::new(
                video::encoder_blocks(w, self.depth, QkvNames::SeparateQvBias, self.eps, at)?,
                self.heads,
                Activation::Gelu,
                at,
            )?,
            fc_norm: video::layer_norm(w, "fc_norm", self.fc_norm_eps, at)?,
        })
    }
}

impl Family for VideoMaeConfig {
    fn feature_dim(&self) -> usize {
        self.dim
    }

    fn window(&self) -> usize {
        self.frames
    }

    fn expected(&self) -> Vec<(String, Vec<usize>)> {
        let d = self.dim;
        let mut v = video::embedding_expected(d, self.tubelet, self.patch);
        v.extend(video::encoder_expected(
            self.depth,
            d,
            self.mlp,
            QkvNames::SeparateQvBias,
        ));
        v.extend(video::norm_expected("fc_norm", d));
        v
    }

    fn describe(&self) -> String {
        format!(
            "VideoMAE ViT-B/{}, {}x{p}x{p} tubelets, {} frames",
            self.patch,
            self.tubelet,
            self.frames,
            p = self.patch
        )
    }

    fn output(&self) -> &'static str {
        "mean of the last layer's tokens through fc_norm (the checkpoint's mean pooling)"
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
            VideoMae::forward,
            preprocess,
            at,
        )
    }
}

pub struct VideoMae {
    config: VideoMaeConfig,
    embed: Tubelets,
    /// `[tokens, D]`.
    pos: Tensor,
    layers: video::Layers,
    fc_norm: LayerNorm,
}

impl VideoMae {
    /// The model without its CPU fast path (candle ops only, as on a GPU).
    pub fn without_fast_path(mut self) -> Self {
        self.layers = self.layers.without_fast_path();
        self
    }

    /// `[B, frames, 3, image, image]` → `[B, D]`.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.fc_norm.forward(&self.last_hidden_state(x)?.mean(1)?)
    }

    /// `[B, frames, 3, image, image]` → the last layer's `[B, tokens, D]`
    /// (HF's `last_hidden_state`: with mean pooling there is no final norm).
    pub fn last_hidden_state(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let c = &self.config;
        video::check_clip(x, c.frames, c.image)?;
        let h = self.embed.forward(x)?.broadcast_add(&self.pos)?;
        self.layers.forward(h)
    }
}
