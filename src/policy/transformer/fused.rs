//! The causal transformer's forward and backward passes written out on flat
//! f32 buffers: the CPU fast path (acting, and `pvrkit train --policy ct` on
//! the CPU), as `mlp.rs` is the MLP's. The network is `transformer.rs`'s,
//! parameter for parameter; `candle_transformer.rs` trains the same network
//! with candle's autograd (the GPU path), and the tests hold the three —
//! this, candle and PyTorch's fixture — to the same numbers.
//!
//! Every linear layer is one `gemm` call over all `samples · context` rows,
//! into buffers kept from step to step. The input LayerNorm's affine part is
//! folded into the embedding (`W (γ ⊙ x̂ + β) + b = (W ⊙ γ) x̂ + (W β + b)`),
//! and its input is frozen, so the backward pass never forms the gradient of
//! the 2116-wide input: the largest matmul of a naive backward pass.

use std::ops::Range;

use gemm::Parallelism;
use rayon::prelude::*;

use super::config::TransformerConfig;
use crate::kernels::gemm::gemm_crate;
use crate::kernels::vecmath;
use crate::kernels::{lane_sum, simd, Adam, LAYER_NORM_EPS};

/// Where each parameter lies in the flat buffer (the order of
/// `TransformerConfig::parameter_shapes`).
#[derive(Clone, Debug, PartialEq)]
pub struct Offsets {
    pub input_gamma: Range<usize>,
    pub input_beta: Range<usize>,
    pub embed_weight: Range<usize>,
    pub embed_bias: Range<usize>,
    pub position: Range<usize>,
    pub norm1_gamma: Range<usize>,
    pub norm1_beta: Range<usize>,
    pub qkv_weight: Range<usize>,
    pub qkv_bias: Range<usize>,
    pub out_weight: Range<usize>,
    pub out_bias: Range<usize>,
    pub norm2_gamma: Range<usize>,
    pub norm2_beta: Range<usize>,
    pub linear1_weight: Range<usize>,
    pub linear1_bias: Range<usize>,
    pub linear2_weight: Range<usize>,
    pub linear2_bias: Range<usize>,
    pub final_gamma: Range<usize>,
    pub final_beta: Range<usize>,
    pub head_weight: Range<usize>,
    pub head_bias: Range<usize>,
    pub total: usize,
}

impl Offsets {
    pub fn new(config: &TransformerConfig) -> Offsets {
        let mut next = 0;
        let ranges: Vec<Range<usize>> = config
            .parameter_shapes()
            .iter()
            .map(|(_, shape)| {
                let n: usize = shape.iter().product();
                next += n;
                next - n..next
            })
            .collect();
        let r = |i: usize| ranges[i].clone();
        Offsets {
            input_gamma: r(0),
            input_beta: r(1),
            embed_weight: r(2),
            embed_bias: r(3),
            position: r(4),
            norm1_gamma: r(5),
            norm1_beta: r(6),
            qkv_weight: r(7),
            qkv_bias: r(8),
            out_weight: r(9),
            out_bias: r(10),
            norm2_gamma: r(11),
            norm2_beta: r(12),
            linear1_weight: r(13),
            linear1_bias: r(14),
            linear2_weight: r(15),
            linear2_bias: r(16),
            final_gamma: r(17),
            final_beta: r(18),
            head_weight: r(19),
            head_bias: r(20),
            total: next,
        }
    }
}

impl Offsets {
    fn ranges(&self) -> [&Range<usize>; 21] {
        [
            &self.input_gamma,
            &self.input_beta,
            &self.embed_weight,
            &self.embed_bias,
            &self.position,
            &self.norm1_gamma,
            &self.norm1_beta,
            &self.qkv_weight,
            &self.qkv_bias,
            &self.out_weight,
            &self.out_bias,
            &self.norm2_gamma,
            &self.norm2_beta,
            &self.linear1_weight,
            &self.linear1_bias,
            &self.linear2_weight,
            &self.linear2_bias,
            &self.final_gamma,
            &self.final_beta,
            &self.head_weight,
            &self.head_bias,
        ]
    }

    /// `buffer` cut into the parameters' slices, in their order.
    fn split_mut<'a>(&self, buffer: &'a mut [f32]) -> [&'a mut [f32]; 21] {
        let mut rest = buffer;
        self.ranges().map(|range| {
            let (slice, tail) = std::mem::take(&mut rest).split_at_mut(range.len());
            rest = tail;
            slice
        })
    }
}

/// One LayerNorm's normalised rows and reciprocal standard deviations.
#[derive(Clone, Debug, Default)]
pub(super) struct Norm {
    pub xhat: Vec<f32>,
    pub rstd: Vec<f32>,
}

/// The embedding with the input LayerNorm's γ, β folded in: `W ⊙ γ` and `W β + b`.
#[derive(Clone, Debug, Default)]
pub struct Folded {
    pub(super) weight: Vec<f32>,
    pub(super) bias: Vec<f32>,
}

impl Folded {
    pub fn new(config: &TransformerConfig, offsets: &Offsets, params: &[f32]) -> Folded {
        let mut folded = Folded::default();
        folded.update(config, offsets, params);
        folded
    }

    /// Folds the current parameters in (after every optimiser step).
    pub fn update(&mut self, config: &TransformerConfig, offsets: &Offsets, params: &[f32]) {
        let (d, e) = (config.input_dim, config.shape.width);
        let p = |r: &Range<usize>| &params[r.clone()];
        let (gamma, beta, weight, bias) = (
            p(&offsets.input_gamma),
            p(&offsets.input_beta),
            p(&offsets.embed_weight),
            p(&offsets.embed_bias),
        );
        self.weight.resize(e * d, 0.0);
        self.bias.resize(e, 0.0);
        for (k, (row, folded)) in weight
            .chunks_exact(d)
            .zip(self.weight.chunks_exact_mut(d))
            .enumerate()
        {
            let mut shift = 0.0f32;
            for j in 0..d {
                folded[j] = row[j] * gamma[j];
                shift += row[j] * beta[j];
            }
            self.bias[k] = bias[k] + shift;
        }
    }
}

/// The windows' input rows: as the cache holds them, or already standardised
/// (each row minus its mean over its standard deviation, [`standardise`]):
/// the input LayerNorm's normalisation does not depend on any parameter, so a
/// trainer standardises its whole dataset once.
#[derive(Clone, Copy, Debug)]
pub enum Inputs<'a> {
    Raw(&'a [f32]),
    Standardised(&'a [f32]),
}

impl<'a> Inputs<'a> {
    /// Rows `rows` of these inputs (`width` values each).
    fn rows(self, rows: Range<usize>, width: usize) -> Inputs<'a> {
        let span = rows.start * width..rows.end * width;
        match self {
            Inputs::Raw(x) => Inputs::Raw(&x[span]),
            Inputs::Standardised(x) => Inputs::Standardised(&x[span]),
        }
    }
}

/// Every row of `x` (`width` values each) standardised: the input
/// LayerNorm without its affine part.
pub fn standardise(x: &[f32], width: usize) -> Vec<f32> {
    let mut norm = Norm::default();
    layer_norm(x, width, &mut norm, None);
    norm.xhat
}

/// What the forward pass keeps for the backward pass; reused between steps.
#[derive(Clone, Debug, Default)]
pub struct Activations {
    rows: usize,
    /// The standardised inputs, when they came raw.
    xhat: Vec<f32>,
    tokens: Vec<f32>,
    norm1: Norm,
    u1: Vec<f32>,
    qkv: Vec<f32>,
    /// Attention weights, `samples × heads × w × w`.
    attention: Vec<f32>,
    context: Vec<f32>,
    attended: Vec<f32>,
    h1: Vec<f32>,
    norm2: Norm,
    u2: Vec<f32>,
    z: Vec<f32>,
    /// Φ(z), for GELU's derivative.
    cdf: Vec<f32>,
    gelu: Vec<f32>,
    h2: Vec<f32>,
    norm3: Norm,
    u3: Vec<f32>,
    /// tanh of the head: `rows × chunk · action_dim`.
    pub output: Vec<f32>,
}

/// Dropout keep-scales of the two residual branches (`rows × width` each).
#[derive(Clone, Copy)]
pub struct DropoutMasks<'a> {
    pub attention: &'a [f32],
    pub mlp: &'a [f32],
}

impl<'a> DropoutMasks<'a> {
    /// The masks of rows `rows` (`width` values each).
    fn rows(&self, rows: Range<usize>, width: usize) -> DropoutMasks<'a> {
        let span = rows.start * width..rows.end * width;
        DropoutMasks {
            attention: &self.attention[span.clone()],
            mlp: &self.mlp[span],
        }
    }
}

fn parallelism(threads: usize) -> Parallelism {
    if threads > 1 {
        Parallelism::Rayon(threads)
    } else {
        Parallelism::None
    }
}

/// `rows` of `y = x Wᵀ + b` (`w`: `out × in`, row-major).
#[allow(clippy::too_many_arguments)]
fn linear(
    rows: usize,
    inputs: usize,
    outputs: usize,
    x: &[f32],
    w: &[f32],
    b: &[f32],
    y: &mut Vec<f32>,
    threads: usize,
) {
    y.resize(rows * outputs, 0.0);
    for row in y.chunks_exact_mut(outputs) {
        row.copy_from_slice(b);
    }
    gemm_crate(
        rows,
        outputs,
        inputs,
        y,
        true,
        x,
        false,
        w,
        true,
        parallelism(threads),
    );
}

/// Row-wise (x − mean) / √(var + ε), biased variance, in `norm`; with
/// `affine`, `y = γ ⊙ x̂ + β` too.
pub(super) fn layer_norm(
    x: &[f32],
    width: usize,
    norm: &mut Norm,
    affine: Option<(&[f32], &[f32], &mut Vec<f32>)>,
) {
    let rows = x.len() / width;
    norm.xhat.resize(x.len(), 0.0);
    norm.rstd.resize(rows, 0.0);
    let (gamma_beta, y) = match affine {
        Some((gamma, beta, y)) => {
            y.resize(x.len(), 0.0);
            (Some((gamma, beta)), y.as_mut_slice())
        }
        None => (None, &mut [][..]),
    };
    // Rows are independent, and each sums in a fixed order: any split gives the same bits.
    let normalise = |x: &[f32], xhat: &mut [f32], rstd: &mut [f32], y: &mut [f32]| {
        simd(
            #[inline(always)]
            || {
                for ((row, out), rstd) in x
                    .chunks_exact(width)
                    .zip(xhat.chunks_exact_mut(width))
                    .zip(rstd.iter_mut())
                {
                    let mean = lane_sum(row.iter().copied()) / width as f32;
                    let variance =
                        lane_sum(row.iter().map(|v| (v - mean) * (v - mean))) / width as f32;
                    *rstd = 1.0 / (variance + LAYER_NORM_EPS).sqrt();
                    for (o, v) in out.iter_mut().zip(row) {
                        *o = (v - mean) * *rstd;
                    }
                }
                if let Some((gamma, beta)) = gamma_beta {
                    for (out, xhat) in y.chunks_exact_mut(width).zip(xhat.chunks_exact(width)) {
                        for (((o, x), g), b) in out.iter_mut().zip(xhat).zip(gamma).zip(beta) {
                            *o = g * x + b;
                        }
                    }
                }
            },
        )
    };
    const ROWS_PER_TASK: usize = 64;
    if rows <= ROWS_PER_TASK {
        // One task (acting): run it here rather than hand it to the thread pool.
        normalise(x, &mut norm.xhat, &mut norm.rstd, y);
        return;
    }
    let span = width * ROWS_PER_TASK;
    let tasks = x
        .par_chunks(span)
        .zip(norm.xhat.par_chunks_mut(span))
        .zip(norm.rstd.par_chunks_mut(ROWS_PER_TASK));
    if gamma_beta.is_some() {
        tasks
            .zip(y.par_chunks_mut(span))
            .for_each(|(((x, xhat), rstd), y)| normalise(x, xhat, rstd, y));
    } else {
        tasks.for_each(|((x, xhat), rstd)| normalise(x, xhat, rstd, &mut []));
    }
}

/// Backward of `y = γ ⊙ x̂ + β`: adds dγ, dβ and writes (or adds) dx.
fn layer_norm_backward(
    dy: &[f32],
    norm: &Norm,
    gamma: &[f32],
    dgamma: &mut [f32],
    dbeta: &mut [f32],
    dx: &mut [f32],
    accumulate: bool,
) {
    let width = gamma.len();
    let mut dxhat = vec![0.0f32; width];
    simd(
        #[inline(always)]
        || {
            for (((dy, xhat), rstd), dx) in dy
                .chunks_exact(width)
                .zip(norm.xhat.chunks_exact(width))
                .zip(&norm.rstd)
                .zip(dx.chunks_exact_mut(width))
            {
                for j in 0..width {
                    dgamma[j] += dy[j] * xhat[j];
                    dbeta[j] += dy[j];
                    dxhat[j] = dy[j] * gamma[j];
                }
                let mean_d = lane_sum(dxhat.iter().copied()) / width as f32;
                let mean_dx = lane_sum(dxhat.iter().zip(xhat).map(|(d, x)| d * x)) / width as f32;
                for j in 0..width {
                    let value = rstd * (dxhat[j] - mean_d - xhat[j] * mean_dx);
                    if accumulate {
                        dx[j] += value;
                    } else {
                        dx[j] = value;
                    }
                }
            }
        },
    )
}

/// The standard normal CDF Φ(x) (GELU is x Φ(x), with the exact erf). The
/// encoders' branch-free erf and exp, so that the loops calling these vectorise.
#[inline(always)]
pub(super) fn normal_cdf(x: f32) -> f32 {
    0.5 * (1.0 + vecmath::erf(x * std::f32::consts::FRAC_1_SQRT_2))
}

/// d/dx x Φ(x) = Φ(x) + x φ(x).
#[inline(always)]
fn gelu_derivative(x: f32, cdf: f32) -> f32 {
    const INV_SQRT_2PI: f32 = 0.398_942_3;
    cdf + x * vecmath::exp(-0.5 * x * x) * INV_SQRT_2PI
}

/// A residual branch's output gradient: the sum's gradient `upstream` times
/// the branch's dropout keep-scales, if any.
fn branch_gradient(d_branch: &mut Vec<f32>, upstream: &[f32], keep: Option<&[f32]>) {
    d_branch.clear();
    match keep {
        Some(keep) => d_branch.extend(upstream.iter().zip(keep).map(|(g, k)| g * k)),
        None => d_branch.extend_from_slice(upstream),
    }
}

/// Sums the rows of `m` (`rows × width`) onto `out`, in row order.
fn add_column_sums(m: &[f32], out: &mut [f32]) {
    simd(
        #[inline(always)]
        || {
            for row in m.chunks_exact(out.len()) {
                for (o, v) in out.iter_mut().zip(row) {
                    *o += v;
                }
            }
        },
    )
}

/// Whether query `q` may attend key `k` of a window with step mask `mask`.
fn allowed(mask: &[f32], q: usize, k: usize) -> bool {
    k == q || (k < q && mask[k] > 0.0)
}

/// The forward pass of windows `x` (`samples × w × input_dim`) with step
/// mask `mask` (`samples × w`) into `acts` (`acts.output`: `samples × w ×
/// chunk · action_dim`, after tanh); `folded`: the embedding of `params`.
#[allow(clippy::too_many_arguments)]
pub fn forward(
    config: &TransformerConfig,
    offsets: &Offsets,
    params: &[f32],
    folded: &Folded,
    x: Inputs,
    mask: &[f32],
    dropout: Option<&DropoutMasks>,
    acts: &mut Activations,
    threads: usize,
) {
    let (d, e, w) = (config.input_dim, config.shape.width, config.shape.context);
    let hidden = e * config.shape.mlp_ratio;
    let outputs = config.shape.chunk * config.action_dim;
    let rows = mask.len();
    let samples = rows / w;
    let p = |r: &Range<usize>| &params[r.clone()];
    acts.rows = rows;

    // The standardised input through the folded embedding, plus the position.
    if let Inputs::Raw(x) = x {
        let mut input_norm = Norm {
            xhat: std::mem::take(&mut acts.xhat),
            rstd: Vec::new(),
        };
        layer_norm(x, d, &mut input_norm, None);
        acts.xhat = input_norm.xhat;
    }
    let xhat = match x {
        Inputs::Raw(_) => acts.xhat.as_slice(),
        Inputs::Standardised(x) => x,
    };
    let position = p(&offsets.position);
    acts.tokens.resize(rows * e, 0.0);
    for (r, row) in acts.tokens.chunks_exact_mut(e).enumerate() {
        let slot = r % w;
        for ((o, b), pos) in row
            .iter_mut()
            .zip(&folded.bias)
            .zip(&position[slot * e..(slot + 1) * e])
        {
            *o = b + pos;
        }
    }
    gemm_crate(
        rows,
        e,
        d,
        &mut acts.tokens,
        true,
        xhat,
        false,
        &folded.weight,
        true,
        parallelism(threads),
    );

    // Causal self-attention.
    layer_norm(
        &acts.tokens,
        e,
        &mut acts.norm1,
        Some((
            p(&offsets.norm1_gamma),
            p(&offsets.norm1_beta),
            &mut acts.u1,
        )),
    );
    linear(
        rows,
        e,
        3 * e,
        &acts.u1,
        p(&offsets.qkv_weight),
        p(&offsets.qkv_bias),
        &mut acts.qkv,
        threads,
    );
    let heads = config.shape.heads;
    let head_dim = e / heads;
    let scale = 1.0 / (head_dim as f32).sqrt();
    acts.attention.resize(samples * heads * w * w, 0.0);
    acts.context.resize(rows * e, 0.0);
    let qkv = &acts.qkv;
    let attend = |(s, (weights, context)): (usize, (&mut [f32], &mut [f32]))| {
        simd(
            #[inline(always)]
            || {
                let window_mask = &mask[s * w..(s + 1) * w];
                let at = |i: usize, part: usize, h: usize| {
                    let start = (s * w + i) * 3 * e + part * e + h * head_dim;
                    &qkv[start..start + head_dim]
                };
                for h in 0..heads {
                    for i in 0..w {
                        let row = &mut weights[(h * w + i) * w..(h * w + i + 1) * w];
                        let mut max = f32::NEG_INFINITY;
                        for (j, score) in row.iter_mut().enumerate() {
                            *score = if allowed(window_mask, i, j) {
                                let dot = lane_sum(
                                    at(i, 0, h).iter().zip(at(j, 1, h)).map(|(a, b)| a * b),
                                );
                                dot * scale
                            } else {
                                f32::NEG_INFINITY
                            };
                            max = max.max(*score);
                        }
                        let mut total = 0.0f32;
                        for score in row.iter_mut() {
                            *score = if *score == f32::NEG_INFINITY {
                                0.0
                            } else {
                                (*score - max).exp()
                            };
                            total += *score;
                        }
                        row.iter_mut().for_each(|v| *v /= total);
                        let out = &mut context[i * e + h * head_dim..i * e + (h + 1) * head_dim];
                        out.fill(0.0);
                        for (j, &weight) in row.iter().enumerate() {
                            if weight != 0.0 {
                                for (o, v) in out.iter_mut().zip(at(j, 2, h)) {
                                    *o += weight * v;
                                }
                            }
                        }
                    }
                }
            },
        )
    };
    if samples == 1 {
        // Acting: one window, run here rather than handed to the thread pool.
        attend((0, (&mut acts.attention[..], &mut acts.context[..])));
    } else {
        acts.attention
            .par_chunks_mut(heads * w * w)
            .zip(acts.context.par_chunks_mut(w * e))
            .enumerate()
            .for_each(attend);
    }
    linear(
        rows,
        e,
        e,
        &acts.context,
        p(&offsets.out_weight),
        p(&offsets.out_bias),
        &mut acts.attended,
        threads,
    );
    acts.h1.resize(rows * e, 0.0);
    for (i, h) in acts.h1.iter_mut().enumerate() {
        let branch = acts.attended[i] * dropout.map_or(1.0, |m| m.attention[i]);
        *h = acts.tokens[i] + branch;
    }

    // The block's MLP.
    layer_norm(
        &acts.h1,
        e,
        &mut acts.norm2,
        Some((
            p(&offsets.norm2_gamma),
            p(&offsets.norm2_beta),
            &mut acts.u2,
        )),
    );
    linear(
        rows,
        e,
        hidden,
        &acts.u2,
        p(&offsets.linear1_weight),
        p(&offsets.linear1_bias),
        &mut acts.z,
        threads,
    );
    acts.gelu.resize(acts.z.len(), 0.0);
    acts.cdf.resize(acts.z.len(), 0.0);
    let gelu = |((g, cdf), z): ((&mut [f32], &mut [f32]), &[f32])| {
        simd(
            #[inline(always)]
            || {
                for ((g, cdf), &z) in g.iter_mut().zip(cdf).zip(z) {
                    *cdf = normal_cdf(z);
                    *g = z * *cdf;
                }
            },
        )
    };
    const GELU_ROWS_PER_TASK: usize = 64;
    if rows <= GELU_ROWS_PER_TASK {
        gelu(((&mut acts.gelu[..], &mut acts.cdf[..]), &acts.z[..]));
    } else {
        acts.gelu
            .par_chunks_mut(hidden * GELU_ROWS_PER_TASK)
            .zip(acts.cdf.par_chunks_mut(hidden * GELU_ROWS_PER_TASK))
            .zip(acts.z.par_chunks(hidden * GELU_ROWS_PER_TASK))
            .for_each(gelu);
    }
    linear(
        rows,
        hidden,
        e,
        &acts.gelu,
        p(&offsets.linear2_weight),
        p(&offsets.linear2_bias),
        &mut acts.h2,
        threads,
    );
    for (i, h) in acts.h2.iter_mut().enumerate() {
        *h = acts.h1[i] + *h * dropout.map_or(1.0, |m| m.mlp[i]);
    }

    // The head.
    layer_norm(
        &acts.h2,
        e,
        &mut acts.norm3,
        Some((
            p(&offsets.final_gamma),
            p(&offsets.final_beta),
            &mut acts.u3,
        )),
    );
    linear(
        rows,
        e,
        outputs,
        &acts.u3,
        p(&offsets.head_weight),
        p(&offsets.head_bias),
        &mut acts.output,
        threads,
    );
    acts.output.iter_mut().for_each(|v| *v = v.tanh());
}

/// Buffers of the backward pass, kept between steps.
#[derive(Debug, Default)]
struct Gradients {
    d_output: Vec<f32>,
    d_u: Vec<f32>,
    d_h2: Vec<f32>,
    d_branch: Vec<f32>,
    d_hidden: Vec<f32>,
    d_h1: Vec<f32>,
    d_context: Vec<f32>,
    d_qkv: Vec<f32>,
    d_tokens: Vec<f32>,
    d_folded_weight: Vec<f32>,
}

/// `dW (out × in) += dyᵀ x`, `db += Σ dy` for `rows` rows.
#[allow(clippy::too_many_arguments)]
fn linear_parameter_gradients(
    rows: usize,
    inputs: usize,
    outputs: usize,
    dy: &[f32],
    x: &[f32],
    dw: &mut [f32],
    db: &mut [f32],
    threads: usize,
) {
    gemm_crate(
        outputs,
        inputs,
        rows,
        dw,
        true,
        dy,
        true,
        x,
        false,
        parallelism(threads),
    );
    add_column_sums(dy, db);
}

/// `dx (rows × in) = dy W` (`w`: `out × in`).
fn linear_input_gradient(
    rows: usize,
    inputs: usize,
    outputs: usize,
    dy: &[f32],
    w: &[f32],
    dx: &mut Vec<f32>,
    threads: usize,
) {
    dx.resize(rows * inputs, 0.0);
    gemm_crate(
        rows,
        inputs,
        outputs,
        dx,
        false,
        dy,
        false,
        w,
        false,
        parallelism(threads),
    );
}

/// Windows per shard of a training batch. A step's shards run side by side
/// (forward and backward each on its own rows, with its own buffers) and their
/// gradients are summed in shard order: every core works through the whole
/// pass, not only through the matmuls, and the bits depend on the batch size
/// alone, never on the thread count.
pub(crate) const SHARD_WINDOWS: usize = 64;

/// One shard's buffers, kept between steps.
#[derive(Debug, Default)]
struct Shard {
    acts: Activations,
    buffers: Gradients,
    grads: Vec<f32>,
}

/// The transformer being trained on the CPU: parameters, their gradients,
/// Adam, and the buffers of both passes.
pub struct FusedTrainer {
    pub config: TransformerConfig,
    pub offsets: Offsets,
    pub params: Vec<f32>,
    folded: Folded,
    grads: Vec<f32>,
    adam: Adam,
    shards: Vec<Shard>,
    threads: usize,
}

impl FusedTrainer {
    pub fn new(config: TransformerConfig, params: Vec<f32>, lr: f32, threads: usize) -> Self {
        let offsets = Offsets::new(&config);
        FusedTrainer {
            grads: vec![0.0; params.len()],
            adam: Adam::new(lr, params.len()),
            folded: Folded::new(&config, &offsets, &params),
            config,
            offsets,
            params,
            shards: Vec::new(),
            threads,
        }
    }

    /// One Adam step on windows (`chunk_targets` layout for `targets`); the
    /// masked loss before the update.
    pub fn step(
        &mut self,
        inputs: Inputs,
        targets: &[f32],
        mask: &[f32],
        dropout: Option<&DropoutMasks>,
    ) -> f32 {
        let config = self.config;
        let (d, e, w) = (config.input_dim, config.shape.width, config.shape.context);
        let per_row = config.shape.chunk * (config.action_dim + 1);
        let samples = mask.len() / w;
        let count = loss_count(&config, targets, mask);
        let shard_count = samples.div_ceil(SHARD_WINDOWS).max(1);
        self.shards.resize_with(shard_count, Shard::default);
        let threads_per_shard = (self.threads / shard_count).max(1);
        let (offsets, params, folded) = (&self.offsets, &self.params, &self.folded);
        let run = |(index, shard): (usize, &mut Shard)| -> f32 {
            let windows = index * SHARD_WINDOWS..((index + 1) * SHARD_WINDOWS).min(samples);
            let rows = windows.start * w..windows.end * w;
            let inputs = inputs.rows(rows.clone(), d);
            let dropout = dropout.map(|masks| masks.rows(rows.clone(), e));
            let mask = &mask[rows.clone()];
            forward(
                &config,
                offsets,
                params,
                folded,
                inputs,
                mask,
                dropout.as_ref(),
                &mut shard.acts,
                threads_per_shard,
            );
            let loss = loss_gradient(
                &config,
                &shard.acts.output,
                &targets[rows.start * per_row..rows.end * per_row],
                mask,
                count,
                &mut shard.buffers.d_output,
            );
            shard.grads.resize(params.len(), 0.0);
            backward(
                &config,
                offsets,
                params,
                &shard.acts,
                &mut shard.buffers,
                &mut shard.grads,
                inputs,
                dropout.as_ref(),
                threads_per_shard,
            );
            loss
        };
        let losses: Vec<f32> = if self.threads > 1 && shard_count > 1 {
            self.shards.par_iter_mut().enumerate().map(run).collect()
        } else {
            self.shards.iter_mut().enumerate().map(run).collect()
        };
        let grads = if shard_count == 1 {
            &self.shards[0].grads
        } else {
            let shards = &self.shards;
            const CHUNK: usize = 1 << 14;
            self.grads
                .par_chunks_mut(CHUNK)
                .enumerate()
                .for_each(|(c, out)| {
                    let at = c * CHUNK..c * CHUNK + out.len();
                    out.copy_from_slice(&shards[0].grads[at.clone()]);
                    for shard in &shards[1..] {
                        for (o, g) in out.iter_mut().zip(&shard.grads[at.clone()]) {
                            *o += g;
                        }
                    }
                });
            &self.grads
        };
        self.adam.update(&mut self.params, grads, self.threads);
        self.folded.update(&config, &self.offsets, &self.params);
        losses.iter().sum::<f32>() / count
    }
}

/// The number of terms of the masked MSE: valid chunk elements of real steps.
fn loss_count(config: &TransformerConfig, targets: &[f32], mask: &[f32]) -> f32 {
    let (c, a) = (config.shape.chunk, config.action_dim);
    let mut count = 0.0f32;
    for (row, step) in targets.chunks_exact(c * (a + 1)).zip(mask) {
        count += step * row[c * a..].iter().sum::<f32>();
    }
    count * a as f32
}

/// dL/d(pre-tanh output) of the masked MSE (over `count` terms in the whole
/// batch) into `d`; the sum of these rows' squared errors.
fn loss_gradient(
    config: &TransformerConfig,
    output: &[f32],
    targets: &[f32],
    mask: &[f32],
    count: f32,
    d: &mut Vec<f32>,
) -> f32 {
    let (c, a) = (config.shape.chunk, config.action_dim);
    d.resize(output.len(), 0.0);
    let mut loss = 0.0f32;
    for (r, (row, step)) in targets.chunks_exact(c * (a + 1)).zip(mask).enumerate() {
        for k in 0..c {
            let weight = step * row[c * a + k];
            for j in 0..a {
                let i = (r * c + k) * a + j;
                let y = output[i];
                let error = y - row[k * a + j];
                loss += weight * error * error;
                d[i] = 2.0 * weight * error / count * (1.0 - y * y);
            }
        }
    }
    loss
}

/// The gradients of one shard's rows (their forward pass in `acts`, dL/d
/// output in `b.d_output`) into `grads`.
#[allow(clippy::too_many_arguments)]
fn backward(
    config: &TransformerConfig,
    o: &Offsets,
    params: &[f32],
    acts: &Activations,
    b: &mut Gradients,
    grads: &mut [f32],
    inputs: Inputs,
    dropout: Option<&DropoutMasks>,
    threads: usize,
) {
    let (d, e, w) = (config.input_dim, config.shape.width, config.shape.context);
    let hidden = e * config.shape.mlp_ratio;
    let outputs = config.shape.chunk * config.action_dim;
    let rows = acts.rows;
    grads.fill(0.0);
    let [g_input_gamma, g_input_beta, g_embed_weight, g_embed_bias, g_position, g_norm1_gamma, g_norm1_beta, g_qkv_weight, g_qkv_bias, g_out_weight, g_out_bias, g_norm2_gamma, g_norm2_beta, g_linear1_weight, g_linear1_bias, g_linear2_weight, g_linear2_bias, g_final_gamma, g_final_beta, g_head_weight, g_head_bias] =
        o.split_mut(grads);
    let p = |r: &Range<usize>| &params[r.clone()];

    // Head and final LayerNorm.
    linear_parameter_gradients(
        rows,
        e,
        outputs,
        &b.d_output,
        &acts.u3,
        g_head_weight,
        g_head_bias,
        threads,
    );
    linear_input_gradient(
        rows,
        e,
        outputs,
        &b.d_output,
        p(&o.head_weight),
        &mut b.d_u,
        threads,
    );
    b.d_h2.resize(rows * e, 0.0);
    layer_norm_backward(
        &b.d_u,
        &acts.norm3,
        p(&o.final_gamma),
        g_final_gamma,
        g_final_beta,
        &mut b.d_h2,
        false,
    );

    // The block's MLP: h2 = h1 + m2 ⊙ (linear2(gelu(linear1(norm2(h1))))).
    branch_gradient(&mut b.d_branch, &b.d_h2, dropout.map(|m| m.mlp));
    linear_parameter_gradients(
        rows,
        hidden,
        e,
        &b.d_branch,
        &acts.gelu,
        g_linear2_weight,
        g_linear2_bias,
        threads,
    );
    linear_input_gradient(
        rows,
        hidden,
        e,
        &b.d_branch,
        p(&o.linear2_weight),
        &mut b.d_hidden,
        threads,
    );
    b.d_hidden
        .par_chunks_mut(hidden * 64)
        .zip(acts.z.par_chunks(hidden * 64))
        .zip(acts.cdf.par_chunks(hidden * 64))
        .for_each(|((g, z), cdf)| {
            simd(
                #[inline(always)]
                || {
                    for ((g, &z), &cdf) in g.iter_mut().zip(z).zip(cdf) {
                        *g *= gelu_derivative(z, cdf);
                    }
                },
            )
        });
    linear_parameter_gradients(
        rows,
        e,
        hidden,
        &b.d_hidden,
        &acts.u2,
        g_linear1_weight,
        g_linear1_bias,
        threads,
    );
    linear_input_gradient(
        rows,
        e,
        hidden,
        &b.d_hidden,
        p(&o.linear1_weight),
        &mut b.d_u,
        threads,
    );
    b.d_h1.clear();
    b.d_h1.extend_from_slice(&b.d_h2);
    layer_norm_backward(
        &b.d_u,
        &acts.norm2,
        p(&o.norm2_gamma),
        g_norm2_gamma,
        g_norm2_beta,
        &mut b.d_h1,
        true,
    );

    // Attention: h1 = tokens + m1 ⊙ out_proj(attention(norm1(tokens))).
    branch_gradient(&mut b.d_branch, &b.d_h1, dropout.map(|m| m.attention));
    linear_parameter_gradients(
        rows,
        e,
        e,
        &b.d_branch,
        &acts.context,
        g_out_weight,
        g_out_bias,
        threads,
    );
    linear_input_gradient(
        rows,
        e,
        e,
        &b.d_branch,
        p(&o.out_weight),
        &mut b.d_context,
        threads,
    );
    let heads = config.shape.heads;
    let head_dim = e / heads;
    let scale = 1.0 / (head_dim as f32).sqrt();
    b.d_qkv.resize(rows * 3 * e, 0.0);
    b.d_qkv.fill(0.0);
    let (qkv, attention, d_context) = (&acts.qkv, &acts.attention, &b.d_context);
    b.d_qkv
        .par_chunks_mut(w * 3 * e)
        .enumerate()
        .for_each(|(s, d_qkv)| {
            simd(
                #[inline(always)]
                || {
                    let local =
                        |i: usize, part: usize, h: usize| i * 3 * e + part * e + h * head_dim;
                    let at = |i: usize, part: usize, h: usize| {
                        let start = s * w * 3 * e + local(i, part, h);
                        &qkv[start..start + head_dim]
                    };
                    let mut d_scores = vec![0.0f32; w];
                    for h in 0..heads {
                        for i in 0..w {
                            let weights = &attention[((s * heads + h) * w + i) * w..][..w];
                            let d_out = &d_context[(s * w + i) * e + h * head_dim..][..head_dim];
                            // dP_ij = dctx_i · v_j;  dv_j += P_ij dctx_i.
                            let mut weighted = 0.0f32;
                            for j in 0..w {
                                if weights[j] == 0.0 {
                                    d_scores[j] = 0.0;
                                    continue;
                                }
                                let dp =
                                    lane_sum(d_out.iter().zip(at(j, 2, h)).map(|(a, b)| a * b));
                                d_scores[j] = dp;
                                weighted += weights[j] * dp;
                                let dv = &mut d_qkv[local(j, 2, h)..][..head_dim];
                                for (g, x) in dv.iter_mut().zip(d_out) {
                                    *g += weights[j] * x;
                                }
                            }
                            // Softmax backward, then the scores' q·k/√d.
                            for j in 0..w {
                                if weights[j] == 0.0 {
                                    continue;
                                }
                                let ds = weights[j] * (d_scores[j] - weighted) * scale;
                                let (k_j, q_i) = (at(j, 1, h), at(i, 0, h));
                                let dq = &mut d_qkv[local(i, 0, h)..][..head_dim];
                                for (g, k) in dq.iter_mut().zip(k_j) {
                                    *g += ds * k;
                                }
                                let dk = &mut d_qkv[local(j, 1, h)..][..head_dim];
                                for (g, q) in dk.iter_mut().zip(q_i) {
                                    *g += ds * q;
                                }
                            }
                        }
                    }
                },
            )
        });
    linear_parameter_gradients(
        rows,
        e,
        3 * e,
        &b.d_qkv,
        &acts.u1,
        g_qkv_weight,
        g_qkv_bias,
        threads,
    );
    linear_input_gradient(
        rows,
        e,
        3 * e,
        &b.d_qkv,
        p(&o.qkv_weight),
        &mut b.d_u,
        threads,
    );
    b.d_tokens.clear();
    b.d_tokens.extend_from_slice(&b.d_h1);
    layer_norm_backward(
        &b.d_u,
        &acts.norm1,
        p(&o.norm1_gamma),
        g_norm1_gamma,
        g_norm1_beta,
        &mut b.d_tokens,
        true,
    );

    // Embedding: tokens = x̂ (W ⊙ γ)ᵀ + (W β + b) + position.
    for (r, row) in b.d_tokens.chunks_exact(e).enumerate() {
        let slot = r % w;
        for (g, v) in g_position[slot * e..(slot + 1) * e].iter_mut().zip(row) {
            *g += v;
        }
    }
    let d_bias = g_embed_bias;
    add_column_sums(&b.d_tokens, d_bias);
    b.d_folded_weight.resize(e * d, 0.0);
    gemm_crate(
        e,
        d,
        rows,
        &mut b.d_folded_weight,
        false,
        &b.d_tokens,
        true,
        match inputs {
            Inputs::Raw(_) => &acts.xhat,
            Inputs::Standardised(xhat) => xhat,
        },
        false,
        parallelism(threads),
    );
    let (gamma, beta, weight) = (p(&o.input_gamma), p(&o.input_beta), p(&o.embed_weight));
    // dW = dW' ⊙ γ + db' ⊗ β;  dγ = Σ_k W ⊙ dW';  dβ = Wᵀ db'  (W' = W ⊙ γ, b' = W β + b).
    for k in 0..e {
        let w_row = &weight[k * d..(k + 1) * d];
        let g_row = &b.d_folded_weight[k * d..(k + 1) * d];
        let out = &mut g_embed_weight[k * d..(k + 1) * d];
        for j in 0..d {
            out[j] = g_row[j] * gamma[j] + d_bias[k] * beta[j];
            g_input_gamma[j] += w_row[j] * g_row[j];
            g_input_beta[j] += w_row[j] * d_bias[k];
        }
    }
}
