//! Where and in what precision an encoder runs: candle's device and the
//! dtype of its weights and activations. f32 on the CPU takes the families'
//! fast paths; anything else runs the same model in candle ops, so the GPU's
//! code is the CPU's candle path, tested here on the CPU.

use candle_core::{DType, Device, Tensor};

/// The precision of an encoder's weights and activations (`--dtype`).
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
pub enum Precision {
    /// 32-bit floats: what every cache was made with before `--dtype`.
    #[default]
    F32,
    /// bfloat16: the GPU's fast path (8 bits of mantissa).
    Bf16,
    /// IEEE half precision.
    F16,
}

impl Precision {
    pub fn dtype(self) -> DType {
        match self {
            Precision::F32 => DType::F32,
            Precision::Bf16 => DType::BF16,
            Precision::F16 => DType::F16,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
            Precision::F16 => "f16",
        }
    }

    /// The precision a cache key's `preprocessing` records (f32 where it names none,
    /// as every key written before `--dtype` and every f32 key).
    pub fn of_key(preprocessing: &serde_json::Value) -> Precision {
        preprocessing
            .get(KEY_FIELD)
            .and_then(|value| serde_json::from_value(value.clone()).ok())
            .unwrap_or_default()
    }

    /// `preprocessing` with this precision recorded: f32 adds nothing, so the
    /// keys (and cache directories) of f32 features stay what they were.
    pub fn mark(self, mut preprocessing: serde_json::Value) -> serde_json::Value {
        if self != Precision::F32 {
            preprocessing[KEY_FIELD] = serde_json::json!(self);
        }
        preprocessing
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The cache key field that holds a precision other than f32.
const KEY_FIELD: &str = "precision";

/// A device and a precision for an encoder's tensors.
#[derive(Clone, Debug)]
pub struct Placement {
    pub device: Device,
    pub precision: Precision,
}

impl Placement {
    /// `precision` on `device`; bf16 on the CPU is refused: candle's CPU
    /// kernels have no bf16 matmul.
    pub fn new(device: Device, precision: Precision) -> crate::Result<Self> {
        if device.is_cpu() && precision == Precision::Bf16 {
            return Err(crate::Error::DeviceUnavailable {
                device: "cpu".into(),
                reason: "bf16 is a GPU precision (candle's CPU kernels have no bf16 matmul); \
                         use --device cuda, or --dtype f16 or f32 on the CPU"
                    .into(),
            });
        }
        Ok(Placement { device, precision })
    }

    /// The CPU in f32: the fast paths.
    pub fn cpu() -> Self {
        Placement {
            device: Device::Cpu,
            precision: Precision::F32,
        }
    }

    pub fn dtype(&self) -> DType {
        self.precision.dtype()
    }

    /// Whether the families' hand-written CPU kernels (f32 only) run the model.
    pub fn fast_cpu(&self) -> bool {
        self.device.is_cpu() && self.precision == Precision::F32
    }
}

/// A float tensor moved to a placement's device and precision.
pub(crate) trait Place {
    fn place(&self, at: &Placement) -> candle_core::Result<Tensor>;
}

impl Place for Tensor {
    fn place(&self, at: &Placement) -> candle_core::Result<Tensor> {
        self.to_device(&at.device)?.to_dtype(at.dtype())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_a_precision_other_than_f32_changes_a_key() {
        let preprocessing = serde_json::json!({"pvr": "vc1-vitb16", "feature_dim": 768});
        assert_eq!(Precision::F32.mark(preprocessing.clone()), preprocessing);
        let bf16 = Precision::Bf16.mark(preprocessing.clone());
        assert_ne!(bf16, preprocessing);
        assert_eq!(bf16["precision"], "bf16");
        assert_eq!(Precision::of_key(&bf16), Precision::Bf16);
        assert_eq!(Precision::of_key(&preprocessing), Precision::F32);
    }

    #[test]
    fn bf16_is_refused_on_the_cpu_and_f16_is_not() {
        let error = Placement::new(Device::Cpu, Precision::Bf16)
            .unwrap_err()
            .to_string();
        assert!(
            error.starts_with("--device cpu: bf16 is a GPU precision"),
            "{error}"
        );
        assert!(!Placement::new(Device::Cpu, Precision::F16)
            .unwrap()
            .fast_cpu());
        assert!(Placement::new(Device::Cpu, Precision::F32)
            .unwrap()
            .fast_cpu());
    }
}
