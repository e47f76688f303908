//! CLIP's visual tower (ViT-B/16) with its 512-d projection, in OpenAI's layout
//! (`conv1`, `class_embedding`, `positional_embedding`, `ln_pre`,
//! `transformer.resblocks.i.{ln_1,attn.in_proj_*,attn.out_proj,ln_2,mlp.c_fc,mlp.c_proj}`,
//! `ln_post`, `proj`), without the `visual.` prefix; OpenCLIP saves the same
//! names. HF transformers' names are mapped to these by the checkpoint layer
//! (checkpoint::Rename::HfClip).
//! Output: `ln_post(x[:, 0]) @ proj`.

use std::collections::BTreeMap;

use super::placement::Placement;
use candle_core::Tensor;
use serde::Serialize;

use super::preprocess::Preprocess;
use super::vit::{get, Activation, Block, LayerNorm, Linear, Parts, VisionTransformer};
use super::{model_error, network, Encoder, Family};

/// CLIP's LayerNorm epsilon (torch's default).
const EPS: f64 = 1e-5;

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ClipConfig {
    pub image: usize,
    pub patch: usize,
    pub dim: usize,
    pub depth: usize,
    pub heads: usize,
    pub mlp: usize,
    pub proj_dim: usize,
    /// OpenAI's models use QuickGELU (x·σ(1.702x)); OpenCLIP's own ViT-B-16
    /// trainings (LAION-2B) use nn.GELU. The weights cannot tell them apart.
    pub quick_gelu: bool,
}

impl ClipConfig {
    /// OpenAI's ViT-B/16.
    pub const fn base16() -> Self {
        ClipConfig {
            image: 224,
            patch: 16,
            dim: 768,
            depth: 12,
            heads: 12,
            mlp: 3072,
            proj_dim: 512,
            quick_gelu: true,
        }
    }

    /// OpenCLIP's `ViT-B-16` (model_configs/ViT-B-16.json: no quick_gelu).
    pub const fn openclip_base16() -> Self {
        ClipConfig {
            quick_gelu: false,
            ..Self::base16()
        }
    }

    fn tokens(&self) -> usize {
        let g = self.image / self.patch;
        g * g + 1
    }

    pub fn build(
        &self,
        w: &BTreeMap<String, Tensor>,
        at: &Placement,
    ) -> candle_core::Result<VisionTransformer> {
        let get = |n: &str| get(w, n);
        let mut blocks = Vec::with_capacity(self.depth);
        for i in 0..self.depth {
            let b = |n: &str| get(&format!("transformer.resblocks.{i}.{n}"));
            blocks.push(Block {
                norm1: LayerNorm::new(b("ln_1.weight")?, b("ln_1.bias")?, EPS, at)?,
                qkv: Linear::new(b("attn.in_proj_weight")?, Some(b("attn.in_proj_bias")?), at)?,
                proj: Linear::new(
                    b("attn.out_proj.weight")?,
                    Some(b("attn.out_proj.bias")?),
                    at,
                )?,
                ls1: None,
                norm2: LayerNorm::new(b("ln_2.weight")?, b("ln_2.bias")?, EPS, at)?,
                fc1: Linear::new(b("mlp.c_fc.weight")?, Some(b("mlp.c_fc.bias")?), at)?,
                fc2: Linear::new(b("mlp.c_proj.weight")?, Some(b("mlp.c_proj.bias")?), at)?,
                ls2: None,
            });
        }
        VisionTransformer::new(
            Parts {
                patch: self.patch,
                image: self.image,
                heads: self.heads,
                patch_weight: get("conv1.weight")?,
                patch_bias: None,
                cls: get("class_embedding")?,
                pos: get("positional_embedding")?,
                pre_norm: Some(LayerNorm::new(
                    get("ln_pre.weight")?,
                    get("ln_pre.bias")?,
                    EPS,
                    at,
                )?),
                blocks,
                norm: LayerNorm::new(get("ln_post.weight")?, get("ln_post.bias")?, EPS, at)?,
                proj: Some(get("proj")?),
                act: if self.quick_gelu {
                    Activation::QuickGelu
                } else {
                    Activation::Gelu
                },
            },
            at,
        )
    }
}

impl Family for ClipConfig {
    fn feature_dim(&self) -> usize {
        self.proj_dim
    }

    fn expected(&self) -> Vec<(String, Vec<usize>)> {
        let (d, m, p) = (self.dim, self.mlp, self.patch);
        let mut v = vec![
            ("conv1.weight".to_string(), vec![d, 3, p, p]),
            ("class_embedding".to_string(), vec![d]),
            ("positional_embedding".to_string(), vec![self.tokens(), d]),
            ("ln_pre.weight".to_string(), vec![d]),
            ("ln_pre.bias".to_string(), vec![d]),
        ];
        for i in 0..self.depth {
            let b = format!("transformer.resblocks.{i}");
            let mut add = |n: &str, s: Vec<usize>| v.push((format!("{b}.{n}"), s));
            add("ln_1.weight", vec![d]);
            add("ln_1.bias", vec![d]);
            add("attn.in_proj_weight", vec![3 * d, d]);
            add("attn.in_proj_bias", vec![3 * d]);
            add("attn.out_proj.weight", vec![d, d]);
            add("attn.out_proj.bias", vec![d]);
            add("ln_2.weight", vec![d]);
            add("ln_2.bias", vec![d]);
            add("mlp.c_fc.weight", vec![m, d]);
            add("mlp.c_fc.bias", vec![m]);
            add("mlp.c_proj.weight", vec![d, m]);
            add("mlp.c_proj.bias", vec![d]);
        }
        v.push(("ln_post.weight".to_string(), vec![d]));
        v.push(("ln_post.bias".to_string(), vec![d]));
        v.push(("proj".to_string(), vec![d, self.proj_dim]));
        v
    }

    fn describe(&self) -> String {
        let act = if self.quick_gelu { "QuickGELU" } else { "GELU" };
        format!("CLIP ViT-B/{} ({act}) + proj {}", self.patch, self.proj_dim)
    }

    fn output(&self) -> &'static str {
        "ln_post(class token) @ proj"
    }

    fn encoder(
        &self,
        id: &str,
        tensors: &BTreeMap<String, Tensor>,
        preprocess: Option<&Preprocess>,
        at: &Placement,
    ) -> crate::Result<Box<dyn Encoder>> {
        let model = self
            .build(tensors, at)
            .map_err(|e| model_error(id, "building CLIP", e))?;
        network(id, preprocess, self.proj_dim, at, move |x| model.forward(x))
    }
}
