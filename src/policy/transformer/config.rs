//! The causal transformer's shape and sizes, and what they imply for a batch:
//! its windows, its dropout draws.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::{defaults, Error, Result};

/// What the paper leaves unstated about the CT, with pvrkit's choices as
/// defaults (src/defaults.rs; docs/DEVIATIONS.md).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TransformerShape {
    /// Token width.
    pub width: usize,
    pub heads: usize,
    /// Hidden width of the block's MLP, as a multiple of `width`.
    pub mlp_ratio: usize,
    /// Dropout on the two residual branches while training (0: none).
    pub dropout: f32,
    /// Steps per window (the paper: 12).
    pub context: usize,
    /// Actions predicted per position (the paper: 12).
    pub chunk: usize,
}

impl TransformerShape {
    /// The paper's context and chunk (12, 12) with pvrkit's width 256, 4 heads, MLP ×4, no dropout.
    pub fn paper() -> Self {
        TransformerShape {
            width: defaults::CT_WIDTH,
            heads: defaults::CT_HEADS,
            mlp_ratio: defaults::CT_MLP_RATIO,
            dropout: defaults::CT_DROPOUT,
            context: defaults::CT_CONTEXT,
            chunk: defaults::CT_CHUNK,
        }
    }

    /// [`TransformerShape::paper`] with the sizes given (a CLI's or a study file's options).
    pub fn paper_with(
        context: Option<usize>,
        chunk: Option<usize>,
        width: Option<usize>,
        heads: Option<usize>,
        mlp_ratio: Option<usize>,
        dropout: Option<f32>,
    ) -> Self {
        let paper = Self::paper();
        TransformerShape {
            context: context.unwrap_or(paper.context),
            chunk: chunk.unwrap_or(paper.chunk),
            width: width.unwrap_or(paper.width),
            heads: heads.unwrap_or(paper.heads),
            mlp_ratio: mlp_ratio.unwrap_or(paper.mlp_ratio),
            dropout: dropout.unwrap_or(paper.dropout),
        }
    }

    pub fn check(&self) -> Result<()> {
        let bad = |what: String| Err(Error::InvalidArgument(what));
        if self.width == 0 || self.heads == 0 || self.mlp_ratio == 0 {
            return bad(format!(
                "--width ({}), --heads ({}) and --mlp-ratio ({}) must be at least 1",
                self.width, self.heads, self.mlp_ratio
            ));
        }
        if self.width % self.heads != 0 {
            return bad(format!(
                "--width {} is not a multiple of --heads {}",
                self.width, self.heads
            ));
        }
        if self.context == 0 || self.chunk == 0 {
            return bad(format!(
                "--context ({}) and --chunk ({}) must be at least 1",
                self.context, self.chunk
            ));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return bad(format!("--dropout {} is not in [0, 1)", self.dropout));
        }
        Ok(())
    }
}

/// The whole architecture: the shape and the sizes of the data.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TransformerConfig {
    pub input_dim: usize,
    pub action_dim: usize,
    #[serde(flatten)]
    pub shape: TransformerShape,
}

impl TransformerConfig {
    pub(crate) fn check(&self) -> Result<()> {
        if self.input_dim == 0 || self.action_dim == 0 {
            return Err(Error::InvalidArgument(format!(
                "a transformer of {} inputs and {} outputs per step",
                self.input_dim, self.action_dim
            )));
        }
        self.shape.check()
    }

    pub(super) fn head_outputs(&self) -> usize {
        self.shape.chunk * self.action_dim
    }

    /// Every parameter's name and shape, in a fixed order (the order the
    /// seeded initialisation draws them in).
    pub fn parameter_shapes(&self) -> Vec<(String, Vec<usize>)> {
        let (d, e) = (self.input_dim, self.shape.width);
        let hidden = e * self.shape.mlp_ratio;
        let mut shapes = vec![
            ("input_norm.weight", vec![d]),
            ("input_norm.bias", vec![d]),
            ("embed.weight", vec![e, d]),
            ("embed.bias", vec![e]),
            ("position", vec![self.shape.context, e]),
            ("block.norm1.weight", vec![e]),
            ("block.norm1.bias", vec![e]),
            ("block.self_attn.in_proj_weight", vec![3 * e, e]),
            ("block.self_attn.in_proj_bias", vec![3 * e]),
            ("block.self_attn.out_proj.weight", vec![e, e]),
            ("block.self_attn.out_proj.bias", vec![e]),
            ("block.norm2.weight", vec![e]),
            ("block.norm2.bias", vec![e]),
            ("block.linear1.weight", vec![hidden, e]),
            ("block.linear1.bias", vec![hidden]),
            ("block.linear2.weight", vec![e, hidden]),
            ("block.linear2.bias", vec![e]),
            ("final_norm.weight", vec![e]),
            ("final_norm.bias", vec![e]),
            ("head.weight", vec![self.head_outputs(), e]),
            ("head.bias", vec![self.head_outputs()]),
        ];
        shapes
            .drain(..)
            .map(|(name, shape)| (name.to_string(), shape))
            .collect()
    }
}

/// Samples in `inputs` and `mask`, checked against the config.
/// [`window_count`], and targets laid out as [`chunk_targets`] makes them for every step.
pub(super) fn check_windows(
    config: &TransformerConfig,
    inputs: &[f32],
    targets: &[f32],
    mask: &[f32],
) -> Result<usize> {
    let samples = window_count(config, inputs, mask)?;
    let (w, c, a) = (config.shape.context, config.shape.chunk, config.action_dim);
    if targets.len() != samples * w * c * (a + 1) {
        return Err(Error::InvalidArgument(format!(
            "{} target values for {samples} windows of {w} steps; expected {} \
             (a chunk of {c} actions and their {c} flags per step)",
            targets.len(),
            samples * w * c * (a + 1)
        )));
    }
    Ok(samples)
}

pub(super) fn window_count(
    config: &TransformerConfig,
    inputs: &[f32],
    mask: &[f32],
) -> Result<usize> {
    let (w, d) = (config.shape.context, config.input_dim);
    let samples = mask.len() / w;
    if samples == 0 || mask.len() % w != 0 || inputs.len() != samples * w * d {
        return Err(Error::InvalidArgument(format!(
            "windows of {} input values and {} mask values; the transformer takes \
             windows of {w} steps of {d} values",
            inputs.len(),
            mask.len()
        )));
    }
    Ok(samples)
}

/// Dropout keep-scales from stream 2 of a seed, the same for every learner:
/// per step, the attention branch's then the MLP branch's (`rows × width` each).
pub(super) struct DropoutDraws {
    p: f32,
    rng: ChaCha8Rng,
}

impl DropoutDraws {
    pub(super) fn new(p: f32, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(2);
        DropoutDraws { p, rng }
    }

    /// 0 with probability p, else 1/(1 − p); `None` without dropout.
    pub(super) fn draw(&mut self, n: usize) -> Option<(Vec<f32>, Vec<f32>)> {
        if self.p <= 0.0 {
            return None;
        }
        let keep = 1.0 / (1.0 - self.p);
        let mut one = || -> Vec<f32> {
            (0..n)
                .map(|_| {
                    if self.rng.random::<f32>() < self.p {
                        0.0
                    } else {
                        keep
                    }
                })
                .collect()
        };
        let attention = one();
        Some((attention, one()))
    }
}
