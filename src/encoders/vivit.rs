//! ViViT (Arnab et al., model 1: joint space–time attention) on Kinetics-400
//! in Hugging Face's layout (`VivitForVideoClassification`, the hub's
//! `google/vivit-b-16x2-kinetics400`): 2×16×16 tubelets, a class token and
//! learned position embeddings over all tokens, ViT-B layers with the tanh
//! GELU, every token attending to every other. The feature is the class
//! token after the final norm.

use std::collections::BTreeMap;

use super::placement::{Place, Placement};
use candle_core::{IndexOp, Tensor};
use serde::Serialize;

use super::preprocess::Preprocess;
use super::video::{self, QkvNames, Tubelets};
use super::vit::{get, Activation, LayerNorm};
use super::{Encoder, Family};

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct VivitConfig {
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
    pub eps: f64,
}

impl VivitConfig {
    /// ViViT-B/16x2 on Kinetics-400: 32 frames of 224 px.
    pub const fn base_k400() -> Self {
        VivitConfig {
            image: 224,
            patch: 16,
            tubelet: 2,
            frames: 32,
            dim: 768,
            depth: 12,
            heads: 12,
            mlp: 3072,
            eps: 1e-6,
        }
    }

    fn tokens(&self) -> usize {
        (self.frames / self.tubelet) * (self.image / self.patch).pow(2)
    }

    pub fn build(
        &self,
        w: &BTreeMap<String, Tensor>,
        at: &Placement,
    ) -> candle_core::Result<Vivit> {
        let e = |n: &str| get(w, &format!("embeddings.{n}"));
        let (d, l) = (self.dim, self.tokens());
        let pos = e("position_embeddings")?.reshape((l + 1, d))?.place(at)?;
        Ok(Vivit {
            config: self.clone(),
            embed: Tubelets::new(
                e("patch_embeddings.projection.weight")?,
                e("patch_embeddings.projection.bias")?,
                self.tubelet,
                self.patch,
                at,
            )?,
            cls_pos: (e("cls_token")?.reshape(d)?.place(at)? + pos.i(0)?)?,
            pos: pos.narrow(0, 1, l)?.contiguous()?,
            layers: video::Layers::new(
                video::encoder_blocks(w, self.depth, QkvNames::Separate, self.eps, at)?,
                self.heads,
                Activation::GeluTanh,
                at,
            )?,
            norm: video::layer_norm(w, "layernorm", self.eps, at)?,
        })
    }
}

impl Family for VivitConfig {
    fn feature_dim(&self) -> usize {
        self.dim
    }

    fn window(&self) -> usize {
        self.frames
    }

    fn expected(&self) -> Vec<(String, Vec<usize>)> {
        let d = self.dim;
        let mut v = vec![
            ("embeddings.cls_token".to_string(), vec![1, 1, d]),
            (
                "embeddings.position_embeddings".to_string(),
                vec![1, self.tokens() + 1, d],
            ),
        ];
        v.extend(video::embedding_expected(d, self.tubelet, self.patch));
        v.extend(video::encoder_expected(
            self.depth,
            d,
            self.mlp,
            QkvNames::Separate,
        ));
        v.extend(video::norm_expected("layernorm", d));
        v
    }

    fn describe(&self) -> String {
        format!(
            "ViViT-B/{}x{} joint space-time, {} frames",
            self.patch, self.tubelet, self.frames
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
            Vivit::forward,
            preprocess,
            at,
        )
    }
}

pub struct Vivit {
    config: VivitConfig,
    embed: Tubelets,
    /// The class token plus its position embedding, `[D]`.
    cls_pos: Tensor,
    /// `[tokens, D]`.
    pos: Tensor,
    layers: video::Layers,
    norm: LayerNorm,
}

impl Vivit {
    /// The model without its CPU fast path (candle ops only, as on a GPU).
    pub fn without_fast_path(mut self) -> Self {
        self.layers = self.layers.without_fast_path();
        self
    }

    /// `[B, frames, 3, image, image]` → `[B, D]`.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.norm
            .forward(&self.layers.class_tokens(self.embedded(x)?)?)
    }

    /// What HF's model returns as `last_hidden_state`: every token after the final norm.
    pub fn last_hidden_state(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.norm.forward(&self.layers.forward(self.embedded(x)?)?)
    }

    /// `[B, frames, 3, image, image]` → `[B, 1 + tokens, D]`: the class token
    /// and the tubelets, with their positions, before the layers.
    fn embedded(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let c = &self.config;
        let b = video::check_clip(x, c.frames, c.image)?;
        let tokens = self.embed.forward(x)?.broadcast_add(&self.pos)?;
        let cls = self
            .cls_pos
            .reshape((1, 1, c.dim))?
            .broadcast_as((b, 1, c.dim))?;
        Tensor::cat(&[&cls, &tokens], 1)
    }
}
