//! The few tensor operations the encoders share, in one place so that their
//! CPU fast paths can be swapped in without touching the models.

use super::placement::{Place, Placement};
use candle_core::{Tensor, D};

/// A 2-D convolution (square kernel, no dilation or groups) with optional bias,
/// fused with a residual add and a ReLU where the models need them.
pub struct Conv2d {
    weight: Tensor,
    bias: Option<Tensor>,
    stride: usize,
    padding: usize,
}

impl Conv2d {
    pub fn new(
        weight: Tensor,
        bias: Option<Tensor>,
        stride: usize,
        padding: usize,
        at: &Placement,
    ) -> candle_core::Result<Self> {
        let out = weight.dim(0)?;
        Ok(Conv2d {
            weight: weight.place(at)?,
            bias: bias
                .map(|b| b.reshape((1, out, 1, 1))?.place(at))
                .transpose()?,
            stride,
            padding,
        })
    }

    /// `relu(conv(x) + bias + residual)` (each part optional), NCHW.
    pub fn forward(
        &self,
        x: &Tensor,
        residual: Option<&Tensor>,
        relu: bool,
    ) -> candle_core::Result<Tensor> {
        let mut y = x.conv2d(&self.weight, self.padding, self.stride, 1, 1)?;
        if let Some(b) = &self.bias {
            y = y.broadcast_add(b)?;
        }
        if let Some(r) = residual {
            y = (y + r)?;
        }
        if relu {
            y = y.relu()?;
        }
        Ok(y)
    }
}

/// `MaxPool2d(3, stride 2, padding 1)` on non-negative input (after a ReLU),
/// where zero padding gives the same result as torch's -inf padding.
pub fn max_pool_3x3_s2_p1(x: &Tensor) -> candle_core::Result<Tensor> {
    x.pad_with_zeros(2, 1, 1)?
        .pad_with_zeros(3, 1, 1)?
        .max_pool2d_with_stride(3, 2)
}

/// `AdaptiveAvgPool2d(1)` + flatten: [N, C, H, W] → [N, C].
pub fn global_avg_pool(x: &Tensor) -> candle_core::Result<Tensor> {
    x.flatten_from(2)?.mean(D::Minus1)
}
