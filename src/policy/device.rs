//! What trains a policy: the fused CPU path or candle on a device.

use crate::{Error, Result};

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

/// What `pvrkit train --device` asks for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum DeviceRequest {
    /// A CUDA GPU when pvrkit is built with `--features cuda` and one answers, else the CPU.
    Auto,
    /// The CPU, with the fused fast path.
    Cpu,
    /// CUDA GPU 0, with candle (needs a build with `--features cuda`).
    Cuda,
}

impl std::fmt::Display for DeviceRequest {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            DeviceRequest::Auto => "auto",
            DeviceRequest::Cpu => "cpu",
            DeviceRequest::Cuda => "cuda",
        })
    }
}

impl Engine {
    pub fn is_fused_cpu(&self) -> bool {
        *self == Engine::FusedCpu
    }

    /// The engine for a device request: the fused path on the CPU, candle on a GPU.
    pub fn for_device(request: DeviceRequest) -> Result<Engine> {
        match request {
            DeviceRequest::Cpu => Ok(Engine::FusedCpu),
            DeviceRequest::Auto if cuda_answers() => Ok(Engine::CandleCuda),
            DeviceRequest::Auto => Ok(Engine::FusedCpu),
            DeviceRequest::Cuda => {
                Engine::CandleCuda.candle_device()?;
                Ok(Engine::CandleCuda)
            }
        }
    }

    /// The candle device of a candle engine (`None` for the fused path).
    pub fn candle_device(self) -> Result<Option<candle_core::Device>> {
        match self {
            Engine::FusedCpu => Ok(None),
            Engine::CandleCpu => Ok(Some(candle_core::Device::Cpu)),
            Engine::CandleCuda => cuda_device().map(Some),
        }
    }
}

#[cfg(feature = "cuda")]
fn cuda_device() -> Result<candle_core::Device> {
    candle_core::Device::new_cuda(0).map_err(|source| Error::DeviceUnavailable {
        device: "cuda".into(),
        reason: format!("no CUDA GPU 0 to train on ({source})"),
    })
}

#[cfg(not(feature = "cuda"))]
fn cuda_device() -> Result<candle_core::Device> {
    Err(Error::DeviceUnavailable {
        device: "cuda".into(),
        reason: "this pvrkit was built without CUDA; rebuild it with \
                 `cargo build --release --features cuda` (needs the CUDA toolkit)"
            .into(),
    })
}

fn cuda_answers() -> bool {
    cfg!(feature = "cuda") && cuda_device().is_ok()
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
