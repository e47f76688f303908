//! The CPU fast path of the vision transformers: the same computation as
//! `VisionTransformer`'s candle ops, on plain f32 buffers, so that
//! - biases are fused into the matmuls (gemm accumulates onto bias rows),
//! - attention runs per (image, head) in parallel, reading q/k/v in place from
//!   the qkv buffer with strides and writing each head's output straight into
//!   its columns (no permute/contiguous copies),
//! - GELU, LayerNorm, softmax and the residual adds run on all cores, with
//!   vectorised kernels (vecmath.rs).

use rayon::prelude::*;

use gemm::Parallelism;

use super::vit::Activation;
use crate::kernels::gemm as sgemm;
use crate::kernels::vecmath;

/// `[rows, cols]` row-major.
pub(crate) struct Dense {
    /// Weight transposed to [in, out] row-major.
    pub weight_t: Vec<f32>,
    pub bias: Option<Vec<f32>>,
    pub inp: usize,
    pub out: usize,
}

pub(crate) struct Norm {
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
    pub eps: f32,
}

pub(crate) struct FastBlock {
    pub norm1: Norm,
    pub qkv: Dense,
    pub proj: Dense,
    pub ls1: Option<Vec<f32>>,
    pub norm2: Norm,
    pub fc1: Dense,
    pub fc2: Dense,
    pub ls2: Option<Vec<f32>>,
}

pub(crate) struct FastVit {
    pub patch: usize,
    pub image: usize,
    pub dim: usize,
    pub heads: usize,
    pub patch_embed: Dense,
    /// [D]: class token plus its position embedding.
    pub cls_pos: Vec<f32>,
    /// [grid², D].
    pub pos: Vec<f32>,
    pub pre_norm: Option<Norm>,
    pub blocks: Vec<FastBlock>,
    pub norm: Norm,
    /// CLIP's projection, [D, P] (no bias).
    pub proj: Option<Dense>,
    pub act: Activation,
}

/// Most rows per MLP chunk, which bounds the 4x wider hidden buffer. Measured
/// 2026-12-17 against 512 and 2048 (equal chunks): 1024 was best or level on
/// ViT-B/16 at batches 8 and 32 and on the video PVRs.
const MLP_ROWS: usize = 1024;

/// `dst[m, n] = (bias or 0) + a[m, k] · b[k, n]`, all row-major.
pub(crate) fn matmul_bias(a: &[f32], m: usize, layer: &Dense, dst: &mut [f32]) {
    let (k, n) = (layer.inp, layer.out);
    let accumulate = match &layer.bias {
        Some(b) => {
            dst.par_chunks_mut(n).for_each(|row| row.copy_from_slice(b));
            true
        }
        None => false,
    };
    let backend = sgemm::Backend::current();
    sgemm::matmul(backend, m, n, k, a, &layer.weight_t, dst, accumulate);
}

pub(crate) fn layer_norm(x: &[f32], dim: usize, norm: &Norm, out: &mut [f32]) {
    out.par_chunks_mut(dim)
        .zip(x.par_chunks(dim))
        .for_each(|(o, row)| vecmath::layer_norm_row(row, &norm.weight, &norm.bias, norm.eps, o));
}

/// `x += gamma * y` (gamma per channel, or 1).
pub(crate) fn residual(x: &mut [f32], y: &[f32], dim: usize, gamma: Option<&[f32]>) {
    x.par_chunks_mut(dim)
        .zip(y.par_chunks(dim))
        .for_each(|(x, y)| match gamma {
            Some(g) => x
                .iter_mut()
                .zip(y)
                .zip(g)
                .for_each(|((x, y), g)| *x += g * y),
            None => x.iter_mut().zip(y).for_each(|(x, y)| *x += y),
        });
}

/// A raw pointer that rayon tasks writing disjoint parts may share.
#[derive(Clone, Copy)]
struct SharedMut(*mut f32);
unsafe impl Send for SharedMut {}
unsafe impl Sync for SharedMut {}

impl FastVit {
    /// `x`: [N, 3, image, image] NCHW → [N, out].
    pub fn forward(&self, x: &[f32], n: usize) -> Vec<f32> {
        let (p, d) = (self.patch, self.dim);
        let g = self.image / p;
        let l = g * g;
        let t = l + 1;
        let m = n * t;
        // Patches as rows of (c, y, x), the conv weight's order.
        let pp = 3 * p * p;
        let mut patches = vec![0f32; n * l * pp];
        patches
            .par_chunks_mut(pp)
            .enumerate()
            .for_each(|(row, out)| {
                let (b, cell) = (row / l, row % l);
                let (gy, gx) = (cell / g, cell % g);
                for c in 0..3 {
                    for yy in 0..p {
                        let src = ((b * 3 + c) * self.image + gy * p + yy) * self.image + gx * p;
                        out[(c * p + yy) * p..(c * p + yy + 1) * p]
                            .copy_from_slice(&x[src..src + p]);
                    }
                }
            });
        let mut emb = vec![0f32; n * l * d];
        matmul_bias(&patches, n * l, &self.patch_embed, &mut emb);
        drop(patches);
        let mut h = vec![0f32; m * d];
        h.par_chunks_mut(t * d).enumerate().for_each(|(b, img)| {
            img[..d].copy_from_slice(&self.cls_pos);
            for (i, tok) in img[d..].chunks_mut(d).enumerate() {
                let e = &emb[(b * l + i) * d..(b * l + i + 1) * d];
                let pos = &self.pos[i * d..(i + 1) * d];
                tok.iter_mut()
                    .zip(e.iter().zip(pos))
                    .for_each(|(o, (e, p))| *o = e + p);
            }
        });
        drop(emb);
        if let Some(norm) = &self.pre_norm {
            let src = h.clone();
            layer_norm(&src, d, norm, &mut h);
        }
        run_blocks(
            &self.blocks,
            &mut h,
            n,
            t,
            self.heads,
            self.act,
            LastBlock::ClassToken,
        );
        // The class tokens, normed, then projected (CLIP).
        let cls: Vec<f32> = (0..n)
            .flat_map(|b| h[b * t * d..b * t * d + d].to_vec())
            .collect();
        let mut out = vec![0f32; n * d];
        layer_norm(&cls, d, &self.norm, &mut out);
        match &self.proj {
            Some(proj) => {
                let mut y = vec![0f32; n * proj.out];
                matmul_bias(&out, n, proj, &mut y);
                y
            }
            None => out,
        }
    }
}

/// Which tokens the last block computes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum LastBlock {
    /// Every token (a model that pools them all, or its `last_hidden_state`).
    AllTokens,
    /// Only each sequence's first token, the class token, for a model that
    /// pools it alone: the last block's attention output, projection and MLP
    /// for the other T − 1 tokens are never read (~6% of a ViT-B/16's work).
    /// The other tokens' rows keep the previous block's output.
    ClassToken,
}

/// Runs `blocks` over `h` in place: `n` sequences of `t` tokens each, of the
/// blocks' width (the shared block of every ViT, CLIP's and the video PVRs').
pub(crate) fn run_blocks(
    blocks: &[FastBlock],
    h: &mut [f32],
    n: usize,
    t: usize,
    heads: usize,
    act: Activation,
    last: LastBlock,
) {
    let Some(first) = blocks.first() else {
        return;
    };
    let (d, mlp) = (first.qkv.inp, first.fc1.out);
    let m = n * t;
    let mut normed = vec![0f32; m * d];
    let mut qkv = vec![0f32; m * 3 * d];
    let mut attn = vec![0f32; m * d];
    let mut projected = vec![0f32; m * d];
    // Chunks of equal size, none past MLP_ROWS: a ragged last chunk (1,568 rows
    // in 512s left 32) runs its matmuls at a fraction of the rate.
    let chunk = m.div_ceil(m.div_ceil(MLP_ROWS).max(1)).max(1);
    let mut hidden = vec![0f32; chunk.min(m) * mlp];
    for (index, block) in blocks.iter().enumerate() {
        if last == LastBlock::ClassToken && index + 1 == blocks.len() {
            class_token_block(block, h, n, t, heads, act, &mut normed, &mut qkv);
            return;
        }
        layer_norm(h, d, &block.norm1, &mut normed);
        matmul_bias(&normed, m, &block.qkv, &mut qkv);
        attention(&qkv, n, t, d, heads, &mut attn);
        matmul_bias(&attn, m, &block.proj, &mut projected);
        residual(h, &projected, d, block.ls1.as_deref());
        layer_norm(h, d, &block.norm2, &mut normed);
        // The MLP in row chunks, so that its 4x wider hidden layer stays in cache.
        for start in (0..m).step_by(chunk) {
            let rows = chunk.min(m - start);
            let hid = &mut hidden[..rows * mlp];
            matmul_bias(
                &normed[start * d..(start + rows) * d],
                rows,
                &block.fc1,
                hid,
            );
            activation(act, hid);
            matmul_bias(
                hid,
                rows,
                &block.fc2,
                &mut projected[start * d..(start + rows) * d],
            );
        }
        residual(h, &projected, d, block.ls2.as_deref());
    }
}

/// One block for the class tokens alone (`LastBlock::ClassToken`): the keys
/// and values of every token, then attention, projection and MLP of token 0
/// of each sequence, written back into its row of `h`.
#[allow(clippy::too_many_arguments)]
fn class_token_block(
    block: &FastBlock,
    h: &mut [f32],
    n: usize,
    t: usize,
    heads: usize,
    act: Activation,
    normed: &mut [f32],
    qkv: &mut [f32],
) {
    let (d, m) = (block.qkv.inp, n * t);
    layer_norm(h, d, &block.norm1, normed);
    matmul_bias(normed, m, &block.qkv, qkv);
    let mut attended = vec![0f32; n * d];
    class_token_attention(qkv, n, t, d, heads, &mut attended);
    let mut tokens: Vec<f32> = h.chunks(t * d).flat_map(|s| s[..d].to_vec()).collect();
    let mut projected = vec![0f32; n * d];
    matmul_bias(&attended, n, &block.proj, &mut projected);
    residual(&mut tokens, &projected, d, block.ls1.as_deref());
    mlp_residual(block, &mut tokens, n, act);
    for (sequence, token) in h.chunks_mut(t * d).zip(tokens.chunks(d)) {
        sequence[..d].copy_from_slice(token);
    }
}

/// The block's MLP branch on `rows` rows of `x`, in one piece (few rows):
/// `x += ls2 ⊙ fc2(act(fc1(norm2(x))))`.
pub(crate) fn mlp_residual(block: &FastBlock, x: &mut [f32], rows: usize, act: Activation) {
    let d = block.fc1.inp;
    let mut normed = vec![0f32; rows * d];
    layer_norm(x, d, &block.norm2, &mut normed);
    let mut hidden = vec![0f32; rows * block.fc1.out];
    matmul_bias(&normed, rows, &block.fc1, &mut hidden);
    activation(act, &mut hidden);
    let mut out = vec![0f32; rows * d];
    matmul_bias(&hidden, rows, &block.fc2, &mut out);
    residual(x, &out, d, block.ls2.as_deref());
}

/// Attention of each sequence's first query over all its `t` keys; `qkv`:
/// [N*T, 3D] → `out`: [N, D].
pub(crate) fn class_token_attention(
    qkv: &[f32],
    n: usize,
    t: usize,
    d: usize,
    heads: usize,
    out: &mut [f32],
) {
    let hd = d / heads;
    let scale = (hd as f32).powf(-0.5);
    let row = 3 * d;
    debug_assert_eq!((qkv.len(), out.len()), (n * t * row, n * d));
    out.par_chunks_mut(hd).enumerate().for_each_init(
        || vec![0f32; t],
        |scores, (task, out)| {
            let (b, head) = (task / heads, task % heads);
            let base = b * t * row + head * hd;
            let query = &qkv[base..base + hd];
            let keys = qkv[base + d..].chunks(row).take(t);
            for (score, key) in scores.iter_mut().zip(keys) {
                *score = scale
                    * query
                        .iter()
                        .zip(&key[..hd])
                        .map(|(q, k)| q * k)
                        .sum::<f32>();
            }
            let max = scores.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let mut total = 0.0f32;
            for score in scores.iter_mut() {
                *score = (*score - max).exp();
                total += *score;
            }
            out.fill(0.0);
            let values = qkv[base + 2 * d..].chunks(row).take(t);
            for (p, value) in scores.iter().zip(values) {
                for (o, v) in out.iter_mut().zip(&value[..hd]) {
                    *o += p * v;
                }
            }
            out.iter_mut().for_each(|o| *o /= total);
        },
    );
}

pub(crate) fn activation(act: Activation, hidden: &mut [f32]) {
    hidden.par_chunks_mut(4096).for_each(|c| match act {
        Activation::Gelu => vecmath::gelu_erf(c),
        Activation::GeluTanh => vecmath::gelu_tanh(c),
        Activation::QuickGelu => vecmath::quick_gelu(c),
    });
}

/// Bytes of one score block, `[rows, T]`: it stays in a core's L2 cache (2 MB
/// here) while it is written, softmaxed and multiplied by V. Unblocked, a video
/// PVR's 3,137 tokens make a 39 MB matrix per head. 1.5 MB measured best of
/// 0.25–3 MB on ViViT and VideoMAE.
const SCORE_BLOCK_BYTES: usize = 1536 * 1024;

/// Query rows per block: all of them for short sequences (an image ViT's 197
/// tokens), else blocks of equal size within `SCORE_BLOCK_BYTES`.
fn query_block(t: usize) -> usize {
    let t = t.max(1);
    let blocks = t.div_ceil((SCORE_BLOCK_BYTES / (4 * t)).max(32));
    t.div_ceil(blocks)
}

/// Multi-head self-attention of each of the `n` sequences; `qkv`: [N*T, 3D] → `out`: [N*T, D].
///
/// Tasks are (sequence, head), run in parallel; each walks its query rows in blocks.
/// Both products are handed to gemm transposed (`Sᵀ = K·Qᵀ`, `Oᵀ = Vᵀ·Pᵀ`) so that
/// every operand it packs is column-major, which it copies with vector loads; the
/// row-major forms make it gather element by element (a fifth of a video PVR's time).
pub(crate) fn attention(qkv: &[f32], n: usize, t: usize, d: usize, heads: usize, out: &mut [f32]) {
    let hd = d / heads;
    let scale = (hd as f32).powf(-0.5);
    let rows = query_block(t);
    let row = 3 * d;
    let dst = SharedMut(out.as_mut_ptr());
    (0..n * heads).into_par_iter().for_each_init(
        || (vec![0f32; rows * t], vec![0f32; hd * t], vec![0f32; rows]),
        |(scores, k_t, inv_sums), task| {
            let (b, head) = (task / heads, task % heads);
            let base = b * t * row + head * hd;
            let (q, v) = (base, base + 2 * d);
            // K transposed once per head: [hd, T], each channel's T keys contiguous.
            for (j, key) in qkv[base + d..].chunks(row).take(t).enumerate() {
                for (c, &x) in key[..hd].iter().enumerate() {
                    k_t[c * t + j] = x;
                }
            }
            for first in (0..t).step_by(rows) {
                let m = rows.min(t - first);
                let scores = &mut scores[..m * t];
                // SAFETY: reads stay inside qkv (rows b*t..(b+1)*t, this head's columns)
                // and the task's own buffers; each task writes only its own head's
                // columns of its own sequence's rows.
                unsafe {
                    // scores[i, j] = scale * q_i · k_j, computed as scoresᵀ = K · Qᵀ.
                    gemm::gemm(
                        t,
                        m,
                        hd,
                        scores.as_mut_ptr(),
                        t as isize,
                        1,
                        false,
                        k_t.as_ptr(),
                        t as isize,
                        1,
                        qkv.as_ptr().add(q + first * row),
                        row as isize,
                        1,
                        0.0,
                        scale,
                        false,
                        false,
                        false,
                        Parallelism::None,
                    );
                }
                vecmath::exp_rows(scores, t, inv_sums);
                let dst = dst;
                // SAFETY: as above; after the product the task scales the rows it wrote.
                unsafe {
                    // out[i, head] = Σ_j p_ij v_j, computed as outᵀ = Vᵀ · Pᵀ.
                    gemm::gemm(
                        hd,
                        m,
                        t,
                        dst.0.add((b * t + first) * d + head * hd),
                        d as isize,
                        1,
                        false,
                        qkv.as_ptr().add(v),
                        row as isize,
                        1,
                        scores.as_ptr(),
                        t as isize,
                        1,
                        0.0,
                        1.0,
                        false,
                        false,
                        false,
                        Parallelism::None,
                    );
                    for (i, inv) in inv_sums[..m].iter().enumerate() {
                        let out = dst.0.add((b * t + first + i) * d + head * hd);
                        std::slice::from_raw_parts_mut(out, hd)
                            .iter_mut()
                            .for_each(|o| *o *= inv);
                    }
                }
            }
        },
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    /// softmax(q·kᵀ/√hd)·v per sequence and head, in f64.
    fn naive_attention(qkv: &[f32], n: usize, t: usize, d: usize, heads: usize) -> Vec<f64> {
        let hd = d / heads;
        let scale = (hd as f64).powf(-0.5);
        let at = |b: usize, i: usize, part: usize, c: usize| {
            f64::from(qkv[(b * t + i) * 3 * d + part * d + c])
        };
        let mut out = vec![0f64; n * t * d];
        for b in 0..n {
            for h in 0..heads {
                for i in 0..t {
                    let s: Vec<f64> = (0..t)
                        .map(|j| {
                            (0..hd)
                                .map(|c| at(b, i, 0, h * hd + c) * at(b, j, 1, h * hd + c))
                                .sum::<f64>()
                                * scale
                        })
                        .collect();
                    let m = s.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                    let e: Vec<f64> = s.iter().map(|x| (x - m).exp()).collect();
                    let total: f64 = e.iter().sum();
                    for c in 0..hd {
                        out[(b * t + i) * d + h * hd + c] =
                            (0..t).map(|j| e[j] * at(b, j, 2, h * hd + c)).sum::<f64>() / total;
                    }
                }
            }
        }
        out
    }

    fn seeded(len: usize, seed: usize) -> Vec<f32> {
        (0..len)
            .map(|i| (((i + 31 * seed) * 7919) % 1000) as f32 / 2000.0 - 0.25)
            .collect()
    }

    fn dense(inp: usize, out: usize, seed: usize) -> Dense {
        Dense {
            weight_t: seeded(inp * out, seed),
            bias: Some(seeded(out, seed + 1)),
            inp,
            out,
        }
    }

    fn norm(d: usize, seed: usize) -> Norm {
        Norm {
            weight: seeded(d, seed).iter().map(|v| 1.0 + v).collect(),
            bias: seeded(d, seed + 1),
            eps: 1e-6,
        }
    }

    #[test]
    fn the_class_token_last_block_gives_the_full_blocks_class_token() {
        let (n, t, d, heads, mlp) = (3, 37, 32, 4, 64);
        let blocks: Vec<FastBlock> = (0..2)
            .map(|i| FastBlock {
                norm1: norm(d, 10 * i),
                qkv: dense(d, 3 * d, 10 * i + 2),
                proj: dense(d, d, 10 * i + 3),
                ls1: (i == 1).then(|| seeded(d, 10 * i + 4)),
                norm2: norm(d, 10 * i + 5),
                fc1: dense(d, mlp, 10 * i + 6),
                fc2: dense(mlp, d, 10 * i + 7),
                ls2: None,
            })
            .collect();
        let input = seeded(n * t * d, 99);
        let mut all = input.clone();
        run_blocks(
            &blocks,
            &mut all,
            n,
            t,
            heads,
            Activation::Gelu,
            LastBlock::AllTokens,
        );
        let mut class = input.clone();
        run_blocks(
            &blocks,
            &mut class,
            n,
            t,
            heads,
            Activation::Gelu,
            LastBlock::ClassToken,
        );
        let moved: f32 = (0..d).map(|c| (all[c] - input[c]).abs()).sum();
        assert!(
            moved > 1e-2,
            "the blocks changed the class token by {moved}"
        );
        for b in 0..n {
            let (got, want) = (&class[b * t * d..][..d], &all[b * t * d..][..d]);
            for (c, (got, want)) in got.iter().zip(want).enumerate() {
                assert!(
                    (got - want).abs() <= 1e-5 * want.abs().max(1.0),
                    "sequence {b}, channel {c}: {got} vs {want}"
                );
            }
        }
    }

    #[test]
    fn blocked_attention_matches_the_definition() {
        // One block (8, 197 tokens), two blocks (700) and six of 250 rows (1500).
        assert_eq!(query_block(8), 8);
        assert_eq!(query_block(197), 197);
        assert_eq!(query_block(700), 350);
        assert_eq!(query_block(1500), 250);
        for (n, t, d, heads) in [
            (3, 8, 32, 4),
            (2, 197, 32, 2),
            (1, 700, 32, 2),
            (1, 1500, 16, 1),
        ] {
            let qkv: Vec<f32> = (0..n * t * 3 * d)
                .map(|i| ((i * 7919) % 1000) as f32 / 250.0 - 2.0)
                .collect();
            let mut out = vec![f32::NAN; n * t * d];
            attention(&qkv, n, t, d, heads, &mut out);
            let want = naive_attention(&qkv, n, t, d, heads);
            for (i, (got, want)) in out.iter().zip(&want).enumerate() {
                assert!(
                    (f64::from(*got) - want).abs() <= 1e-5 * want.abs().max(1.0),
                    "t {t}, element {i}: {got} vs {want}"
                );
            }
        }
    }
}
