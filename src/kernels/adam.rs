//! Adam over one flat parameter buffer, as the policies' fused learners use it.

use rayon::prelude::*;

use super::simd;

/// Adam as PyTorch implements it (`torch.optim.Adam`, no weight decay, no
/// amsgrad), over the flat parameter buffer.
#[derive(Clone, Debug)]
pub struct Adam {
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    step: i32,
    m: Vec<f32>,
    v: Vec<f32>,
}

impl Adam {
    /// β = (0.9, 0.999), ε = 1e-8: PyTorch's defaults.
    pub fn new(lr: f32, parameters: usize) -> Self {
        Adam {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            step: 0,
            m: vec![0.0; parameters],
            v: vec![0.0; parameters],
        }
    }

    pub fn update(&mut self, params: &mut [f32], grads: &[f32], threads: usize) {
        self.step += 1;
        let bias1 = 1.0 - self.beta1.powi(self.step);
        let bias2_sqrt = (1.0 - self.beta2.powi(self.step)).sqrt();
        let step_size = self.lr / bias1;
        let (b1, b2, eps) = (self.beta1, self.beta2, self.eps);
        // Zipped iterators (no bounds checks) so the loop vectorises.
        let update = |p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]| {
            for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
                *m = b1 * *m + (1.0 - b1) * g;
                *v = b2 * *v + (1.0 - b2) * g * g;
                *p -= step_size * *m / (v.sqrt() / bias2_sqrt + eps);
            }
        };
        if threads > 1 {
            // Element-wise: the chunking cannot change a single bit of the result.
            const CHUNK: usize = 1 << 14;
            params
                .par_chunks_mut(CHUNK)
                .zip(grads.par_chunks(CHUNK))
                .zip(
                    self.m
                        .par_chunks_mut(CHUNK)
                        .zip(self.v.par_chunks_mut(CHUNK)),
                )
                .for_each(|((p, g), (m, v))| {
                    simd(
                        #[inline(always)]
                        || update(p, g, m, v),
                    )
                });
        } else {
            simd(
                #[inline(always)]
                || update(params, grads, &mut self.m, &mut self.v),
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adam_matches_the_pytorch_update() {
        // Step 1 moves every parameter by exactly lr against its gradient's sign (m̂/√v̂ = ±1).
        let mut adam = Adam::new(0.1, 2);
        let mut p = vec![1.0f32, -2.0];
        adam.update(&mut p, &[0.5, -0.25], 1);
        assert!(
            (p[0] - 0.9).abs() < 1e-6 && (p[1] + 1.9).abs() < 1e-6,
            "{p:?}"
        );
        adam.update(&mut p, &[0.1, 0.3], 1);
        // Step 2 by hand: m = 0.9 m + 0.1 g, v = 0.999 v + 0.001 g², p -= lr m̂ / (√v̂ + ε).
        let by_hand = |g1: f64, g2: f64, p0: f64| {
            let m = 0.9 * (0.1 * g1) + 0.1 * g2;
            let v = 0.999 * (0.001 * g1 * g1) + 0.001 * g2 * g2;
            let (mh, vh) = (m / (1.0 - 0.81), v / (1.0 - 0.999f64.powi(2)));
            p0 - 0.1 * g1.signum() - 0.1 * mh / (vh.sqrt() + 1e-8)
        };
        assert!((f64::from(p[0]) - by_hand(0.5, 0.1, 1.0)).abs() < 1e-6);
        assert!((f64::from(p[1]) - by_hand(-0.25, 0.3, -2.0)).abs() < 1e-6);
    }
}
