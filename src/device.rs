//! Which device a stage runs on: the `--device cpu|cuda|auto` of `encode`,
//! `train` and `evaluate`, a study's `[device]` table, and the candle device
//! each becomes. Every stage asks here, so a missing GPU reads the same
//! everywhere: not built with CUDA, no driver, or no device.

use crate::{Error, Result};

/// What a user asks a stage to run on.
#[derive(
    Clone,
    Copy,
    Debug,
    Default,
    PartialEq,
    Eq,
    clap::ValueEnum,
    serde::Serialize,
    serde::Deserialize,
)]
#[serde(rename_all = "kebab-case")]
pub enum DeviceRequest {
    /// A CUDA GPU when pvrkit is built with `--features cuda` and one answers, else the CPU.
    Auto,
    /// The CPU (the fast CPU paths).
    #[default]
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

impl DeviceRequest {
    /// The candle device this request runs on: an error that says what is
    /// missing when CUDA is asked for and cannot be had.
    pub fn candle(self) -> Result<candle_core::Device> {
        match self {
            DeviceRequest::Cpu => Ok(candle_core::Device::Cpu),
            DeviceRequest::Cuda => cuda_device(),
            DeviceRequest::Auto => Ok(cuda_device().unwrap_or(candle_core::Device::Cpu)),
        }
    }

    /// Whether the request resolves to a GPU here.
    pub fn is_gpu(self) -> Result<bool> {
        Ok(self.candle()?.is_cuda())
    }
}

/// The name a device is recorded under in timings and run records.
pub fn name(device: &candle_core::Device) -> &'static str {
    if device.is_cuda() {
        "cuda:0"
    } else {
        "cpu"
    }
}

#[cfg(feature = "cuda")]
fn cuda_device() -> Result<candle_core::Device> {
    candle_core::Device::new_cuda(0).map_err(|source| Error::DeviceUnavailable {
        device: "cuda".into(),
        reason: explain_cuda_error(&source.to_string()),
    })
}

#[cfg(not(feature = "cuda"))]
fn cuda_device() -> Result<candle_core::Device> {
    Err(Error::DeviceUnavailable {
        device: "cuda".into(),
        reason: NOT_BUILT.into(),
    })
}

/// Why `--device cuda` fails in a build without the feature.
pub const NOT_BUILT: &str = "this pvrkit was built without CUDA; build the one with CUDA \
     (`--features cuda`) by `bash scripts/build-cuda.sh` (README, \"On a GPU\")";

/// The driver's error in words a user can act on (the driver's own text
/// follows: its first line, without the backtrace candle appends under
/// RUST_BACKTRACE).
#[cfg_attr(not(feature = "cuda"), allow(dead_code))]
fn explain_cuda_error(driver: &str) -> String {
    let driver = driver.lines().next().unwrap_or_default().trim_end();
    let what = if driver.contains("NO_DEVICE") {
        "the CUDA driver answers but sees no GPU (check CUDA_VISIBLE_DEVICES and nvidia-smi)"
    } else if driver.contains("INSUFFICIENT_DRIVER") || driver.contains("UNSUPPORTED_PTX") {
        "the NVIDIA driver is older than the CUDA 13.0 this pvrkit was built for"
    } else if driver.contains("STUB_LIBRARY") {
        "the libcuda.so.1 loaded is a link stub, not the NVIDIA driver's (check LD_LIBRARY_PATH)"
    } else if driver.contains("libcuda") || driver.contains("NOT_INITIALIZED") {
        "no NVIDIA driver (libcuda.so.1) could be loaded"
    } else {
        "no CUDA GPU 0"
    };
    format!("{what} ({driver})")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_is_the_cpu_and_cuda_says_what_is_missing() {
        assert!(DeviceRequest::Cpu.candle().unwrap().is_cpu());
        if !cfg!(feature = "cuda") {
            assert!(DeviceRequest::Auto.candle().unwrap().is_cpu());
            let error = DeviceRequest::Cuda.candle().unwrap_err().to_string();
            assert!(error.contains("built without CUDA"), "{error}");
            assert!(error.contains("--features cuda"), "{error}");
        }
    }

    #[test]
    fn driver_errors_name_what_is_missing() {
        let no_gpu =
            explain_cuda_error("DriverError(CUDA_ERROR_NO_DEVICE, \"no CUDA-capable device\")");
        assert!(
            no_gpu.starts_with("the CUDA driver answers but sees no GPU"),
            "{no_gpu}"
        );
        assert!(no_gpu.contains("CUDA_ERROR_NO_DEVICE"), "{no_gpu}");
        let old = explain_cuda_error("CUDA_ERROR_UNSUPPORTED_PTX_VERSION");
        assert!(old.contains("older than the CUDA 13.0"), "{old}");
        let stub = explain_cuda_error("DriverError(CUDA_ERROR_STUB_LIBRARY, \"\")\n   0: bt\n");
        assert!(stub.contains("link stub"), "{stub}");
        assert!(!stub.contains("bt"), "no backtrace: {stub}");
    }

    #[test]
    fn requests_read_as_the_cli_and_study_files_write_them() {
        let read: DeviceRequest = serde_json::from_str("\"cuda\"").unwrap();
        assert_eq!(read, DeviceRequest::Cuda);
        assert_eq!(DeviceRequest::default(), DeviceRequest::Cpu);
        assert_eq!(DeviceRequest::Auto.to_string(), "auto");
    }
}
