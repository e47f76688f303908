//! Element-wise code compiled for the widest vector unit the CPU has, and
//! sums in a fixed order that vectorises.

/// Runs `kernel` compiled for AVX-512 when the CPU has it. The crate is
/// built for baseline x86-64, where the element-wise loops would vectorise
/// with 4-wide SSE only; the matmuls (gemm) dispatch on their own. Only
/// element-wise code and fixed-order sums run here (no contraction into FMA,
/// no reassociation), so the bits are the same on every CPU.
#[inline(always)]
pub fn simd<R>(kernel: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f,avx512vl,avx2")]
        unsafe fn avx512<R>(kernel: impl FnOnce() -> R) -> R {
            kernel()
        }
        if std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512vl")
        {
            // SAFETY: the CPU has the features the function is compiled for.
            return unsafe { avx512(kernel) };
        }
    }
    kernel()
}

/// A sum in 16 interleaved lanes, then the lanes in order: a fixed order
/// (deterministic) that vectorises, unlike a plain left-to-right sum.
#[inline(always)]
pub fn lane_sum(values: impl Iterator<Item = f32>) -> f32 {
    let mut lanes = [0.0f32; 16];
    for (i, v) in values.enumerate() {
        lanes[i % 16] += v;
    }
    lanes.iter().sum()
}
