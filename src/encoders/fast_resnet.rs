//! The CPU fast path of the ResNets: the same network as resnet.rs's candle ops,
//! on plain f32 buffers in channels-last layout (NHWC: one row of C values per
//! pixel), so that
//! - a 1x1 convolution is a plain matmul of the activation rows (no im2col),
//! - other convolutions gather their patches (contiguous runs of channels) per
//!   chunk of output pixels, right before that chunk's matmul,
//! - bias + residual + ReLU run on each output chunk in the same task, while it
//!   is still in cache, instead of as whole-tensor passes,
//! - chunks are spread over rayon's threads, one single-threaded gemm each,
//! - activations live in a workspace reused across layers and calls (fresh
//!   100 MB buffers per layer cost more in page faults than the ReLUs do).

use std::sync::Mutex;

use gemm::Parallelism;
use rayon::prelude::*;

/// An activation's shape: `n` images of `h` x `w` pixels with `c` channels, NHWC.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Shape {
    pub n: usize,
    pub h: usize,
    pub w: usize,
    pub c: usize,
}

impl Shape {
    fn len(&self) -> usize {
        self.n * self.h * self.w * self.c
    }

    fn pixels(&self) -> usize {
        self.n * self.h * self.w
    }
}

/// A convolution (BatchNorm already folded in) as a matmul over patches.
pub(crate) struct FastConv {
    /// `[k*k*cin, cout]` row-major, rows in (ky, kx, c) order like the NHWC patches.
    weight: Vec<f32>,
    bias: Vec<f32>,
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
    pad: usize,
}

/// Output rows per task: enough for an efficient matmul, small enough that the
/// chunk is still in cache for the epilogue, and at least a few chunks per
/// thread so that rayon can balance them on a busy machine.
fn chunk_rows(m: usize) -> usize {
    let per_task = m.div_ceil(4 * rayon::current_num_threads()).max(1);
    per_task.min(256).next_multiple_of(16)
}

impl FastConv {
    /// `weight`: `[cout, cin, k, k]` (torch order) flattened; `bias`: `[cout]`.
    pub fn new(
        weight: &[f32],
        bias: Vec<f32>,
        cin: usize,
        k: usize,
        stride: usize,
        pad: usize,
    ) -> Self {
        let cout = bias.len();
        assert_eq!(weight.len(), cout * cin * k * k, "convolution weight size");
        let mut w = vec![0f32; weight.len()];
        for o in 0..cout {
            for c in 0..cin {
                for ky in 0..k {
                    for kx in 0..k {
                        w[((ky * k + kx) * cin + c) * cout + o] =
                            weight[((o * cin + c) * k + ky) * k + kx];
                    }
                }
            }
        }
        FastConv {
            weight: w,
            bias,
            cin,
            cout,
            k,
            stride,
            pad,
        }
    }

    fn out_shape(&self, s: Shape) -> Shape {
        Shape {
            n: s.n,
            h: (s.h + 2 * self.pad - self.k) / self.stride + 1,
            w: (s.w + 2 * self.pad - self.k) / self.stride + 1,
            c: self.cout,
        }
    }

    /// `dst = relu(conv(src) + bias + residual)` (residual and ReLU optional).
    fn forward(
        &self,
        src: &[f32],
        s: Shape,
        dst: &mut Vec<f32>,
        residual: Option<&[f32]>,
        relu: bool,
    ) -> Shape {
        debug_assert_eq!(s.c, self.cin);
        debug_assert_eq!(src.len(), s.len());
        let o = self.out_shape(s);
        let (m, cout, kk) = (o.pixels(), self.cout, self.k * self.k * self.cin);
        if let Some(r) = residual {
            assert_eq!(r.len(), o.len(), "residual shape");
        }
        dst.resize(o.len(), 0.0);
        let rows = chunk_rows(m);
        let direct = self.k == 1 && self.stride == 1 && self.pad == 0;
        dst[..o.len()]
            .par_chunks_mut(rows * cout)
            .enumerate()
            .for_each_init(Vec::new, |patches: &mut Vec<f32>, (chunk, out)| {
                let r0 = chunk * rows;
                let nr = out.len() / cout;
                let a: &[f32] = if direct {
                    &src[r0 * kk..(r0 + nr) * kk]
                } else {
                    patches.resize(nr * kk, 0.0);
                    self.gather(src, s, o, r0, &mut patches[..nr * kk]);
                    &patches[..nr * kk]
                };
                // SAFETY: `a` is [nr, kk], `weight` [kk, cout] and `out` [nr, cout], row-major.
                unsafe {
                    gemm::gemm(
                        nr,
                        cout,
                        kk,
                        out.as_mut_ptr(),
                        1,
                        cout as isize,
                        false,
                        a.as_ptr(),
                        1,
                        kk as isize,
                        self.weight.as_ptr(),
                        1,
                        cout as isize,
                        0.0,
                        1.0,
                        false,
                        false,
                        false,
                        Parallelism::None,
                    );
                }
                let res = residual.map(|r| &r[r0 * cout..(r0 + nr) * cout]);
                epilogue(out, &self.bias, res, relu);
            });
        o
    }

    /// The patches of output pixels `r0..r0 + rows` as rows of (ky, kx, c),
    /// zeros where the window hangs over the padding.
    fn gather(&self, src: &[f32], s: Shape, o: Shape, r0: usize, patches: &mut [f32]) {
        let (k, cin) = (self.k, self.cin);
        let kk = k * k * cin;
        for (i, row) in patches.chunks_exact_mut(kk).enumerate() {
            let r = r0 + i;
            let (b, oy, ox) = (r / (o.h * o.w), (r / o.w) % o.h, r % o.w);
            let y0 = (oy * self.stride) as isize - self.pad as isize;
            let x0 = (ox * self.stride) as isize - self.pad as isize;
            for ky in 0..k {
                let dst = &mut row[ky * k * cin..(ky + 1) * k * cin];
                let y = y0 + ky as isize;
                if y < 0 || y >= s.h as isize {
                    dst.fill(0.0);
                    continue;
                }
                let line = (b * s.h + y as usize) * s.w;
                if x0 >= 0 && x0 as usize + k <= s.w {
                    // The whole kernel row is inside: the k pixels are contiguous in NHWC.
                    let start = (line + x0 as usize) * cin;
                    dst.copy_from_slice(&src[start..start + k * cin]);
                    continue;
                }
                for (kx, px) in dst.chunks_exact_mut(cin).enumerate() {
                    let x = x0 + kx as isize;
                    if x < 0 || x >= s.w as isize {
                        px.fill(0.0);
                    } else {
                        let start = (line + x as usize) * cin;
                        px.copy_from_slice(&src[start..start + cin]);
                    }
                }
            }
        }
    }
}

/// `out = relu(out + bias + residual)` row by row, `out` being `[rows, bias.len()]`.
fn epilogue(out: &mut [f32], bias: &[f32], residual: Option<&[f32]>, relu: bool) {
    let c = bias.len();
    let floor = if relu { 0.0 } else { f32::NEG_INFINITY };
    match residual {
        Some(res) => {
            for (row, r) in out.chunks_exact_mut(c).zip(res.chunks_exact(c)) {
                for ((v, b), r) in row.iter_mut().zip(bias).zip(r) {
                    *v = (*v + b + r).max(floor);
                }
            }
        }
        None => {
            for row in out.chunks_exact_mut(c) {
                for (v, b) in row.iter_mut().zip(bias) {
                    *v = (*v + b).max(floor);
                }
            }
        }
    }
}

pub(crate) struct FastBlock {
    pub conv1: FastConv,
    pub conv2: FastConv,
    /// The bottleneck's third convolution; `None` for a basic block.
    pub conv3: Option<FastConv>,
    pub downsample: Option<FastConv>,
}

impl FastBlock {
    /// `x` → `ws[0]`; `ws[1]`, `ws[2]` are scratch.
    fn forward(&self, x: &[f32], s: Shape, ws: &mut [Vec<f32>; 3]) -> Shape {
        let [out, t1, t2] = ws;
        match &self.conv3 {
            Some(conv3) => {
                let s1 = self.conv1.forward(x, s, t1, None, true);
                let s2 = self.conv2.forward(t1, s1, t2, None, true);
                let identity: &[f32] = match &self.downsample {
                    Some(d) => {
                        let sd = d.forward(x, s, t1, None, false);
                        &t1[..sd.len()]
                    }
                    None => x,
                };
                conv3.forward(&t2[..s2.len()], s2, out, Some(identity), true)
            }
            None => {
                let s1 = self.conv1.forward(x, s, t1, None, true);
                let identity: &[f32] = match &self.downsample {
                    Some(d) => {
                        let sd = d.forward(x, s, t2, None, false);
                        &t2[..sd.len()]
                    }
                    None => x,
                };
                self.conv2
                    .forward(&t1[..s1.len()], s1, out, Some(identity), true)
            }
        }
    }
}

pub(crate) struct FastResNet {
    pub stem: FastConv,
    pub blocks: Vec<FastBlock>,
    /// Four activation buffers, kept between calls.
    workspace: Mutex<[Vec<f32>; 4]>,
}

impl FastResNet {
    pub fn new(stem: FastConv, blocks: Vec<FastBlock>) -> Self {
        FastResNet {
            stem,
            blocks,
            workspace: Mutex::new(Default::default()),
        }
    }

    /// `x`: `[n, 3, h, w]` NCHW → average-pooled features `[n, C]`.
    pub fn forward(&self, x: &[f32], n: usize, h: usize, w: usize) -> Vec<f32> {
        let mut guard = self.workspace.lock().unwrap_or_else(|e| e.into_inner());
        let [cur, a, b, c] = &mut *guard;
        let mut ws = [std::mem::take(a), std::mem::take(b), std::mem::take(c)];
        let s = Shape { n, h, w, c: 3 };
        nchw_to_nhwc(x, s, cur);
        let s = self
            .stem
            .forward(&cur[..s.len()], s, &mut ws[0], None, true);
        let mut s = max_pool_3x3_s2_p1(&ws[0][..s.len()], s, cur);
        for block in &self.blocks {
            s = block.forward(&cur[..s.len()], s, &mut ws);
            std::mem::swap(cur, &mut ws[0]);
        }
        let pooled = global_avg_pool(&cur[..s.len()], s);
        [*a, *b, *c] = ws;
        pooled
    }
}

fn nchw_to_nhwc(x: &[f32], s: Shape, dst: &mut Vec<f32>) {
    assert_eq!(x.len(), s.len(), "input shape");
    dst.resize(s.len(), 0.0);
    let (h, w, c) = (s.h, s.w, s.c);
    dst[..s.len()]
        .par_chunks_mut(w * c)
        .enumerate()
        .for_each(|(line, out)| {
            let (b, y) = (line / h, line % h);
            for ch in 0..c {
                let src = &x[((b * c + ch) * h + y) * w..][..w];
                for (px, v) in src.iter().enumerate() {
                    out[px * c + ch] = *v;
                }
            }
        });
}

/// `MaxPool2d(3, stride 2, padding 1)` on non-negative input (after a ReLU),
/// where skipping the padding gives the same result as torch's -inf padding.
fn max_pool_3x3_s2_p1(x: &[f32], s: Shape, dst: &mut Vec<f32>) -> Shape {
    let o = Shape {
        n: s.n,
        h: (s.h - 1) / 2 + 1,
        w: (s.w - 1) / 2 + 1,
        c: s.c,
    };
    dst.resize(o.len(), 0.0);
    let c = s.c;
    dst[..o.len()]
        .par_chunks_mut(o.w * c)
        .enumerate()
        .for_each(|(line, out)| {
            let (b, oy) = (line / o.h, line % o.h);
            out.fill(0.0);
            for y in (2 * oy).saturating_sub(1)..(2 * oy + 2).min(s.h) {
                let row = &x[(b * s.h + y) * s.w * c..][..s.w * c];
                for (ox, px) in out.chunks_exact_mut(c).enumerate() {
                    for xx in (2 * ox).saturating_sub(1)..(2 * ox + 2).min(s.w) {
                        for (m, v) in px.iter_mut().zip(&row[xx * c..(xx + 1) * c]) {
                            *m = m.max(*v);
                        }
                    }
                }
            }
        });
    o
}

/// `AdaptiveAvgPool2d(1)` + flatten: NHWC → `[n, c]`.
fn global_avg_pool(x: &[f32], s: Shape) -> Vec<f32> {
    let mut out = vec![0f32; s.n * s.c];
    let hw = s.h * s.w;
    out.par_chunks_mut(s.c).enumerate().for_each(|(b, o)| {
        for px in x[b * hw * s.c..(b + 1) * hw * s.c].chunks_exact(s.c) {
            o.iter_mut().zip(px).for_each(|(o, v)| *o += v);
        }
        let inv = 1.0 / hw as f32;
        o.iter_mut().for_each(|o| *o *= inv);
    });
    out
}
