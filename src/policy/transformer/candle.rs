//! The causal transformer of `transformer.rs` built from candle ops and
//! trained with candle's autograd and `AdamW` (weight decay 0: Adam as PyTorch
//! computes it), on any candle device: the GPU path of `pvrkit train --policy
//! ct --device cuda` (and `candle-cpu`). The CPU fast path is
//! `transformer_fused.rs`; the tests hold both to PyTorch's fixture and to
//! each other.

use candle_core::{Device, Module, Tensor, Var, D};
use candle_nn::{Linear, Optimizer};

use super::config::{check_windows, DropoutDraws, TransformerConfig};
use super::network::CausalTransformer;
use crate::kernels::LAYER_NORM_EPS;
use crate::policy::training::{Batch, Learner};
use crate::{Error, Result};

/// An additive attention bias that no real score overcomes (exp underflows to 0).
const MASKED: f32 = -1e9;

/// The forward pass shared by acting and training: `x` is `samples × context ×
/// input_dim`, `bias` the additive attention mask (`samples × 1 × context ×
/// context`); returns `samples × context × (chunk · action_dim)`. `dropout`:
/// a mask for each residual branch (`samples · context × width`, training only).
///
/// Every linear layer runs on all `samples · context` rows at once (one large
/// matmul, not one per window), and the input LayerNorm's affine part is folded
/// into the embedding — `W (γ ⊙ x̂ + β) + b = (W ⊙ γ) x̂ + (W β + b)` — so that
/// autograd never forms the gradient of the (frozen, 2116-wide) input: the
/// largest matmul of the backward pass. Both are the same function up to rounding.
fn forward(
    config: &TransformerConfig,
    p: &dyn Fn(&str) -> candle_core::Result<Tensor>,
    x: &Tensor,
    bias: &Tensor,
    dropout: Option<(&Tensor, &Tensor)>,
) -> candle_core::Result<Tensor> {
    let linear = |name: &str, h: &Tensor| -> candle_core::Result<Tensor> {
        Linear::new(
            p(&format!("{name}.weight"))?,
            Some(p(&format!("{name}.bias"))?),
        )
        .forward(h)
    };
    let norm = |name: &str, h: &Tensor| {
        // Not candle_nn::LayerNorm: its fused op has no backward pass.
        candle_nn::ops::layer_norm_slow(
            h,
            &p(&format!("{name}.weight"))?,
            &p(&format!("{name}.bias"))?,
            LAYER_NORM_EPS,
        )
    };
    let (samples, window, d) = x.dims3()?;
    let rows = samples * window;
    let (e, heads) = (config.shape.width, config.shape.heads);
    let head_dim = e / heads;

    let standardised = standardise(&x.reshape((rows, d))?)?;
    let (gamma, beta, weight) = (
        p("input_norm.weight")?,
        p("input_norm.bias")?,
        p("embed.weight")?,
    );
    let folded_weight = weight.broadcast_mul(&gamma.unsqueeze(0)?)?;
    let folded_bias = (weight.matmul(&beta.unsqueeze(1)?)?.squeeze(1)? + p("embed.bias")?)?;
    let tokens = Linear::new(folded_weight, Some(folded_bias))
        .forward(&standardised)?
        .reshape((samples, window, e))?
        .broadcast_add(&p("position")?)?
        .reshape((rows, e))?;

    // Causal self-attention, heads split as PyTorch's MultiheadAttention splits them.
    let qkv = Linear::new(
        p("block.self_attn.in_proj_weight")?,
        Some(p("block.self_attn.in_proj_bias")?),
    )
    .forward(&norm("block.norm1", &tokens)?)?;
    let split = |part: usize| {
        qkv.narrow(1, part * e, e)?
            .reshape((samples, window, heads, head_dim))?
            .transpose(1, 2)?
            .contiguous()
    };
    let (q, k, v) = (split(0)?, split(1)?, split(2)?);
    let scores = (q.matmul(&k.t()?.contiguous()?)? / (head_dim as f64).sqrt())?;
    let weights = candle_nn::ops::softmax(&scores.broadcast_add(bias)?, D::Minus1)?;
    let attended = weights
        .matmul(&v)?
        .transpose(1, 2)?
        .contiguous()?
        .reshape((rows, e))?;
    let mut branch = linear("block.self_attn.out_proj", &attended)?;
    if let Some((mask, _)) = dropout {
        branch = branch.mul(mask)?;
    }
    let h = (tokens + branch)?;

    let hidden = linear("block.linear1", &norm("block.norm2", &h)?)?.gelu_erf()?;
    let mut branch = linear("block.linear2", &hidden)?;
    if let Some((_, mask)) = dropout {
        branch = branch.mul(mask)?;
    }
    let h = (h + branch)?;
    linear("head", &norm("final_norm", &h)?)?.tanh()?.reshape((
        samples,
        window,
        config.head_outputs(),
    ))
}

/// Each row minus its mean over its biased standard deviation (ε = 1e-5): a
/// LayerNorm without its affine part.
fn standardise(x: &Tensor) -> candle_core::Result<Tensor> {
    let centred = x.broadcast_sub(&x.mean_keepdim(D::Minus1)?)?;
    let variance = centred.sqr()?.mean_keepdim(D::Minus1)?;
    centred.broadcast_div(&(variance + f64::from(LAYER_NORM_EPS))?.sqrt()?)
}

fn windows_tensor(
    config: &TransformerConfig,
    inputs: &[f32],
    samples: usize,
    device: &Device,
) -> candle_core::Result<Tensor> {
    Tensor::from_slice(
        inputs,
        (samples, config.shape.context, config.input_dim),
        device,
    )
}

/// `samples × 1 × w × w`: 0 where query q may attend key k (k ≤ q and k a
/// real step, or k = q), [`MASKED`] elsewhere.
fn attention_bias(
    mask: &[f32],
    samples: usize,
    w: usize,
    device: &Device,
) -> candle_core::Result<Tensor> {
    let mut bias = vec![MASKED; samples * w * w];
    for s in 0..samples {
        for q in 0..w {
            for k in 0..=q {
                if k == q || mask[s * w + k] > 0.0 {
                    bias[(s * w + q) * w + k] = 0.0;
                }
            }
        }
    }
    Tensor::from_vec(bias, (samples, 1, w, w), device)
}

/// A transformer being trained with candle on `device`.
pub struct CandleTransformer {
    config: TransformerConfig,
    device: Device,
    parameters: Vec<(String, Var)>,
    optimiser: candle_nn::AdamW,
    dropout: DropoutDraws,
}

impl CandleTransformer {
    /// `initial`'s parameters on `device`, with Adam (β 0.9/0.999, ε 1e-8) at `lr`.
    pub fn new(initial: &CausalTransformer, lr: f32, seed: u64, device: &Device) -> Result<Self> {
        let parameters = initial
            .parameter_values()
            .into_iter()
            .map(|(name, shape, values)| {
                let var = Var::from_tensor(&Tensor::from_vec(values, shape, device)?)?;
                Ok((name, var))
            })
            .collect::<candle_core::Result<Vec<_>>>()
            .map_err(|e| model_error("copying the parameters to the device", e))?;
        let vars = parameters.iter().map(|(_, v)| v.clone()).collect();
        let optimiser = crate::policy::candle_mlp::adam(vars, lr)
            .map_err(|e| model_error("creating Adam", e))?;
        Ok(CandleTransformer {
            config: *initial.config(),
            device: device.clone(),
            parameters,
            optimiser,
            dropout: DropoutDraws::new(initial.config().shape.dropout, seed),
        })
    }

    /// One Adam step on windows (`samples × context` steps of inputs, their
    /// chunk targets as [`chunk_targets`] lays them out, and the step mask);
    /// the masked loss before the update.
    pub fn step_on(&mut self, inputs: &[f32], targets: &[f32], mask: &[f32]) -> Result<f32> {
        let samples = check_windows(&self.config, inputs, targets, mask)?;
        let (w, c, a) = (
            self.config.shape.context,
            self.config.shape.chunk,
            self.config.action_dim,
        );
        let branch_shape = (samples * w, self.config.shape.width);
        let dropout = self.dropout.draw(samples * w * self.config.shape.width);
        let loss = (|| {
            let device = &self.device;
            let x = windows_tensor(&self.config, inputs, samples, device)?;
            let bias = attention_bias(mask, samples, w, device)?;
            let targets = Tensor::from_slice(targets, (samples, w, c * (a + 1)), device)?;
            let actions = targets.narrow(2, 0, c * a)?.reshape((samples, w, c, a))?;
            let valid = targets.narrow(2, c * a, c)?;
            let steps = Tensor::from_slice(mask, (samples, w, 1), device)?;
            let weight = valid.broadcast_mul(&steps)?.unsqueeze(3)?;
            let masks = match dropout {
                Some((first, second)) => Some((
                    Tensor::from_vec(first, branch_shape, device)?,
                    Tensor::from_vec(second, branch_shape, device)?,
                )),
                None => None,
            };
            let parameters = &self.parameters;
            let lookup = |name: &str| {
                parameters
                    .iter()
                    .find(|(n, _)| n == name)
                    .map(|(_, v)| v.as_tensor().clone())
                    .ok_or_else(|| candle_core::Error::Msg(format!("no parameter {name}")))
            };
            let out = forward(
                &self.config,
                &lookup,
                &x,
                &bias,
                masks.as_ref().map(|(a, b)| (a, b)),
            )?
            .reshape((samples, w, c, a))?;
            let squared = out
                .sub(&actions)?
                .sqr()?
                .broadcast_mul(&weight)?
                .sum_all()?;
            let count = (weight.sum_all()? * a as f64)?;
            let loss = squared.div(&count)?;
            self.optimiser.backward_step(&loss)?;
            loss.to_scalar::<f32>()
        })()
        .map_err(|e| model_error("training step", e))?;
        Ok(loss)
    }

    /// The current weights, on the CPU.
    pub fn to_network(&self) -> Result<CausalTransformer> {
        let values = self
            .parameters
            .iter()
            .map(|(name, var)| {
                let tensor = var.as_tensor();
                let shape = tensor.dims().to_vec();
                let values = tensor
                    .flatten_all()
                    .and_then(|t| t.to_vec1::<f32>())
                    .map_err(|e| model_error(&format!("reading {name}"), e))?;
                Ok((name.clone(), shape, values))
            })
            .collect::<Result<Vec<_>>>()?;
        CausalTransformer::from_values(self.config, values)
    }
}

impl Learner for CandleTransformer {
    type Trained = CausalTransformer;

    fn window(&self) -> usize {
        self.config.shape.context
    }

    fn step(&mut self, batch: &Batch) -> Result<f32> {
        self.step_on(&batch.inputs, &batch.targets, &batch.mask)
    }

    fn finish(self) -> Result<CausalTransformer> {
        self.to_network()
    }
}

fn model_error(context: &str, source: candle_core::Error) -> Error {
    Error::PolicyModel {
        policy: "ct".into(),
        context: context.into(),
        source,
    }
}
