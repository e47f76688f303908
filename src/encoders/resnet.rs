//! ResNet-18/34/50 in torchvision's layout (`conv1`, `bn1`, `layerL.B.convK`,
//! `bnK`, `downsample.0/1`, optional `fc`), output = global average pool (or
//! `fc` of it, for VIP). BatchNorm is folded into the convolutions at load.
//! On the CPU the forward pass runs on plain channels-last buffers
//! (fast_resnet.rs); `forward_candle` is the same network in candle ops.

use std::collections::BTreeMap;

use super::placement::{Place, Placement};
use candle_core::{DType, Device, Module, Tensor};
use serde::Serialize;

use super::fast_resnet::{FastBlock, FastConv, FastResNet};
use super::preprocess::Preprocess;
use super::{model_error, network, ops, Encoder, Family};

/// torchvision's BatchNorm epsilon.
const BN_EPS: f64 = 1e-5;

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ResNetConfig {
    /// Bottleneck blocks (ResNet-50) or basic blocks (ResNet-18/34).
    pub bottleneck: bool,
    pub blocks: [usize; 4],
    /// Output channels of the 7x7 stem.
    pub stem: usize,
    /// Inner widths of the four stages (the block output is 4x for bottlenecks).
    pub planes: [usize; 4],
    /// A final `fc` layer kept as part of the representation (VIP's 2048 → 1024).
    pub fc: Option<usize>,
}

impl ResNetConfig {
    pub const fn resnet18() -> Self {
        ResNetConfig {
            bottleneck: false,
            blocks: [2, 2, 2, 2],
            stem: 64,
            planes: [64, 128, 256, 512],
            fc: None,
        }
    }

    pub const fn resnet34() -> Self {
        ResNetConfig {
            blocks: [3, 4, 6, 3],
            ..Self::resnet18()
        }
    }

    pub const fn resnet50() -> Self {
        ResNetConfig {
            bottleneck: true,
            blocks: [3, 4, 6, 3],
            stem: 64,
            planes: [64, 128, 256, 512],
            fc: None,
        }
    }

    fn expansion(&self) -> usize {
        if self.bottleneck {
            4
        } else {
            1
        }
    }

    /// Channels of the average-pooled features.
    pub fn pooled_dim(&self) -> usize {
        self.planes[3] * self.expansion()
    }

    /// The convolutions as (name prefix, [out, in, k, k], stride, padding, bn name prefix).
    fn convs(&self) -> Vec<ConvSpec> {
        let mut v = vec![ConvSpec::new("conv1", "bn1", self.stem, 3, 7, 2, 3)];
        let mut inplanes = self.stem;
        for (stage, (&planes, &blocks)) in self.planes.iter().zip(&self.blocks).enumerate() {
            let out = planes * self.expansion();
            for b in 0..blocks {
                let p = format!("layer{}.{b}", stage + 1);
                let stride = if b == 0 && stage > 0 { 2 } else { 1 };
                let cin = if b == 0 { inplanes } else { out };
                if self.bottleneck {
                    // torchvision v1.5: the stride sits on the 3x3 convolution.
                    v.push(ConvSpec::new(
                        &format!("{p}.conv1"),
                        &format!("{p}.bn1"),
                        planes,
                        cin,
                        1,
                        1,
                        0,
                    ));
                    v.push(ConvSpec::new(
                        &format!("{p}.conv2"),
                        &format!("{p}.bn2"),
                        planes,
                        planes,
                        3,
                        stride,
                        1,
                    ));
                    v.push(ConvSpec::new(
                        &format!("{p}.conv3"),
                        &format!("{p}.bn3"),
                        out,
                        planes,
                        1,
                        1,
                        0,
                    ));
                } else {
                    v.push(ConvSpec::new(
                        &format!("{p}.conv1"),
                        &format!("{p}.bn1"),
                        planes,
                        cin,
                        3,
                        stride,
                        1,
                    ));
                    v.push(ConvSpec::new(
                        &format!("{p}.conv2"),
                        &format!("{p}.bn2"),
                        planes,
                        planes,
                        3,
                        1,
                        1,
                    ));
                }
                if b == 0 && (stride != 1 || cin != out) {
                    v.push(ConvSpec::new(
                        &format!("{p}.downsample.0"),
                        &format!("{p}.downsample.1"),
                        out,
                        cin,
                        1,
                        stride,
                        0,
                    ));
                }
            }
            inplanes = out;
        }
        v
    }
}

impl Family for ResNetConfig {
    fn feature_dim(&self) -> usize {
        self.fc.unwrap_or_else(|| self.pooled_dim())
    }

    /// Canonical (torchvision) names and shapes of the float tensors this model needs.
    fn expected(&self) -> Vec<(String, Vec<usize>)> {
        let mut names = Vec::new();
        for c in self.convs() {
            names.push((format!("{}.weight", c.conv), vec![c.out, c.cin, c.k, c.k]));
            for p in ["weight", "bias", "running_mean", "running_var"] {
                names.push((format!("{}.{p}", c.bn), vec![c.out]));
            }
        }
        if let Some(fc) = self.fc {
            names.push(("fc.weight".into(), vec![fc, self.pooled_dim()]));
            names.push(("fc.bias".into(), vec![fc]));
        }
        names
    }

    fn describe(&self) -> String {
        let per_block = if self.bottleneck { 3 } else { 2 };
        let depth = per_block * self.blocks.iter().sum::<usize>() + 2;
        match self.fc {
            Some(fc) => format!("ResNet-{depth} + fc {}→{fc}", self.pooled_dim()),
            None => format!("ResNet-{depth}"),
        }
    }

    fn output(&self) -> &'static str {
        if self.fc.is_some() {
            "fc(global average pool)"
        } else {
            "global average pool"
        }
    }

    fn encoder(
        &self,
        id: &str,
        tensors: &BTreeMap<String, Tensor>,
        preprocess: Option<&Preprocess>,
        at: &Placement,
    ) -> crate::Result<Box<dyn Encoder>> {
        let model =
            ResNet::new(self, tensors, at).map_err(|e| model_error(id, "building ResNet", e))?;
        network(id, preprocess, self.feature_dim(), at, move |x| {
            model.forward(x)
        })
    }

    fn seeded(&self, id: &str, seed: u64) -> crate::Result<BTreeMap<String, Tensor>> {
        seeded_init(self, seed).map_err(|e| model_error(id, "seeded init", e))
    }
}

#[derive(Clone, Debug)]
struct ConvSpec {
    conv: String,
    bn: String,
    out: usize,
    cin: usize,
    k: usize,
    stride: usize,
    padding: usize,
}

impl ConvSpec {
    fn new(
        conv: &str,
        bn: &str,
        out: usize,
        cin: usize,
        k: usize,
        stride: usize,
        padding: usize,
    ) -> Self {
        ConvSpec {
            conv: conv.into(),
            bn: bn.into(),
            out,
            cin,
            k,
            stride,
            padding,
        }
    }
}

/// A convolution with its BatchNorm folded in: `w * g / sqrt(v + eps)`, `b - m * g / sqrt(v + eps)`.
struct ConvBn {
    conv: ops::Conv2d,
    /// The same folded weights for the CPU fast path.
    fast: Option<FastConv>,
}

impl ConvBn {
    fn load(
        spec: &ConvSpec,
        w: &BTreeMap<String, Tensor>,
        at: &Placement,
    ) -> candle_core::Result<Self> {
        let get = |name: String| {
            w.get(&name)
                .cloned()
                .ok_or_else(|| candle_core::Error::Msg(format!("missing tensor {name}")))
        };
        let weight = get(format!("{}.weight", spec.conv))?.to_dtype(DType::F64)?;
        let gamma = get(format!("{}.weight", spec.bn))?.to_dtype(DType::F64)?;
        let beta = get(format!("{}.bias", spec.bn))?.to_dtype(DType::F64)?;
        let mean = get(format!("{}.running_mean", spec.bn))?.to_dtype(DType::F64)?;
        let var = get(format!("{}.running_var", spec.bn))?.to_dtype(DType::F64)?;
        // Folded in f64 so that folding adds no error beyond the final f32 rounding.
        let scale = (gamma / (var + BN_EPS)?.sqrt()?)?;
        let weight = weight.broadcast_mul(&scale.reshape((spec.out, 1, 1, 1))?)?;
        let bias = (beta - (mean * &scale)?)?;
        let (weight, bias) = (weight.to_dtype(DType::F32)?, bias.to_dtype(DType::F32)?);
        let fast = if at.fast_cpu() {
            Some(FastConv::new(
                &weight.flatten_all()?.to_vec1::<f32>()?,
                bias.to_vec1::<f32>()?,
                spec.cin,
                spec.k,
                spec.stride,
                spec.padding,
            ))
        } else {
            None
        };
        let conv = ops::Conv2d::new(weight, Some(bias), spec.stride, spec.padding, at)?;
        Ok(ConvBn { conv, fast })
    }
}

enum Block {
    Basic {
        conv1: ConvBn,
        conv2: ConvBn,
        downsample: Option<ConvBn>,
    },
    Bottleneck {
        conv1: ConvBn,
        conv2: ConvBn,
        conv3: ConvBn,
        downsample: Option<ConvBn>,
    },
}

impl Block {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            Block::Basic {
                conv1,
                conv2,
                downsample,
            } => {
                let identity = match downsample {
                    Some(d) => d.conv.forward(x, None, false)?,
                    None => x.clone(),
                };
                let h = conv1.conv.forward(x, None, true)?;
                conv2.conv.forward(&h, Some(&identity), true)
            }
            Block::Bottleneck {
                conv1,
                conv2,
                conv3,
                downsample,
            } => {
                let identity = match downsample {
                    Some(d) => d.conv.forward(x, None, false)?,
                    None => x.clone(),
                };
                let h = conv1.conv.forward(x, None, true)?;
                let h = conv2.conv.forward(&h, None, true)?;
                conv3.conv.forward(&h, Some(&identity), true)
            }
        }
    }
}

/// A torchvision-layout ResNet with folded BatchNorm.
pub struct ResNet {
    config: ResNetConfig,
    stem: ConvBn,
    blocks: Vec<Block>,
    fc: Option<candle_nn::Linear>,
    /// The same network on plain buffers, used on the CPU (fast_resnet.rs).
    fast: Option<FastResNet>,
}

impl ResNet {
    /// Builds the model from canonical-named tensors (already checked against `expected`).
    pub fn new(
        config: &ResNetConfig,
        w: &BTreeMap<String, Tensor>,
        at: &Placement,
    ) -> candle_core::Result<Self> {
        let specs = config.convs();
        let find = |name: &str| specs.iter().find(|s| s.conv == name);
        let load = |name: &str| -> candle_core::Result<ConvBn> {
            let spec = find(name)
                .ok_or_else(|| candle_core::Error::Msg(format!("no convolution {name}")))?;
            ConvBn::load(spec, w, at)
        };
        let stem = load("conv1")?;
        let mut blocks = Vec::new();
        for (stage, &n) in config.blocks.iter().enumerate() {
            for b in 0..n {
                let p = format!("layer{}.{b}", stage + 1);
                let ds_name = format!("{p}.downsample.0");
                let downsample = find(&ds_name).map(|_| load(&ds_name)).transpose()?;
                blocks.push(if config.bottleneck {
                    Block::Bottleneck {
                        conv1: load(&format!("{p}.conv1"))?,
                        conv2: load(&format!("{p}.conv2"))?,
                        conv3: load(&format!("{p}.conv3"))?,
                        downsample,
                    }
                } else {
                    Block::Basic {
                        conv1: load(&format!("{p}.conv1"))?,
                        conv2: load(&format!("{p}.conv2"))?,
                        downsample,
                    }
                });
            }
        }
        let fc = match config.fc {
            Some(_) => {
                let get = |n: &str| {
                    w.get(n)
                        .ok_or_else(|| candle_core::Error::Msg(format!("missing tensor {n}")))?
                        .place(at)
                };
                Some(candle_nn::Linear::new(
                    get("fc.weight")?,
                    Some(get("fc.bias")?),
                ))
            }
            None => None,
        };
        let mut resnet = ResNet {
            config: config.clone(),
            stem,
            blocks,
            fc,
            fast: None,
        };
        if at.fast_cpu() {
            resnet.fast = Some(resnet.fast_copy());
        }
        Ok(resnet)
    }

    /// Moves the fast-path weights of every convolution into one `FastResNet`.
    fn fast_copy(&mut self) -> FastResNet {
        let take = |c: &mut ConvBn| c.fast.take().expect("CPU convolution has fast weights");
        let blocks = self
            .blocks
            .iter_mut()
            .map(|b| match b {
                Block::Basic {
                    conv1,
                    conv2,
                    downsample,
                } => FastBlock {
                    conv1: take(conv1),
                    conv2: take(conv2),
                    conv3: None,
                    downsample: downsample.as_mut().map(take),
                },
                Block::Bottleneck {
                    conv1,
                    conv2,
                    conv3,
                    downsample,
                } => FastBlock {
                    conv1: take(conv1),
                    conv2: take(conv2),
                    conv3: Some(take(conv3)),
                    downsample: downsample.as_mut().map(take),
                },
            })
            .collect();
        FastResNet::new(take(&mut self.stem), blocks)
    }

    pub fn config(&self) -> &ResNetConfig {
        &self.config
    }

    /// `x`: [N, 3, H, W] normalised images → [N, feature_dim]; on the CPU through fast_resnet.rs.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let Some(fast) = &self.fast else {
            return self.forward_candle(x);
        };
        let (n, c, h, w) = x.dims4()?;
        if c != 3 {
            candle_core::bail!("expected [N, 3, H, W] input, got {:?}", x.dims());
        }
        let x = x.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        let pooled = fast.forward(&x, n, h, w);
        let pooled = Tensor::from_vec(pooled, (n, self.config.pooled_dim()), &Device::Cpu)?;
        match &self.fc {
            Some(fc) => fc.forward(&pooled),
            None => Ok(pooled),
        }
    }

    /// The same forward pass in candle ops (any device).
    pub fn forward_candle(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let h = self.stem.conv.forward(x, None, true)?;
        // Max pooling after a ReLU: zero padding equals torch's -inf padding.
        let mut h = ops::max_pool_3x3_s2_p1(&h)?;
        for block in &self.blocks {
            h = block.forward(&h)?;
        }
        let pooled = ops::global_avg_pool(&h)?;
        match &self.fc {
            Some(fc) => fc.forward(&pooled),
            None => Ok(pooled),
        }
    }

    /// Per-stage outputs' channel means, for debugging parity ([N, C] each), in candle ops.
    pub fn stage_means(&self, x: &Tensor) -> candle_core::Result<Vec<Tensor>> {
        let h = self.stem.conv.forward(x, None, true)?;
        let mut h = ops::max_pool_3x3_s2_p1(&h)?;
        let mut out = vec![ops::global_avg_pool(&h)?];
        let mut i = 0;
        for &n in &self.config.blocks {
            for _ in 0..n {
                h = self.blocks[i].forward(&h)?;
                i += 1;
            }
            out.push(ops::global_avg_pool(&h)?);
        }
        Ok(out)
    }
}

/// torchvision-style random init, seeded from the project's own RNG (candle's
/// CPU RNG can't be seeded): convolutions Kaiming-normal (fan_out, ReLU gain),
/// BatchNorm weight 1, bias 0, running mean 0, variance 1.
pub fn seeded_init(
    config: &ResNetConfig,
    seed: u64,
) -> candle_core::Result<BTreeMap<String, Tensor>> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut normal = move || {
        // Box–Muller; u1 in (0, 1] keeps the logarithm finite.
        let u1: f64 = 1.0 - rng.random::<f64>();
        let u2: f64 = rng.random::<f64>();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    };
    let mut w = BTreeMap::new();
    for (name, shape) in config.expected() {
        let n: usize = shape.iter().product();
        let values: Vec<f32> =
            if name.ends_with("running_var") || (shape.len() == 1 && name.ends_with(".weight")) {
                vec![1.0; n]
            } else if shape.len() == 1 {
                vec![0.0; n]
            } else {
                let fan_out = shape[0] * shape[2..].iter().product::<usize>();
                let std = (2.0 / fan_out as f64).sqrt();
                (0..n).map(|_| (normal() * std) as f32).collect()
            };
        w.insert(name, Tensor::from_vec(values, shape, &Device::Cpu)?);
    }
    Ok(w)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The CPU fast path against the candle-op path, on odd image sizes (so that
    /// every convolution and the pooling hit their padded borders).
    fn fast_matches_candle(config: ResNetConfig) {
        let w = seeded_init(&config, 7).unwrap();
        let model = ResNet::new(&config, &w, &Placement::cpu()).unwrap();
        let x = Tensor::randn(0f32, 1f32, (2, 3, 67, 61), &Device::Cpu).unwrap();
        let got: Vec<f32> = model
            .forward(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let want: Vec<f32> = model
            .forward_candle(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let err = got
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        let scale = want.iter().map(|b| b.abs()).fold(0f32, f32::max);
        assert!(scale > 0.0);
        assert!(err <= 1e-5 * scale, "max abs error {err}, scale {scale}");
    }

    #[test]
    fn fast_path_matches_candle_resnet18() {
        fast_matches_candle(ResNetConfig::resnet18());
    }

    #[test]
    fn fast_path_matches_candle_resnet50() {
        fast_matches_candle(ResNetConfig::resnet50());
    }
}
