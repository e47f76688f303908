//! Vectorisable element-wise kernels for the CPU fast paths: GELU (erf and
//! quick), softmax rows (their exponentials and sums) and LayerNorm rows.
//!
//! libm's `erff`/`expf` are scalar calls and float sums are sequential, so
//! these loops don't vectorise as written in the obvious way; here `exp` and
//! `erf` are branch-free polynomials and sums use 16 independent accumulators.
//! The crate is built for baseline x86-64 (SSE2), so each kernel is also
//! compiled for AVX-512 and AVX2+FMA and picked at run time.
//!
//! Accuracy: `exp` is Cephes' `expf` polynomial (≈ 2 ulp); `erf` is Eigen's
//! rational approximation (absolute error a few 1e-7, checked against libm
//! below; the parity bound is 1e-4 of the output's scale).

/// Defines `fn $name` whose body is compiled three times (AVX-512, AVX2+FMA,
/// baseline) and chosen by the CPU's features.
macro_rules! dispatch {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($a:ident: $t:ty),*) $(-> $r:ty)? $body:block) => {
        $(#[$m])*
        $vis fn $name($($a: $t),*) $(-> $r)? {
            #[inline(always)]
            fn body($($a: $t),*) $(-> $r)? $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx2,fma")]
                unsafe fn v4($($a: $t),*) $(-> $r)? { body($($a),*) }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn v3($($a: $t),*) $(-> $r)? { body($($a),*) }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU has the features v4 is compiled for.
                    return unsafe { v4($($a),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                {
                    // SAFETY: as above, for v3.
                    return unsafe { v3($($a),*) };
                }
            }
            body($($a),*)
        }
    };
}

/// `e^x` for x in [-87.3, 88.3] (clamped outside: softmax and sigmoid only
/// need it to saturate).
#[inline(always)]
pub(crate) fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.3, 88.3);
    // x = n ln2 + r, |r| <= ln2 / 2; ln2 in two parts so that n ln2 is exact enough.
    let n = (x * std::f32::consts::LOG2_E + 0.5).floor();
    let r = x - n * 0.693_359_4 + n * 2.121_944_4e-4;
    let p = ((((1.987_569_1e-4 * r + 1.398_2e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let y = 1.0 + r + r * r * p;
    // 2^n from the bits of n + 127 + 1.5·2^23: the low mantissa bits of that sum are the
    // integer n + 127 (in 1..=254 after the clamp), shifted into the exponent. `n as i32`
    // would be a saturating cast, which the compiler does lane by lane.
    y * f32::from_bits((n + (127.0 + 12_582_912.0)).to_bits() << 23)
}

/// Eigen's (and XLA's) rational approximation: odd degree-13 numerator over
/// an even degree-8 denominator in x, on x clamped to [-4, 4] where erf is
/// ±1 in f32. No `exp`, one division.
#[inline(always)]
pub(crate) fn erf(x: f32) -> f32 {
    let x = x.clamp(-4.0, 4.0);
    let x2 = x * x;
    let p = ((((((-2.726_142_3e-10 * x2 + 2.770_681_4e-8) * x2 - 2.101_024e-6) * x2
        - 5.692_506_4e-5)
        * x2
        - 7.349_906_3e-4)
        * x2
        - 2.954_6e-3)
        * x2
        - 1.609_603_3e-2)
        * x;
    let q = (((-1.456_607_2e-5 * x2 - 2.133_740_6e-4) * x2 - 1.682_827e-3) * x2 - 7.373_329e-3)
        * x2
        - 1.426_473_9e-2;
    p / q
}

/// A sum whose 16 partial sums the compiler keeps in vector lanes.
#[inline(always)]
fn sum(v: &[f32]) -> f32 {
    let mut acc = [0f32; 16];
    let chunks = v.chunks_exact(16);
    let rest = chunks.remainder().iter().sum::<f32>();
    for c in chunks {
        for (a, x) in acc.iter_mut().zip(c) {
            *a += x;
        }
    }
    acc.iter().sum::<f32>() + rest
}

#[inline(always)]
fn max(v: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; 16];
    let chunks = v.chunks_exact(16);
    let rest = chunks
        .remainder()
        .iter()
        .copied()
        .fold(f32::NEG_INFINITY, f32::max);
    for c in chunks {
        for (a, x) in acc.iter_mut().zip(c) {
            *a = a.max(*x);
        }
    }
    acc.iter().copied().fold(rest, f32::max)
}

dispatch! {
    /// `v = v * Φ(v)`, GELU with the exact (erf) form, as torch's default.
    pub(crate) fn gelu_erf(v: &mut [f32]) {
        for x in v {
            *x = 0.5 * *x * (1.0 + erf(*x * std::f32::consts::FRAC_1_SQRT_2));
        }
    }
}

dispatch! {
    /// `v = 0.5 v (1 + tanh(√(2/π) (v + 0.044715 v³)))`, GELU's tanh form (HF's
    /// `gelu_fast`, ViViT), computed as `v · sigmoid(2u)`.
    pub(crate) fn gelu_tanh(v: &mut [f32]) {
        for x in v {
            let u = 0.797_884_56 * (*x + 0.044_715 * *x * *x * *x);
            *x /= 1.0 + exp(-2.0 * u);
        }
    }
}

dispatch! {
    /// `v = v * sigmoid(1.702 v)` (CLIP's QuickGELU).
    pub(crate) fn quick_gelu(v: &mut [f32]) {
        for x in v {
            *x /= 1.0 + exp(-1.702 * *x);
        }
    }
}

dispatch! {
    /// Softmax of each `t`-long row of `scores` without its division: the row
    /// becomes `e^(v - max)` and `inv_sums[i]` its `1 / Σ`, which the caller
    /// applies to the far smaller product with V (one pass over the row less).
    pub(crate) fn exp_rows(scores: &mut [f32], t: usize, inv_sums: &mut [f32]) {
        for (r, inv) in scores.chunks_exact_mut(t).zip(inv_sums.iter_mut()) {
            let m = max(r);
            let mut acc = [0f32; 16];
            let mut chunks = r.chunks_exact_mut(16);
            for c in &mut chunks {
                for (a, v) in acc.iter_mut().zip(c.iter_mut()) {
                    *v = exp(*v - m);
                    *a += *v;
                }
            }
            let mut total = 0.0;
            for v in chunks.into_remainder() {
                *v = exp(*v - m);
                total += *v;
            }
            *inv = 1.0 / (acc.iter().sum::<f32>() + total);
        }
    }
}

dispatch! {
    /// `out = (row - mean) / sqrt(var + eps) * weight + bias` (biased variance, as torch).
    pub(crate) fn layer_norm_row(row: &[f32], weight: &[f32], bias: &[f32], eps: f32, out: &mut [f32]) {
        let n = row.len() as f32;
        let mean = sum(row) / n;
        for (o, v) in out.iter_mut().zip(row) {
            *o = (v - mean) * (v - mean);
        }
        let inv = 1.0 / (sum(out) / n + eps).sqrt();
        for ((o, v), (w, b)) in out.iter_mut().zip(row).zip(weight.iter().zip(bias)) {
            *o = (v - mean) * inv * w + b;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kernels_match_libm() {
        let xs: Vec<f32> = (-4000..=4000).map(|i| i as f32 * 0.0025).collect();
        let mut g = xs.clone();
        gelu_erf(&mut g);
        for (x, g) in xs.iter().zip(&g) {
            let want = 0.5 * x * (1.0 + libm_erf(x * std::f32::consts::FRAC_1_SQRT_2));
            assert!(
                (g - want).abs() <= 2e-6 * x.abs().max(1.0),
                "gelu({x}) = {g}, want {want}"
            );
        }
        let mut q = xs.clone();
        quick_gelu(&mut q);
        for (x, q) in xs.iter().zip(&q) {
            let want = x / (1.0 + (-1.702 * x).exp());
            assert!(
                (q - want).abs() <= 1e-6 * x.abs().max(1.0),
                "quick_gelu({x})"
            );
        }
        let mut t = xs.clone();
        gelu_tanh(&mut t);
        for (x, t) in xs.iter().zip(&t) {
            let u = 0.797_884_56f64 * (f64::from(*x) + 0.044_715 * f64::from(*x).powi(3));
            let want = (0.5 * f64::from(*x) * (1.0 + u.tanh())) as f32;
            assert!(
                (t - want).abs() <= 2e-6 * x.abs().max(1.0),
                "gelu_tanh({x}) = {t}, want {want}"
            );
        }
        for x in &xs {
            let (got, want) = (erf(*x), libm_erf(*x));
            assert!((got - want).abs() <= 5e-7, "erf({x}) = {got}, want {want}");
        }
        // The whole unclamped range, densely: every exponent 2^n the bit trick builds.
        for i in -8730..=8830 {
            let x = i as f32 * 0.01;
            let (got, want) = (exp(x), f64::from(x).exp());
            assert!(
                (f64::from(got) - want).abs() <= 1e-6 * want,
                "exp({x}) = {got}, want {want}"
            );
        }
        for (x, at) in [(-1e4f32, -87.3f32), (f32::NEG_INFINITY, -87.3), (1e4, 88.3)] {
            assert_eq!(exp(x), exp(at), "exp({x}) saturates");
        }
        let mut s: Vec<f32> = (0..2 * 197)
            .map(|i| ((i * 37) % 101) as f32 * 0.1 - 5.0)
            .collect();
        let want: Vec<f32> = s
            .chunks(197)
            .flat_map(|r| {
                let m = r.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let e: Vec<f32> = r.iter().map(|v| (v - m).exp()).collect();
                let total: f32 = e.iter().sum();
                e.into_iter().map(move |v| v / total)
            })
            .collect();
        let mut inv = [0f32; 2];
        exp_rows(&mut s, 197, &mut inv);
        for (i, (a, b)) in s.iter().zip(&want).enumerate() {
            let a = a * inv[i / 197];
            assert!((a - b).abs() <= 1e-6, "softmax {a} vs {b}");
        }
    }

    fn libm_erf(x: f32) -> f32 {
        candle_core::cpu::erf::erf_f32(x)
    }
}
