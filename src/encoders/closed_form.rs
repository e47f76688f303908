//! Deterministic "closed-form" weights, the same formula as
//! scripts/fixtures/make_encoder_fixtures.py, so that an architecture can be
//! checked against its reference implementation without real weights, and so
//! that pipelines can be tested end to end with full-size models.
//!
//! For a tensor called `name` with `n` elements, element `i` is
//! `f32(offset + scale * (2 u_i - 1))` (computed in f64), where `u_i` in [0, 1)
//! comes from a splitmix64 hash of `fnv1a64(name) + (i + 1) * golden`. Integer
//! hashing is exact in both languages; a sine of the index would make every
//! weight matrix rank 2. `(scale, offset)` come from [`rule`].

use std::collections::BTreeMap;

use candle_core::{Device, Tensor};

const GOLDEN: u64 = 0x9E37_79B9_7F4A_7C15;

/// 64-bit FNV-1a of the name's UTF-8 bytes.
pub fn fnv1a64(name: &str) -> u64 {
    let mut h: u64 = 0xCBF2_9CE4_8422_2325;
    for byte in name.bytes() {
        h ^= u64::from(byte);
        h = h.wrapping_mul(0x0100_0000_01B3);
    }
    h
}

fn splitmix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// `(scale, offset)` of a tensor: sane BatchNorm statistics, fan-in scaled
/// weights, small biases, so that activations stay O(1) through deep models.
pub fn rule(name: &str, shape: &[usize]) -> (f64, f64) {
    let last = name.rsplit('.').next().unwrap_or(name);
    match last {
        "running_var" => (0.5, 1.0),
        "running_mean" => (0.1, 0.0),
        "bias" => (0.05, 0.0),
        "gamma" => (0.1, 0.3),
        "weight" if shape.len() == 1 => (0.1, 1.0),
        "weight" if shape.len() >= 2 && !name.contains("position_embedding") => {
            let fan_in: usize = shape[1..].iter().product();
            ((3.0 / fan_in as f64).sqrt(), 0.0)
        }
        _ => (0.2, 0.0),
    }
}

/// The closed-form values of tensor `name` with `shape`, row-major.
pub fn values(name: &str, shape: &[usize]) -> Vec<f32> {
    let (scale, offset) = rule(name, shape);
    let seed = fnv1a64(name);
    let n: usize = shape.iter().product();
    (0..n as u64)
        .map(|i| {
            let z = splitmix(seed.wrapping_add((i + 1).wrapping_mul(GOLDEN)));
            let u = (z >> 11) as f64 * (1.0 / (1u64 << 53) as f64);
            (offset + scale * (2.0 * u - 1.0)) as f32
        })
        .collect()
}

/// The closed-form tensor `name` with `shape` on the CPU.
pub fn tensor(name: &str, shape: &[usize]) -> candle_core::Result<Tensor> {
    Tensor::from_vec(values(name, shape), shape, &Device::Cpu)
}

/// Closed-form tensors for every `(name, shape)`.
pub fn state_dict(names: &[(String, Vec<usize>)]) -> candle_core::Result<BTreeMap<String, Tensor>> {
    names
        .iter()
        .map(|(name, shape)| Ok((name.clone(), tensor(name, shape)?)))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rule_keeps_batchnorm_variance_positive() {
        let v = values("layer1.0.bn1.running_var", &[64]);
        assert!(v.iter().all(|&x| (0.5..1.5).contains(&x)));
    }

    #[test]
    fn values_depend_on_name_and_index() {
        let a = values("a.weight", &[4, 4]);
        let b = values("b.weight", &[4, 4]);
        assert_ne!(a, b);
        assert_ne!(a[0], a[1]);
        let bound = (3.0f64 / 4.0).sqrt() as f32;
        assert!(a.iter().all(|x| x.abs() <= bound));
    }
}
