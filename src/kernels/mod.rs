//! The numeric kernels the encoders and the policies' learners share: element-wise
//! code compiled for AVX-512 where the CPU has it ([`simd`]), vectorised exp, erf,
//! GELU, softmax and LayerNorm rows ([`vecmath`]), the f32 matmuls ([`gemm`];
//! [`rowwise`] for acting's few rows) and Adam ([`adam`]). Nothing here imports
//! its users.

pub mod adam;
pub mod gemm;
pub mod rowwise;
mod simd;
pub mod vecmath;

pub use adam::Adam;
pub use simd::{lane_sum, simd};

/// PyTorch's `nn.LayerNorm` default.
pub const LAYER_NORM_EPS: f32 = 1e-5;

/// Deterministic values in [-1, 1) for the kernels' tests.
#[cfg(test)]
fn seeded(len: usize, seed: usize) -> Vec<f32> {
    (0..len)
        .map(|i| (((i + 31 * seed) * 7919) % 1000) as f32 / 500.0 - 1.0)
        .collect()
}
