//! Vision transformers in timm's layout (`patch_embed.proj`, `cls_token`,
//! `pos_embed`, `blocks.i.{norm1,attn.qkv,attn.proj,ls1,norm2,mlp.fc1,mlp.fc2,ls2}`,
//! `norm`): ViT-B/16 for MAE, VC-1, DINO, iBOT and supervised timm weights,
//! ViT-B/14 with LayerScale for DINOv2. The representation is the CLS token
//! after the final norm. The transformer core is shared with CLIP (clip.rs).

use std::collections::BTreeMap;

use super::placement::{Place, Placement};
use candle_core::{Device, IndexOp, Tensor};
use serde::Serialize;

use super::preprocess::{antialias_taps, Interpolation, Preprocess};
use super::{model_error, network, Encoder, Family};

/// How a checkpoint's position embedding is brought to the model's grid.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PosResize {
    /// The checkpoint's grid must equal the model's.
    None,
    /// DINOv2's hub model (`interpolate_pos_encoding`): bicubic (a = -0.75),
    /// scale factor (grid + 0.1) / M, no antialiasing, at every forward.
    Dinov2Hub,
    /// timm's `resample_abs_pos_embed` at load: bicubic to the new size, antialiased.
    Timm,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct VitConfig {
    pub image: usize,
    pub patch: usize,
    pub dim: usize,
    pub depth: usize,
    pub heads: usize,
    pub mlp: usize,
    pub layer_scale: bool,
    pub eps: f64,
    /// Grid side of the checkpoint's position embedding (37 for DINOv2's 518-px one).
    pub pos_grid: usize,
    pub pos_resize: PosResize,
}

impl VitConfig {
    /// ViT-B/16 at 224 (timm `vit_base_patch16_224`, MAE/DINO/iBOT `vit_base`).
    pub const fn base16() -> Self {
        VitConfig {
            image: 224,
            patch: 16,
            dim: 768,
            depth: 12,
            heads: 12,
            mlp: 3072,
            layer_scale: false,
            eps: 1e-6,
            pos_grid: 14,
            pos_resize: PosResize::None,
        }
    }

    /// DINOv2 ViT-B/14 run at 224 (16 x 16 patches) from its 518-px checkpoint.
    pub const fn dinov2_base14() -> Self {
        VitConfig {
            patch: 14,
            layer_scale: true,
            pos_grid: 37,
            pos_resize: PosResize::Dinov2Hub,
            ..Self::base16()
        }
    }

    pub fn grid(&self) -> usize {
        self.image / self.patch
    }

    /// Builds the model from canonical (timm) tensors.
    pub fn build(
        &self,
        w: &BTreeMap<String, Tensor>,
        at: &Placement,
    ) -> candle_core::Result<VisionTransformer> {
        let get = |n: &str| get(w, n);
        let grid = self.grid();
        let pos = get("pos_embed")?;
        let pos = if self.pos_grid == grid {
            pos
        } else {
            match self.pos_resize {
                PosResize::None => candle_core::bail!(
                    "pos_embed is for a {0}x{0} grid, the model has {1}x{1}, and no resize is configured",
                    self.pos_grid,
                    grid
                ),
                PosResize::Dinov2Hub => resize_pos_embed_dinov2(&pos, grid)?,
                PosResize::Timm => resize_pos_embed_timm(&pos, grid)?,
            }
        };
        let mut blocks = Vec::with_capacity(self.depth);
        for i in 0..self.depth {
            let b = |n: &str| get(&format!("blocks.{i}.{n}"));
            blocks.push(Block {
                norm1: LayerNorm::new(b("norm1.weight")?, b("norm1.bias")?, self.eps, at)?,
                qkv: Linear::new(b("attn.qkv.weight")?, Some(b("attn.qkv.bias")?), at)?,
                proj: Linear::new(b("attn.proj.weight")?, Some(b("attn.proj.bias")?), at)?,
                ls1: if self.layer_scale {
                    Some(b("ls1.gamma")?.place(at)?)
                } else {
                    None
                },
                norm2: LayerNorm::new(b("norm2.weight")?, b("norm2.bias")?, self.eps, at)?,
                fc1: Linear::new(b("mlp.fc1.weight")?, Some(b("mlp.fc1.bias")?), at)?,
                fc2: Linear::new(b("mlp.fc2.weight")?, Some(b("mlp.fc2.bias")?), at)?,
                ls2: if self.layer_scale {
                    Some(b("ls2.gamma")?.place(at)?)
                } else {
                    None
                },
            });
        }
        VisionTransformer::new(
            Parts {
                patch: self.patch,
                image: self.image,
                heads: self.heads,
                patch_weight: get("patch_embed.proj.weight")?,
                patch_bias: Some(get("patch_embed.proj.bias")?),
                cls: get("cls_token")?.reshape(self.dim)?,
                pos: pos.reshape((grid * grid + 1, self.dim))?,
                pre_norm: None,
                blocks,
                norm: LayerNorm::new(get("norm.weight")?, get("norm.bias")?, self.eps, at)?,
                proj: None,
                act: Activation::Gelu,
            },
            at,
        )
    }
}

impl Family for VitConfig {
    fn feature_dim(&self) -> usize {
        self.dim
    }

    fn expected(&self) -> Vec<(String, Vec<usize>)> {
        let (d, m, p) = (self.dim, self.mlp, self.patch);
        let mut v = vec![
            ("cls_token".to_string(), vec![1, 1, d]),
            (
                "pos_embed".to_string(),
                vec![1, self.pos_grid * self.pos_grid + 1, d],
            ),
            ("patch_embed.proj.weight".to_string(), vec![d, 3, p, p]),
            ("patch_embed.proj.bias".to_string(), vec![d]),
        ];
        for i in 0..self.depth {
            let b = format!("blocks.{i}");
            let mut add = |n: &str, s: Vec<usize>| v.push((format!("{b}.{n}"), s));
            add("norm1.weight", vec![d]);
            add("norm1.bias", vec![d]);
            add("attn.qkv.weight", vec![3 * d, d]);
            add("attn.qkv.bias", vec![3 * d]);
            add("attn.proj.weight", vec![d, d]);
            add("attn.proj.bias", vec![d]);
            add("norm2.weight", vec![d]);
            add("norm2.bias", vec![d]);
            add("mlp.fc1.weight", vec![m, d]);
            add("mlp.fc1.bias", vec![m]);
            add("mlp.fc2.weight", vec![d, m]);
            add("mlp.fc2.bias", vec![d]);
            if self.layer_scale {
                add("ls1.gamma", vec![d]);
                add("ls2.gamma", vec![d]);
            }
        }
        v.push(("norm.weight".to_string(), vec![d]));
        v.push(("norm.bias".to_string(), vec![d]));
        v
    }

    fn describe(&self) -> String {
        let layer_scale = if self.layer_scale { " LayerScale" } else { "" };
        format!("ViT-B/{}{layer_scale}", self.patch)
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
        let model = self
            .build(tensors, at)
            .map_err(|e| model_error(id, "building ViT", e))?;
        network(id, preprocess, self.dim, at, move |x| model.forward(x))
    }
}

pub(crate) fn get(w: &BTreeMap<String, Tensor>, name: &str) -> candle_core::Result<Tensor> {
    w.get(name)
        .cloned()
        .ok_or_else(|| candle_core::Error::Msg(format!("missing tensor {name}")))
}

/// DINOv2 hub's resize: [1, 1 + M², D] → [1, 1 + grid², D], torch's bicubic
/// (a = -0.75, clamped borders, align_corners=False) at scale (grid + 0.1) / M.
pub fn resize_pos_embed_dinov2(pos: &Tensor, grid: usize) -> candle_core::Result<Tensor> {
    let (_, tokens, dim) = pos.dims3()?;
    let m = ((tokens - 1) as f64).sqrt() as usize;
    // torch turns the scale factor into a source step of 1 / scale_factor.
    let step = 1.0 / ((grid as f64 + 0.1) / m as f64);
    let taps: Vec<[(usize, f64); 4]> = (0..grid).map(|o| cubic_taps(o, step, m)).collect();
    resize_separable(pos, m, grid, dim, |o| taps[o].to_vec())
}

/// timm's `resample_abs_pos_embed`: bicubic to the new grid with antialiasing
/// (PIL's a = -0.5 filter widened by the scale when shrinking).
pub fn resize_pos_embed_timm(pos: &Tensor, grid: usize) -> candle_core::Result<Tensor> {
    let (_, tokens, dim) = pos.dims3()?;
    let m = ((tokens - 1) as f64).sqrt() as usize;
    let taps = antialias_taps(m, grid, Interpolation::Bicubic);
    resize_separable(pos, m, grid, dim, |o| {
        taps[o]
            .weights
            .iter()
            .enumerate()
            .map(|(i, &w)| (taps[o].start + i, w))
            .collect()
    })
}

fn cubic_taps(out: usize, step: f64, size: usize) -> [(usize, f64); 4] {
    const A: f64 = -0.75;
    let real = step * (out as f64 + 0.5) - 0.5;
    let base = real.floor();
    let t = real - base;
    let c1 = |x: f64| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let c2 = |x: f64| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
    let w = [c2(t + 1.0), c1(t), c1(1.0 - t), c2(2.0 - t)];
    let clamp = |i: f64| i.clamp(0.0, (size - 1) as f64) as usize;
    [
        (clamp(base - 1.0), w[0]),
        (clamp(base), w[1]),
        (clamp(base + 1.0), w[2]),
        (clamp(base + 2.0), w[3]),
    ]
}

/// Separable 2-D resampling of the patch part of a position embedding; the
/// class token's embedding is kept. Weights in f64, result in f32.
fn resize_separable(
    pos: &Tensor,
    m: usize,
    grid: usize,
    dim: usize,
    taps: impl Fn(usize) -> Vec<(usize, f64)>,
) -> candle_core::Result<Tensor> {
    let device = pos.device().clone();
    let data: Vec<f32> = pos.to_device(&Device::Cpu)?.flatten_all()?.to_vec1()?;
    let at = |y: usize, x: usize, c: usize| f64::from(data[(1 + y * m + x) * dim + c]);
    let mut out = vec![0f32; (1 + grid * grid) * dim];
    out[..dim].copy_from_slice(&data[..dim]);
    let t: Vec<Vec<(usize, f64)>> = (0..grid).map(&taps).collect();
    for oy in 0..grid {
        for ox in 0..grid {
            for c in 0..dim {
                let mut acc = 0.0;
                for &(iy, wy) in &t[oy] {
                    let mut row = 0.0;
                    for &(ix, wx) in &t[ox] {
                        row += wx * at(iy, ix, c);
                    }
                    acc += wy * row;
                }
                out[(1 + oy * grid + ox) * dim + c] = acc as f32;
            }
        }
    }
    Tensor::from_vec(out, (1, 1 + grid * grid, dim), &device)
}

// ---------------------------------------------------------------- the shared transformer

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Activation {
    /// nn.GELU (erf).
    Gelu,
    /// GELU's tanh approximation (HF's `gelu_fast`, ViViT).
    GeluTanh,
    /// CLIP's x * sigmoid(1.702 x).
    QuickGelu,
}

pub(crate) struct Linear {
    /// [in, out], transposed once at load so the forward matmul reads it row-major.
    weight_t: Tensor,
    bias: Option<Tensor>,
}

impl Linear {
    pub fn new(weight: Tensor, bias: Option<Tensor>, at: &Placement) -> candle_core::Result<Self> {
        Ok(Linear {
            weight_t: weight.t()?.contiguous()?.place(at)?,
            bias: bias.map(|b| b.place(at)).transpose()?,
        })
    }

    /// [.., in] → [.., out].
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let dims = x.dims().to_vec();
        let rows: usize = dims[..dims.len() - 1].iter().product();
        let y = x
            .reshape((rows, dims[dims.len() - 1]))?
            .matmul(&self.weight_t)?;
        let y = match &self.bias {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        };
        let mut out_dims = dims;
        let last = out_dims.len() - 1;
        out_dims[last] = self.weight_t.dim(1)?;
        y.reshape(out_dims)
    }
}

pub(crate) struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f32,
}

impl LayerNorm {
    pub fn new(
        weight: Tensor,
        bias: Tensor,
        eps: f64,
        at: &Placement,
    ) -> candle_core::Result<Self> {
        Ok(LayerNorm {
            weight: weight.place(at)?,
            bias: bias.place(at)?,
            eps: eps as f32,
        })
    }

    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        candle_nn::ops::layer_norm(&x.contiguous()?, &self.weight, &self.bias, self.eps)
    }
}

pub(crate) struct Block {
    pub norm1: LayerNorm,
    pub qkv: Linear,
    pub proj: Linear,
    pub ls1: Option<Tensor>,
    pub norm2: LayerNorm,
    pub fc1: Linear,
    pub fc2: Linear,
    pub ls2: Option<Tensor>,
}

/// What a transformer is made of, whatever the checkpoint's names.
pub(crate) struct Parts {
    pub patch: usize,
    pub image: usize,
    pub heads: usize,
    /// Conv weight [D, 3, p, p].
    pub patch_weight: Tensor,
    pub patch_bias: Option<Tensor>,
    /// [D].
    pub cls: Tensor,
    /// [1 + grid², D].
    pub pos: Tensor,
    pub pre_norm: Option<LayerNorm>,
    pub blocks: Vec<Block>,
    pub norm: LayerNorm,
    /// [D, P]: CLIP's projection of the normed class token.
    pub proj: Option<Tensor>,
    pub act: Activation,
}

/// A pre-norm ViT whose output is the class token after the final norm
/// (then projected, for CLIP).
pub struct VisionTransformer {
    patch: usize,
    image: usize,
    dim: usize,
    heads: usize,
    patch_embed: Linear,
    cls_pos: Tensor,
    pos: Tensor,
    pre_norm: Option<LayerNorm>,
    blocks: Vec<Block>,
    norm: LayerNorm,
    proj: Option<Tensor>,
    act: Activation,
    /// The same network on plain buffers, used on the CPU (fast_vit.rs).
    fast: Option<super::fast_vit::FastVit>,
}

fn host(t: &Tensor) -> candle_core::Result<Vec<f32>> {
    t.flatten_all()?.to_vec1()
}

impl Linear {
    pub(crate) fn fast(&self) -> candle_core::Result<super::fast_vit::Dense> {
        let (inp, out) = self.weight_t.dims2()?;
        Ok(super::fast_vit::Dense {
            weight_t: host(&self.weight_t)?,
            bias: self.bias.as_ref().map(host).transpose()?,
            inp,
            out,
        })
    }
}

impl LayerNorm {
    pub(crate) fn fast(&self) -> candle_core::Result<super::fast_vit::Norm> {
        Ok(super::fast_vit::Norm {
            weight: host(&self.weight)?,
            bias: host(&self.bias)?,
            eps: self.eps,
        })
    }
}

impl VisionTransformer {
    fn fast_copy(&self) -> candle_core::Result<super::fast_vit::FastVit> {
        use super::fast_vit::{Dense, FastVit};
        let blocks = self
            .blocks
            .iter()
            .map(Block::fast)
            .collect::<candle_core::Result<Vec<_>>>()?;
        let proj = match &self.proj {
            Some(p) => {
                let (inp, out) = p.dims2()?;
                Some(Dense {
                    weight_t: host(p)?,
                    bias: None,
                    inp,
                    out,
                })
            }
            None => None,
        };
        Ok(FastVit {
            patch: self.patch,
            image: self.image,
            dim: self.dim,
            heads: self.heads,
            patch_embed: self.patch_embed.fast()?,
            cls_pos: host(&self.cls_pos)?,
            pos: host(&self.pos)?,
            pre_norm: self.pre_norm.as_ref().map(LayerNorm::fast).transpose()?,
            blocks,
            norm: self.norm.fast()?,
            proj,
            act: self.act,
        })
    }

    pub(crate) fn new(p: Parts, at: &Placement) -> candle_core::Result<Self> {
        let dim = p.patch_weight.dim(0)?;
        // The patch convolution is a matmul over flattened (c, y, x) patches.
        let patch_embed = Linear::new(
            p.patch_weight.reshape((dim, 3 * p.patch * p.patch))?,
            p.patch_bias,
            at,
        )?;
        let pos = p.pos.place(at)?;
        // The class token's position embedding is a constant: add it once.
        let cls_pos = (p.cls.place(at)? + pos.i(0)?)?.reshape((1, 1, dim))?;
        let patch_pos = pos
            .narrow(0, 1, pos.dim(0)? - 1)?
            .unsqueeze(0)?
            .contiguous()?;
        let mut vit = VisionTransformer {
            patch: p.patch,
            image: p.image,
            dim,
            heads: p.heads,
            patch_embed,
            cls_pos,
            pos: patch_pos,
            pre_norm: p.pre_norm,
            blocks: p.blocks,
            norm: p.norm,
            proj: p.proj.map(|t| t.place(at)).transpose()?,
            act: p.act,
            fast: None,
        };
        if at.fast_cpu() {
            vit.fast = Some(vit.fast_copy()?);
        }
        Ok(vit)
    }

    pub fn output_dim(&self) -> candle_core::Result<usize> {
        match &self.proj {
            Some(p) => p.dim(1),
            None => Ok(self.dim),
        }
    }

    /// [N, 3, image, image] → [N, 1 + grid², D] tokens after the blocks (before the final norm).
    pub fn tokens(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let (n, c, h, w) = x.dims4()?;
        if c != 3 || h != self.image || w != self.image {
            candle_core::bail!(
                "expected [N, 3, {0}, {0}] input, got {1:?}",
                self.image,
                x.dims()
            );
        }
        let p = self.patch;
        let g = self.image / p;
        let patches = x
            .reshape((n, 3, g, p, g, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .contiguous()?
            .reshape((n, g * g, 3 * p * p))?;
        let t = self
            .patch_embed
            .forward(&patches)?
            .broadcast_add(&self.pos)?;
        let cls = self.cls_pos.broadcast_as((n, 1, self.dim))?;
        let mut t = Tensor::cat(&[&cls, &t], 1)?;
        if let Some(norm) = &self.pre_norm {
            t = norm.forward(&t)?;
        }
        for block in &self.blocks {
            t = block.forward(&t, self.heads, self.act)?;
        }
        Ok(t)
    }

    /// [N, 3, image, image] → [N, output_dim]; on the CPU through fast_vit.rs.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let Some(fast) = &self.fast else {
            return self.forward_candle(x);
        };
        let (n, c, h, w) = x.dims4()?;
        if c != 3 || h != self.image || w != self.image {
            candle_core::bail!(
                "expected [N, 3, {0}, {0}] input, got {1:?}",
                self.image,
                x.dims()
            );
        }
        let out = fast.forward(&host(x)?, n);
        Tensor::from_vec(out, (n, self.output_dim()?), x.device())
    }

    /// The same forward pass in candle ops (any device).
    pub fn forward_candle(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let t = self.tokens(x)?;
        let cls = self.norm.forward(&t.i((.., 0))?)?;
        match &self.proj {
            Some(p) => cls.matmul(p),
            None => Ok(cls),
        }
    }
}

impl Block {
    /// The block on plain buffers, for the CPU fast path (fast_vit.rs).
    pub(crate) fn fast(&self) -> candle_core::Result<super::fast_vit::FastBlock> {
        Ok(super::fast_vit::FastBlock {
            norm1: self.norm1.fast()?,
            qkv: self.qkv.fast()?,
            proj: self.proj.fast()?,
            ls1: self.ls1.as_ref().map(host).transpose()?,
            norm2: self.norm2.fast()?,
            fc1: self.fc1.fast()?,
            fc2: self.fc2.fast()?,
            ls2: self.ls2.as_ref().map(host).transpose()?,
        })
    }

    /// One pre-norm transformer block on `[N, T, D]` tokens.
    pub(crate) fn forward(
        &self,
        x: &Tensor,
        heads: usize,
        act: Activation,
    ) -> candle_core::Result<Tensor> {
        let a = attention(&self.qkv, &self.proj, &self.norm1.forward(x)?, heads)?;
        let a = match &self.ls1 {
            Some(g) => a.broadcast_mul(g)?,
            None => a,
        };
        let x = (x + a)?;
        let m = mlp(&self.fc1, &self.fc2, &self.norm2.forward(&x)?, act)?;
        let m = match &self.ls2 {
            Some(g) => m.broadcast_mul(g)?,
            None => m,
        };
        x + m
    }
}

/// `fc2(act(fc1(x)))`.
pub(crate) fn mlp(
    fc1: &Linear,
    fc2: &Linear,
    x: &Tensor,
    act: Activation,
) -> candle_core::Result<Tensor> {
    let h = fc1.forward(x)?;
    let h = match act {
        Activation::Gelu => h.gelu_erf()?,
        // candle's `gelu` is the tanh approximation (HF's gelu_fast / gelu_new).
        Activation::GeluTanh => h.gelu()?,
        Activation::QuickGelu => (&h * candle_nn::ops::sigmoid(&(&h * 1.702)?)?)?,
    };
    fc2.forward(&h)
}

/// Multi-head self-attention over each of the `N` sequences of `[N, T, D]`
/// tokens: `qkv` projects to queries, keys and values side by side, `proj` mixes the heads.
pub(crate) fn attention(
    qkv: &Linear,
    proj: &Linear,
    x: &Tensor,
    heads: usize,
) -> candle_core::Result<Tensor> {
    let (n, t, d) = x.dims3()?;
    let hd = d / heads;
    let qkv = qkv
        .forward(x)?
        .reshape((n, t, 3, heads, hd))?
        .permute((2, 0, 3, 1, 4))?;
    let q = qkv.i(0)?.contiguous()?;
    let k = qkv.i(1)?.contiguous()?;
    let v = qkv.i(2)?.contiguous()?;
    let scores = (q.matmul(&k.t()?)? * (hd as f64).powf(-0.5))?;
    let weights = candle_nn::ops::softmax_last_dim(&scores)?;
    let out = weights.matmul(&v)?.transpose(1, 2)?.reshape((n, t, d))?;
    proj.forward(&out)
}
