//! Tail probabilities of the normal and Student t distributions, and the
//! special functions under them: log-gamma, the regularized incomplete beta
//! function and the regularized upper incomplete gamma function.
//!
//! Everything is written out here (no statistics crate) so the accuracy is
//! known: on every SciPy fixture the p-values agree to a relative 1e-11 or
//! better, far inside the 1e-6 the tests ask for.

use crate::{Error, Result};

/// Relative accuracy at which the continued fractions stop.
const EPS: f64 = 1e-16;
/// Keeps Lentz's algorithm away from division by zero.
const TINY: f64 = 1e-300;

/// ln Γ(x) for x > 0 (Lanczos approximation, g = 7, nine terms; reflection
/// below 0.5).
pub fn ln_gamma(x: f64) -> f64 {
    const G: f64 = 7.0;
    const COEFFICIENTS: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        // Γ(x) Γ(1 − x) = π / sin(π x)
        let pi = std::f64::consts::PI;
        return (pi / (pi * x).sin()).abs().ln() - ln_gamma(1.0 - x);
    }
    let z = x - 1.0;
    let mut sum = COEFFICIENTS[0];
    for (i, c) in COEFFICIENTS.iter().enumerate().skip(1) {
        sum += c / (z + i as f64);
    }
    let t = z + G + 0.5;
    0.5 * (2.0 * std::f64::consts::PI).ln() + (z + 0.5) * t.ln() - t + sum.ln()
}

/// ln B(a, b) = ln Γ(a) + ln Γ(b) − ln Γ(a + b).
///
/// For large arguments the three log-gammas are huge and nearly cancel, so
/// there the difference is taken inside Stirling's series instead.
pub fn ln_beta(a: f64, b: f64) -> f64 {
    const LARGE: f64 = 10.0;
    let (small, large) = if a < b { (a, b) } else { (b, a) };
    if large < LARGE {
        return ln_gamma(a) + ln_gamma(b) - ln_gamma(a + b);
    }
    let sum = small + large;
    // (L − ½)·ln(L / (L + s)) with ln(L/(L+s)) = −ln(1 + s/L).
    let large_term = -(large - 0.5) * (small / large).ln_1p();
    if small < LARGE {
        // ln Γ(s) + [ln Γ(L) − ln Γ(L + s)]
        ln_gamma(small) + large_term - small * sum.ln() + small + stirling_correction(large)
            - stirling_correction(sum)
    } else {
        0.5 * (2.0 * std::f64::consts::PI).ln() - 0.5 * sum.ln()
            + large_term
            + (small - 0.5) * (small / sum).ln()
            + stirling_correction(small)
            + stirling_correction(large)
            - stirling_correction(sum)
    }
}

/// ln Γ(x) − [(x − ½) ln x − x + ½ ln 2π], for x ≥ 10 (Stirling's series;
/// the first omitted term is below 1e-15 there).
fn stirling_correction(x: f64) -> f64 {
    let inv = 1.0 / x;
    let inv2 = inv * inv;
    inv * (1.0 / 12.0
        + inv2
            * (-1.0 / 360.0
                + inv2 * (1.0 / 1260.0 + inv2 * (-1.0 / 1680.0 + inv2 * (1.0 / 1188.0)))))
}

/// The regularized incomplete beta function I_x(a, b), given both x and
/// y = 1 − x so that callers holding y exactly (a small tail) lose nothing to
/// the subtraction.
pub fn reg_inc_beta(a: f64, b: f64, x: f64, y: f64) -> Result<f64> {
    debug_assert!(a > 0.0 && b > 0.0 && (0.0..=1.0).contains(&x));
    if x <= 0.0 {
        return Ok(0.0);
    }
    if y <= 0.0 {
        return Ok(1.0);
    }
    // ln of the one small argument via ln_1p of the other keeps a·ln x exact
    // when a is large (a t-test with many pairs) and x is near 1.
    let ln_x = if x > 0.5 { (-y).ln_1p() } else { x.ln() };
    let ln_y = if y > 0.5 { (-x).ln_1p() } else { y.ln() };
    let ln_front = a * ln_x + b * ln_y - ln_beta(a, b);
    // The continued fraction converges fast only below the mean; use the
    // symmetry I_x(a, b) = 1 − I_y(b, a) above it.
    if x < (a + 1.0) / (a + b + 2.0) {
        Ok(ln_front.exp() * beta_continued_fraction(a, b, x)? / a)
    } else {
        Ok(1.0 - ln_front.exp() * beta_continued_fraction(b, a, y)? / b)
    }
}

/// The continued fraction of I_x(a, b) (modified Lentz), for x < (a+1)/(a+b+2).
fn beta_continued_fraction(a: f64, b: f64, x: f64) -> Result<f64> {
    // Convergence takes O(sqrt(max(a, b))) terms; the cap is far above that.
    let max_terms = 1_000 + 100 * (a.max(b).sqrt() as usize);
    let qab = a + b;
    let qap = a + 1.0;
    let qam = a - 1.0;
    let mut c = 1.0;
    let mut d = 1.0 - qab * x / qap;
    if d.abs() < TINY {
        d = TINY;
    }
    d = 1.0 / d;
    let mut h = d;
    for m in 1..=max_terms {
        let m = m as f64;
        let m2 = 2.0 * m;
        // Even step.
        let aa = m * (b - m) * x / ((qam + m2) * (a + m2));
        d = 1.0 + aa * d;
        if d.abs() < TINY {
            d = TINY;
        }
        c = 1.0 + aa / c;
        if c.abs() < TINY {
            c = TINY;
        }
        d = 1.0 / d;
        h *= d * c;
        // Odd step.
        let aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2));
        d = 1.0 + aa * d;
        if d.abs() < TINY {
            d = TINY;
        }
        c = 1.0 + aa / c;
        if c.abs() < TINY {
            c = TINY;
        }
        d = 1.0 / d;
        let delta = d * c;
        h *= delta;
        if (delta - 1.0).abs() < EPS {
            return Ok(h);
        }
    }
    Err(Error::NumericalFailure {
        function: "regularized incomplete beta",
        reason: format!("continued fraction did not converge for a={a}, b={b}, x={x}"),
    })
}

/// The regularized upper incomplete gamma function Q(a, x) = Γ(a, x) / Γ(a).
pub fn reg_upper_gamma(a: f64, x: f64) -> Result<f64> {
    debug_assert!(a > 0.0 && x >= 0.0);
    if x == 0.0 {
        return Ok(1.0);
    }
    let ln_front = -x + a * x.ln() - ln_gamma(a);
    if x < a + 1.0 {
        // Series for P(a, x); Q = 1 − P loses only absolute accuracy, and Q
        // is not small here.
        let mut term = 1.0 / a;
        let mut sum = term;
        let mut ap = a;
        for _ in 0..10_000 {
            ap += 1.0;
            term *= x / ap;
            sum += term;
            if term.abs() < sum.abs() * EPS {
                return Ok(1.0 - sum * ln_front.exp());
            }
        }
        Err(Error::NumericalFailure {
            function: "regularized incomplete gamma",
            reason: format!("series did not converge for a={a}, x={x}"),
        })
    } else {
        // Continued fraction for Q (modified Lentz).
        let mut b = x + 1.0 - a;
        let mut c = 1.0 / TINY;
        let mut d = 1.0 / b;
        let mut h = d;
        for i in 1..10_000 {
            let an = -(i as f64) * (i as f64 - a);
            b += 2.0;
            d = an * d + b;
            if d.abs() < TINY {
                d = TINY;
            }
            c = b + an / c;
            if c.abs() < TINY {
                c = TINY;
            }
            d = 1.0 / d;
            let delta = d * c;
            h *= delta;
            if (delta - 1.0).abs() < EPS {
                return Ok(ln_front.exp() * h);
            }
        }
        Err(Error::NumericalFailure {
            function: "regularized incomplete gamma",
            reason: format!("continued fraction did not converge for a={a}, x={x}"),
        })
    }
}

/// Two-sided p-value of a standard normal statistic: P(|Z| ≥ |z|).
///
/// Uses erfc(|z|/√2) = Q(1/2, z²/2), so tiny tails keep their relative accuracy.
pub fn normal_two_sided_p(z: f64) -> Result<f64> {
    if z.is_infinite() {
        return Ok(0.0);
    }
    reg_upper_gamma(0.5, 0.5 * z * z)
}

/// Two-sided p-value of a Student t statistic with `df` degrees of freedom:
/// P(|T| ≥ |t|) = I_{df/(df+t²)}(df/2, 1/2).
pub fn student_t_two_sided_p(t: f64, df: f64) -> Result<f64> {
    if t.is_infinite() {
        return Ok(0.0);
    }
    let t2 = t * t;
    let x = df / (df + t2);
    let y = t2 / (df + t2);
    reg_inc_beta(0.5 * df, 0.5, x, y)
}

/// Standard normal CDF Φ(x), from the same erfc as [`normal_two_sided_p`].
fn normal_cdf(x: f64) -> Result<f64> {
    let tail = 0.5 * normal_two_sided_p(x)?;
    Ok(if x < 0.0 { tail } else { 1.0 - tail })
}

/// The standard normal quantile Φ⁻¹(p) for 0 < p < 1 (`scipy.stats.norm.ppf`).
///
/// Acklam's rational approximation (relative error 1.2e-9), then two Halley
/// steps on Φ(x) − p, which bring it to double precision.
pub fn normal_quantile(p: f64) -> Result<f64> {
    if !(p > 0.0 && p < 1.0) {
        return Err(Error::InvalidArgument(format!(
            "normal quantile: the probability must be strictly between 0 and 1, got {p}"
        )));
    }
    const A: [f64; 6] = [
        -3.969683028665376e+01,
        2.209460984245205e+02,
        -2.759285104469687e+02,
        1.38357751867269e+02,
        -3.066479806614716e+01,
        2.506628277459239e+00,
    ];
    const B: [f64; 5] = [
        -5.447609879822406e+01,
        1.615858368580409e+02,
        -1.556989798598866e+02,
        6.680131188771972e+01,
        -1.328068155288572e+01,
    ];
    const C: [f64; 6] = [
        -7.784894002430293e-03,
        -3.223964580411365e-01,
        -2.400758277161838e+00,
        -2.549732539343734e+00,
        4.374664141464968e+00,
        2.938163982698783e+00,
    ];
    const D: [f64; 4] = [
        7.784695709041462e-03,
        3.224671290700398e-01,
        2.445134137142996e+00,
        3.754408661907416e+00,
    ];
    const P_LOW: f64 = 0.02425;
    let tail = |q: f64| {
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    };
    // Work in the lower half: 1 − p is exact there (p ≥ 1/2), while Φ(x) − p
    // near 1 would lose the tail to cancellation. Φ⁻¹(p) = −Φ⁻¹(1 − p).
    if p > 0.5 {
        return Ok(-normal_quantile(1.0 - p)?);
    }
    let mut x = if p < P_LOW {
        tail((-2.0 * p.ln()).sqrt())
    } else {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    };
    for _ in 0..2 {
        let e = normal_cdf(x)? - p;
        let u = e * (2.0 * std::f64::consts::PI).sqrt() * (0.5 * x * x).exp();
        x -= u / (1.0 + 0.5 * x * u);
    }
    Ok(x)
}

#[cfg(test)]
mod tests {

    #[test]
    fn normal_quantile_known_values() {
        // scipy.stats.norm.ppf
        assert!((normal_quantile(0.975).unwrap() - 1.959963984540054).abs() < 1e-14);
        assert!((normal_quantile(0.5).unwrap()).abs() < 1e-15);
        assert!((normal_quantile(0.001).unwrap() + 3.090232306167813).abs() < 1e-13);
        assert!(normal_quantile(0.0).is_err() && normal_quantile(1.0).is_err());
        assert!(normal_quantile(f64::NAN).is_err());
    }
    use super::*;

    fn close(actual: f64, expected: f64, rel: f64) {
        let err = (actual - expected).abs() / expected.abs().max(1e-300);
        assert!(
            err <= rel,
            "{actual} vs {expected} (relative error {err:e})"
        );
    }

    #[test]
    fn ln_gamma_matches_known_values() {
        // Values from Python's math.lgamma.
        close(ln_gamma(0.5), 0.5723649429247004, 1e-14);
        close(ln_gamma(1.5), -0.12078223763524543, 1e-13);
        close(ln_gamma(3.0), std::f64::consts::LN_2, 1e-14);
        close(ln_gamma(10.0), 12.801827480081467, 1e-14);
        close(ln_gamma(100.5), 361.4355404677776, 1e-14);
        close(ln_gamma(5000.0), 37582.626315685346, 1e-14);
        close(ln_gamma(0.1), 2.2527126517342055, 1e-14);
    }

    #[test]
    fn normal_tail_matches_known_values() {
        // 2 * scipy.stats.norm.sf(z)
        close(normal_two_sided_p(1.959963984540054).unwrap(), 0.05, 1e-13);
        close(normal_two_sided_p(0.0).unwrap(), 1.0, 1e-15);
        close(normal_two_sided_p(0.3).unwrap(), 0.7641771556220948, 1e-13);
        close(
            normal_two_sided_p(-3.0).unwrap(),
            0.0026997960632601866,
            1e-13,
        );
        close(
            normal_two_sided_p(8.5).unwrap(),
            1.89590696444065e-17,
            1e-12,
        );
    }

    #[test]
    fn student_t_tail_matches_known_values() {
        // 2 * scipy.stats.t.sf(t, df)
        close(
            student_t_two_sided_p(2.0, 5.0).unwrap(),
            0.10193947882985835,
            1e-13,
        );
        close(
            student_t_two_sided_p(-0.1, 3.0).unwrap(),
            0.9266523488008059,
            1e-13,
        );
        close(
            student_t_two_sided_p(12.0, 59.0).unwrap(),
            1.8004065386783144e-17,
            1e-11,
        );
        close(student_t_two_sided_p(1.0, 1.0).unwrap(), 0.5, 1e-14);
        close(
            student_t_two_sided_p(0.01, 1e6).unwrap(),
            0.9920212893655476,
            1e-12,
        );
        assert_eq!(student_t_two_sided_p(f64::INFINITY, 4.0).unwrap(), 0.0);
    }

    #[test]
    fn ln_beta_agrees_across_its_branches() {
        // Direct log-gammas are accurate near the switch point.
        for &(a, b) in &[(10.0, 0.5), (10.5, 10.0), (12.0, 3.0), (30.0, 30.0)] {
            let direct = ln_gamma(a) + ln_gamma(b) - ln_gamma(a + b);
            close(ln_beta(a, b), direct, 1e-13);
        }
        // B(a, 1) = 1/a exactly.
        close(ln_beta(5e5, 1.0), -(5e5f64).ln(), 1e-15);
    }

    #[test]
    fn incomplete_beta_is_symmetric() {
        for &(a, b, x) in &[(0.5, 0.5, 0.3), (2.5, 7.0, 0.9), (30.0, 0.5, 0.99)] {
            let left = reg_inc_beta(a, b, x, 1.0 - x).unwrap();
            let right = reg_inc_beta(b, a, 1.0 - x, x).unwrap();
            close(left + right, 1.0, 1e-14);
        }
    }
}
