//! What trains a policy: the fused CPU path or candle on a device.

pub use crate::device::DeviceRequest;
use crate::Result;

/// Which implementation trains a policy. Recorded in `run.json` when it is not
/// the fused CPU path (older files, and every CPU run, have no such field).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Engine {
    /// The hand-fused forward/backward and Adam of `mlp.rs`: the CPU default,
    /// bit for bit the same for a seed whatever the thread count.
    #[default]
    FusedCpu,
    /// candle's autograd and optimiser on the CPU (checks the candle path).
    CandleCpu,
    /// candle's autograd and optimiser on the first CUDA GPU (`--features cuda`).
    CandleCuda,
}

impl std::fmt::Display for Engine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Engine::FusedCpu => "the fused CPU path",
            Engine::CandleCpu => "candle on the CPU",
            Engine::CandleCuda => "candle on CUDA",
        })
    }
}

impl Engine {
    pub fn is_fused_cpu(&self) -> bool {
        *self == Engine::FusedCpu
    }

    /// The engine for a device request: the fused path on the CPU, candle on a GPU.
    pub fn for_device(request: DeviceRequest) -> Result<Engine> {
        // `cuda` without a GPU is an error (from `is_gpu`), `auto` falls back to the CPU.
        Ok(if request.is_gpu()? {
            Engine::CandleCuda
        } else {
            Engine::FusedCpu
        })
    }

    /// The candle device of a candle engine (`None` for the fused path).
    pub fn candle_device(self) -> Result<Option<candle_core::Device>> {
        match self {
            Engine::FusedCpu => Ok(None),
            Engine::CandleCpu => Ok(Some(candle_core::Device::Cpu)),
            Engine::CandleCuda => DeviceRequest::Cuda.candle().map(Some),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_requests_take_the_fused_path_and_cuda_needs_the_feature() {
        assert_eq!(
            Engine::for_device(DeviceRequest::Cpu).unwrap(),
            Engine::FusedCpu
        );
        if !cfg!(feature = "cuda") {
            assert_eq!(
                Engine::for_device(DeviceRequest::Auto).unwrap(),
                Engine::FusedCpu
            );
            let error = Engine::for_device(DeviceRequest::Cuda)
                .unwrap_err()
                .to_string();
            assert!(error.contains("--features cuda"), "{error}");
        }
    }
}
