//! Acting step by step: the chunk at the newest step of each episode's
//! window, without the whole window's forward pass.
//!
//! `fused::forward` gives every position of the window, but acting uses the
//! newest one's alone, and two things make most of the pass unneeded:
//!
//! - A step's embedding `x̂ (W ⊙ γ)ᵀ + (W β + b)` does not depend on its slot
//!   (the position is added after it), so it is computed once, when the step
//!   is first planned on, and kept while the step stays in the window: the
//!   2116 → 256 embedding, the bulk of the pass, is one row a step, not twelve.
//! - Only the newest position's query, attention, MLP and head are needed.
//!   The keys and values are needed for every step of the window, and are
//!   recomputed each time (the window rolls, so every step changes slot and
//!   position, and the LayerNorm before the projection is not linear).
//!   Padding slots are never attended by a real step, so they are skipped.
//!
//! The arithmetic is `fused::forward`'s but for the matmuls
//! ([`rowwise::linear`]: one fixed order per output), so a step's action
//! differs from the offline pass by rounding only, and an episode's actions
//! have the same bits whether it acts alone or in a batch of episodes.

use std::collections::VecDeque;
use std::ops::Range;

use super::config::TransformerConfig;
use super::fused::{layer_norm, normal_cdf, Folded, Norm, Offsets};
use crate::kernels::{lane_sum, rowwise, simd};
use crate::policy::chunks::{ChunkActor, ChunkExecution};

/// A linear layer as [`rowwise::linear`] reads it: the weight transposed.
#[derive(Clone, Debug)]
struct Linear {
    weight: Vec<f32>,
    bias: Vec<f32>,
    inputs: usize,
}

impl Linear {
    /// Rows `rows` of a PyTorch weight (`outputs × inputs`) and its bias.
    fn of(weight: &[f32], bias: &[f32], inputs: usize, rows: Range<usize>) -> Linear {
        let weight = &weight[rows.start * inputs..rows.end * inputs];
        Linear {
            weight: rowwise::transpose(weight, rows.len(), inputs),
            bias: bias[rows].to_vec(),
            inputs,
        }
    }

    fn apply(&self, x: &[f32], y: &mut Vec<f32>, parallel: bool) {
        rowwise::linear(x, self.inputs, &self.weight, &self.bias, y, parallel);
    }
}

/// The network's weights as acting reads them (made once, at the first step).
#[derive(Clone, Debug)]
pub(super) struct Weights {
    /// The embedding with the input LayerNorm's γ, β folded in ([`Folded`]).
    embed: Linear,
    position: Vec<f32>,
    norm1: (Vec<f32>, Vec<f32>),
    /// The attention's input projection cut in two: the newest step's query,
    /// and every step's keys and values (`[k | v]`).
    query: Linear,
    keys_values: Linear,
    out: Linear,
    norm2: (Vec<f32>, Vec<f32>),
    linear1: Linear,
    linear2: Linear,
    final_norm: (Vec<f32>, Vec<f32>),
    head: Linear,
}

impl Weights {
    pub fn new(
        config: &TransformerConfig,
        o: &Offsets,
        params: &[f32],
        folded: &Folded,
    ) -> Weights {
        let (d, e) = (config.input_dim, config.shape.width);
        let hidden = e * config.shape.mlp_ratio;
        let p = |r: &Range<usize>| &params[r.clone()];
        let pair = |g: &Range<usize>, b: &Range<usize>| (p(g).to_vec(), p(b).to_vec());
        let (qkv, qkv_bias) = (p(&o.qkv_weight), p(&o.qkv_bias));
        Weights {
            embed: Linear::of(&folded.weight, &folded.bias, d, 0..e),
            position: p(&o.position).to_vec(),
            norm1: pair(&o.norm1_gamma, &o.norm1_beta),
            query: Linear::of(qkv, qkv_bias, e, 0..e),
            keys_values: Linear::of(qkv, qkv_bias, e, e..3 * e),
            out: Linear::of(p(&o.out_weight), p(&o.out_bias), e, 0..e),
            norm2: pair(&o.norm2_gamma, &o.norm2_beta),
            linear1: Linear::of(p(&o.linear1_weight), p(&o.linear1_bias), e, 0..hidden),
            linear2: Linear::of(p(&o.linear2_weight), p(&o.linear2_bias), hidden, 0..e),
            final_norm: pair(&o.final_gamma, &o.final_beta),
            head: Linear::of(
                p(&o.head_weight),
                p(&o.head_bias),
                e,
                0..config.head_outputs(),
            ),
        }
    }
}

/// What an acting transformer remembers of one episode.
#[derive(Clone, Debug, Default)]
pub(super) struct Episode {
    /// The last `context` steps, oldest first: each step's embedding, but for
    /// the newest `fresh`, still their input rows (embedded when a plan needs
    /// them: an open-loop chunk plans every `chunk` steps only).
    steps: VecDeque<Vec<f32>>,
    fresh: usize,
    /// The chunks predicted so far, executed as its `execution` says.
    pub chunks: ChunkActor,
}

impl Episode {
    pub fn new(execution: ChunkExecution) -> Episode {
        Episode {
            chunks: ChunkActor::new(execution),
            ..Episode::default()
        }
    }

    /// The episode's next input row, into its window of `context` steps.
    pub fn push(&mut self, input: &[f32], context: usize) {
        let mut row = match self.steps.len() == context {
            true => self.steps.pop_front().unwrap_or_default(),
            false => Vec::new(),
        };
        row.clear();
        row.extend_from_slice(input);
        self.steps.push_back(row);
        self.fresh = (self.fresh + 1).min(self.steps.len());
    }

    /// Forgets the episode (keeps the chunk execution).
    pub fn reset(&mut self) {
        self.steps.clear();
        self.fresh = 0;
        self.chunks.reset();
    }
}

/// The buffers of [`plan`], kept from step to step.
#[derive(Clone, Debug, Default)]
pub(super) struct Scratch {
    inputs: Vec<f32>,
    input_norm: Norm,
    embedded: Vec<f32>,
    /// Each planned window's rows among `tokens`.
    windows: Vec<Range<usize>>,
    tokens: Vec<f32>,
    norm: Norm,
    u1: Vec<f32>,
    keys_values: Vec<f32>,
    newest: Vec<f32>,
    query: Vec<f32>,
    context: Vec<f32>,
    attended: Vec<f32>,
    h1: Vec<f32>,
    u2: Vec<f32>,
    z: Vec<f32>,
    gelu: Vec<f32>,
    h2: Vec<f32>,
    u3: Vec<f32>,
    output: Vec<f32>,
}

/// The chunk (`chunk × action_dim`, after tanh) at the newest step of each
/// of `episodes`' windows, one row each (every window holds at least one
/// step). `parallel`: the matmuls may use rayon's threads (batches).
pub(super) fn plan<'s>(
    config: &TransformerConfig,
    weights: &Weights,
    episodes: &mut [&mut Episode],
    s: &'s mut Scratch,
    parallel: bool,
) -> &'s [f32] {
    let (d, e, w) = (config.input_dim, config.shape.width, config.shape.context);

    // The steps not embedded yet, all in one matmul.
    s.inputs.clear();
    for episode in episodes.iter() {
        let first = episode.steps.len() - episode.fresh;
        for row in episode.steps.range(first..) {
            s.inputs.extend_from_slice(row);
        }
    }
    if !s.inputs.is_empty() {
        layer_norm(&s.inputs, d, &mut s.input_norm, None);
        weights
            .embed
            .apply(&s.input_norm.xhat, &mut s.embedded, parallel);
        let mut embedded = s.embedded.chunks_exact(e);
        for episode in episodes.iter_mut() {
            let first = episode.steps.len() - episode.fresh;
            for (row, value) in episode.steps.range_mut(first..).zip(&mut embedded) {
                row.clear();
                row.extend_from_slice(value);
            }
            episode.fresh = 0;
        }
    }

    // Every window's tokens (embedding + position of its slot), padding left out.
    s.tokens.clear();
    s.windows.clear();
    for episode in episodes.iter() {
        let (start, n) = (s.tokens.len() / e, episode.steps.len());
        for (slot, row) in (w - n..w).zip(&episode.steps) {
            let position = &weights.position[slot * e..(slot + 1) * e];
            s.tokens
                .extend(row.iter().zip(position).map(|(v, p)| v + p));
        }
        s.windows.push(start..start + n);
    }

    // Causal self-attention: every step's keys and values, the newest one's query.
    let (g1, b1) = affine(&weights.norm1);
    layer_norm(&s.tokens, e, &mut s.norm, Some((g1, b1, &mut s.u1)));
    weights
        .keys_values
        .apply(&s.u1, &mut s.keys_values, parallel);
    s.newest.clear();
    for window in &s.windows {
        s.newest
            .extend_from_slice(&s.u1[(window.end - 1) * e..window.end * e]);
    }
    weights.query.apply(&s.newest, &mut s.query, parallel);
    attend(config, s);
    weights.out.apply(&s.context, &mut s.attended, parallel);
    s.h1.clear();
    for (window, attended) in s.windows.iter().zip(s.attended.chunks_exact(e)) {
        let token = &s.tokens[(window.end - 1) * e..window.end * e];
        s.h1.extend(token.iter().zip(attended).map(|(t, a)| t + a));
    }

    // The block's MLP, then the head.
    let (g2, b2) = affine(&weights.norm2);
    layer_norm(&s.h1, e, &mut s.norm, Some((g2, b2, &mut s.u2)));
    weights.linear1.apply(&s.u2, &mut s.z, parallel);
    s.gelu.resize(s.z.len(), 0.0);
    let (z, gelu) = (&s.z, &mut s.gelu);
    simd(
        #[inline(always)]
        || {
            for (g, &z) in gelu.iter_mut().zip(z) {
                *g = z * normal_cdf(z);
            }
        },
    );
    weights.linear2.apply(&s.gelu, &mut s.h2, parallel);
    for (h, residual) in s.h2.iter_mut().zip(&s.h1) {
        *h = residual + *h;
    }
    let (g3, b3) = affine(&weights.final_norm);
    layer_norm(&s.h2, e, &mut s.norm, Some((g3, b3, &mut s.u3)));
    weights.head.apply(&s.u3, &mut s.output, parallel);
    s.output.iter_mut().for_each(|v| *v = v.tanh());
    &s.output
}

fn affine((gamma, beta): &(Vec<f32>, Vec<f32>)) -> (&[f32], &[f32]) {
    (gamma, beta)
}

/// The newest step's attention over its window's steps, every window, into
/// `s.context`: `fused::forward`'s arithmetic in its order (its padding slots
/// add exact zeros, left out here).
fn attend(config: &TransformerConfig, s: &mut Scratch) {
    let e = config.shape.width;
    let heads = config.shape.heads;
    let head_dim = e / heads;
    let scale = 1.0 / (head_dim as f32).sqrt();
    s.context.resize(s.windows.len() * e, 0.0);
    let (windows, kv, query, context) = (&s.windows, &s.keys_values, &s.query, &mut s.context);
    simd(
        #[inline(always)]
        || {
            let mut weights = Vec::with_capacity(config.shape.context);
            for ((window, q), out) in windows
                .iter()
                .zip(query.chunks_exact(e))
                .zip(context.chunks_exact_mut(e))
            {
                let steps = &kv[window.start * 2 * e..window.end * 2 * e];
                for h in 0..heads {
                    // Head h of a step's keys (part 0) or values (part 1).
                    let head = |part: usize| part * e + h * head_dim..part * e + (h + 1) * head_dim;
                    let q = &q[h * head_dim..(h + 1) * head_dim];
                    weights.clear();
                    let mut max = f32::NEG_INFINITY;
                    for step in steps.chunks_exact(2 * e) {
                        let dot = lane_sum(q.iter().zip(&step[head(0)]).map(|(a, b)| a * b));
                        let score = dot * scale;
                        max = max.max(score);
                        weights.push(score);
                    }
                    let mut total = 0.0f32;
                    for score in weights.iter_mut() {
                        *score = (*score - max).exp();
                        total += *score;
                    }
                    weights.iter_mut().for_each(|v| *v /= total);
                    let out = &mut out[h * head_dim..(h + 1) * head_dim];
                    out.fill(0.0);
                    for (&weight, step) in weights.iter().zip(steps.chunks_exact(2 * e)) {
                        if weight != 0.0 {
                            for (o, v) in out.iter_mut().zip(&step[head(1)]) {
                                *o += weight * v;
                            }
                        }
                    }
                }
            }
        },
    )
}
