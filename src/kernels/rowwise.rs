//! `y = x Wᵀ + b` for a few rows (acting), each output computed on its own:
//! `b_j`, then one fused multiply-add per input in order. So a row's bits do
//! not depend on which rows it is computed with (one episode or a batch of
//! them), nor on the thread split, nor on the CPU (an FMA is exactly
//! rounded everywhere). The gemm crate is faster for training's thousand-row
//! matmuls but packs its operands per call: for one to a few dozen rows the
//! packing and its dispatch cost more than the arithmetic.
//!
//! The weights are stored transposed (`inputs × outputs`, see [`transpose`]),
//! so that a tile of outputs reads contiguous weights for every input.

use rayon::prelude::*;

/// Rows per tile where there are enough of them: each weight vector loaded
/// is used this many times.
const TILE_ROWS: usize = 4;
/// Splitting rows over threads pays from about this many multiply-adds.
const PARALLEL_WORK: usize = 1 << 22;

/// `w` (`outputs × inputs`, row-major, as PyTorch stores a linear layer's
/// weight) as `inputs × outputs`, the layout [`linear`] reads.
pub fn transpose(w: &[f32], outputs: usize, inputs: usize) -> Vec<f32> {
    let mut t = vec![0.0f32; w.len()];
    for (o, row) in w.chunks_exact(inputs).enumerate().take(outputs) {
        for (i, v) in row.iter().enumerate() {
            t[i * outputs + o] = *v;
        }
    }
    t
}

/// `y (rows × n) = x (rows × k) · wt (k × n) + bias (n)`, every output as the
/// module's documentation says; on rayon's threads when there is enough work
/// (`parallel`), else on this one.
pub fn linear(x: &[f32], k: usize, wt: &[f32], bias: &[f32], y: &mut Vec<f32>, parallel: bool) {
    let n = bias.len();
    let rows = x.len() / k.max(1);
    assert!(
        x.len() == rows * k && wt.len() == k * n,
        "rowwise::linear shapes"
    );
    y.resize(rows * n, 0.0);
    let threads = rayon::current_num_threads();
    if parallel && threads > 1 && rows >= 2 * TILE_ROWS && rows * k * n >= PARALLEL_WORK {
        // Any split gives the same bits (each output is computed alone); whole
        // tiles per task keep the tiles full.
        let per_task = rows.div_ceil(threads).div_ceil(TILE_ROWS) * TILE_ROWS;
        y.par_chunks_mut(per_task * n)
            .zip(x.par_chunks(per_task * k))
            .for_each(|(y, x)| rows_on_this_thread(x, k, wt, bias, y));
    } else {
        rows_on_this_thread(x, k, wt, bias, y);
    }
}

fn rows_on_this_thread(x: &[f32], k: usize, wt: &[f32], bias: &[f32], y: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has the features `avx2::rows` is compiled for; the
        // shapes were checked by `linear`.
        return unsafe { avx2::rows(x, k, wt, bias, y) };
    }
    portable(x, k, wt, bias, y)
}

/// The same arithmetic, output by output: each one's FMAs in the same order.
fn portable(x: &[f32], k: usize, wt: &[f32], bias: &[f32], y: &mut [f32]) {
    let n = bias.len();
    for (x, y) in x.chunks_exact(k).zip(y.chunks_exact_mut(n)) {
        y.copy_from_slice(bias);
        for (xi, w) in x.iter().zip(wt.chunks_exact(n)) {
            for (o, w) in y.iter_mut().zip(w) {
                *o = xi.mul_add(*w, *o);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    use super::TILE_ROWS;

    /// Every row of `x`: tiles of 4 rows × 16 outputs (8 accumulators, two
    /// weight vectors, each used four times), the rows left over one by one
    /// in tiles of 64 outputs; then 8, then single outputs at the right edge.
    /// Outputs are the outer loop, so a strip of weights stays in cache
    /// while every row passes over it.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn rows(x: &[f32], k: usize, wt: &[f32], bias: &[f32], y: &mut [f32]) {
        let n = bias.len();
        let rows = y.len() / n;
        let tiled = rows / TILE_ROWS * TILE_ROWS;
        let (x, wt, bias, y) = (x.as_ptr(), wt.as_ptr(), bias.as_ptr(), y.as_mut_ptr());
        let mut j = 0;
        while j + 16 <= n {
            for r in (0..tiled).step_by(TILE_ROWS) {
                tile::<TILE_ROWS, 2>(x.add(r * k), k, wt.add(j), n, bias.add(j), y.add(r * n + j));
            }
            j += 16;
        }
        columns_left(x, k, wt, n, bias, y, 0..tiled, j);
        let mut j = 0;
        while j + 64 <= n {
            for r in tiled..rows {
                tile::<1, 8>(x.add(r * k), k, wt.add(j), n, bias.add(j), y.add(r * n + j));
            }
            j += 64;
        }
        columns_left(x, k, wt, n, bias, y, tiled..rows, j);
    }

    /// Outputs `from..n` of rows `rows`: vectors of 8, then one by one.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn columns_left(
        x: *const f32,
        k: usize,
        wt: *const f32,
        n: usize,
        bias: *const f32,
        y: *mut f32,
        rows: std::ops::Range<usize>,
        from: usize,
    ) {
        let mut j = from;
        while j + 8 <= n {
            for r in rows.clone() {
                tile::<1, 1>(x.add(r * k), k, wt.add(j), n, bias.add(j), y.add(r * n + j));
            }
            j += 8;
        }
        for j in j..n {
            for r in rows.clone() {
                let mut acc = *bias.add(j);
                for p in 0..k {
                    acc = (*x.add(r * k + p)).mul_add(*wt.add(p * n + j), acc);
                }
                *y.add(r * n + j) = acc;
            }
        }
    }

    /// `R` rows × `C` vectors of 8 outputs: `x` at the first row (stride
    /// `k`), `wt`, `bias` and `y` at the first output (strides `n`).
    #[inline(always)]
    unsafe fn tile<const R: usize, const C: usize>(
        x: *const f32,
        k: usize,
        wt: *const f32,
        n: usize,
        bias: *const f32,
        y: *mut f32,
    ) {
        let b: [__m256; C] = std::array::from_fn(|c| _mm256_loadu_ps(bias.add(8 * c)));
        let mut acc = [b; R];
        for p in 0..k {
            let w: [__m256; C] = std::array::from_fn(|c| _mm256_loadu_ps(wt.add(p * n + 8 * c)));
            for (r, acc) in acc.iter_mut().enumerate() {
                let xv = _mm256_set1_ps(*x.add(r * k + p));
                for (a, w) in acc.iter_mut().zip(&w) {
                    *a = _mm256_fmadd_ps(xv, *w, *a);
                }
            }
        }
        for (r, acc) in acc.iter().enumerate() {
            for (c, a) in acc.iter().enumerate() {
                _mm256_storeu_ps(y.add(r * n + 8 * c), *a);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::seeded;

    #[test]
    fn every_row_has_the_same_bits_alone_in_a_batch_and_on_any_path() {
        // Output counts with and without edges (64-, 16-, 8-wide tiles, single outputs).
        for (k, n) in [(1, 1), (5, 7), (37, 24), (64, 83), (300, 128)] {
            let rows = 11;
            let (x, w, bias) = (seeded(rows * k, 1), seeded(n * k, 2), seeded(n, 3));
            let wt = transpose(&w, n, k);
            let mut all = Vec::new();
            linear(&x, k, &wt, &bias, &mut all, true);
            let mut portable_out = vec![0.0; rows * n];
            portable(&x, k, &wt, &bias, &mut portable_out);
            assert_eq!(all, portable_out, "k {k}, n {n}: the portable path");
            for r in 0..rows {
                let mut one = Vec::new();
                linear(&x[r * k..(r + 1) * k], k, &wt, &bias, &mut one, false);
                assert_eq!(one, all[r * n..(r + 1) * n], "k {k}, n {n}, row {r}");
                for (j, got) in one.iter().enumerate() {
                    let exact: f64 = f64::from(bias[j])
                        + (0..k)
                            .map(|p| f64::from(x[r * k + p]) * f64::from(w[j * k + p]))
                            .sum::<f64>();
                    assert!((f64::from(*got) - exact).abs() <= 1e-4 * exact.abs().max(1.0));
                }
            }
        }
    }
}
