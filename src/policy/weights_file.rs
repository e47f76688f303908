//! The safetensors files policies are saved in (`weights.safetensors` of a
//! run): f32 tensors under their PyTorch state-dict names, the architecture
//! as JSON in the header under the policy type's key, and the header's keys
//! sorted, so that the same weights always make the same bytes.

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use crate::{Error, Result};

/// Writes `tensors` (name, shape, row-major values) with `metadata` and the
/// architecture `config` under `config_key`, atomically.
pub(super) fn write<'a>(
    path: &Path,
    config_key: &str,
    config: &impl serde::Serialize,
    metadata: &HashMap<String, String>,
    tensors: impl IntoIterator<Item = (String, Vec<usize>, &'a [f32])>,
) -> Result<()> {
    let mut info = metadata.clone();
    let config =
        serde_json::to_string(config).map_err(|e| Error::InvalidArgument(e.to_string()))?;
    info.insert(config_key.to_string(), config);
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .into_iter()
        .map(|(name, shape, values)| {
            let bytes = values.iter().flat_map(|v| v.to_le_bytes()).collect();
            (name, shape, bytes)
        })
        .collect();
    let views = bytes
        .iter()
        .map(|(name, shape, data)| {
            TensorView::new(Dtype::F32, shape.clone(), data).map(|view| (name.clone(), view))
        })
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|e| bad_weights(path, e))?;
    let file = safetensors::serialize(views, Some(info)).map_err(|e| bad_weights(path, e))?;
    let file = with_sorted_header(file).map_err(|e| bad_weights(path, e))?;
    crate::atomic::write_atomically(path, &file)
}

/// A weights file read back: its architecture's JSON, its other metadata,
/// and its tensors on request.
pub(super) struct WeightsFile<'a> {
    path: &'a Path,
    bytes: Vec<u8>,
    pub config: String,
    pub metadata: HashMap<String, String>,
}

impl<'a> WeightsFile<'a> {
    /// Reads `path`, whose architecture must be under `config_key`; `other`
    /// names what a file with another policy type's key holds instead.
    pub fn read(path: &'a Path, config_key: &str, other: &[(&str, String)]) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|source| Error::io(path, source))?;
        let (_, header) = SafeTensors::read_metadata(&bytes).map_err(|e| bad_weights(path, e))?;
        let mut metadata = header.metadata().clone().unwrap_or_default();
        let config = metadata.remove(config_key).ok_or_else(|| {
            let holds = other
                .iter()
                .find(|(key, _)| metadata.contains_key(*key))
                .map(|(_, holds)| format!(": it holds {holds}"))
                .unwrap_or_default();
            bad_weights(path, format!("no {config_key} entry in the header{holds}"))
        })?;
        Ok(WeightsFile {
            path,
            bytes,
            config,
            metadata,
        })
    }

    /// The architecture, parsed.
    pub fn config<T: serde::de::DeserializeOwned>(&self, config_key: &str) -> Result<T> {
        serde_json::from_str(&self.config)
            .map_err(|e| bad_weights(self.path, format!("{config_key}: {e}")))
    }

    /// Tensor `name`'s values, which must be F32 of `shape`.
    pub fn tensor(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
        let tensors =
            SafeTensors::deserialize(&self.bytes).map_err(|e| bad_weights(self.path, e))?;
        let view = tensors
            .tensor(name)
            .map_err(|e| bad_weights(self.path, format!("{name}: {e}")))?;
        if view.dtype() != Dtype::F32 || view.shape() != shape {
            return Err(bad_weights(
                self.path,
                format!(
                    "{name} is {:?} {:?}, expected F32 {shape:?}",
                    view.dtype(),
                    view.shape()
                ),
            ));
        }
        Ok(view
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect())
    }
}

/// safetensors writes the header's `__metadata__` from a `HashMap`, in a random
/// order, so the same weights gave different bytes on every save (and a retrained
/// seed a new `policy_sha256`). The header is rewritten as JSON with its keys
/// sorted, padded to 8 bytes as the format asks; readers find tensors by offsets.
fn with_sorted_header(file: Vec<u8>) -> std::result::Result<Vec<u8>, String> {
    let length_bytes: [u8; 8] = file
        .get(..8)
        .and_then(|bytes| bytes.try_into().ok())
        .ok_or("shorter than its header length")?;
    let header_end = usize::try_from(u64::from_le_bytes(length_bytes))
        .ok()
        .and_then(|length| length.checked_add(8))
        .filter(|&end| end <= file.len())
        .ok_or("header length past the end")?;
    // serde_json's map is ordered by key (no `preserve_order` in this build).
    let header: serde_json::Value =
        serde_json::from_slice(&file[8..header_end]).map_err(|e| e.to_string())?;
    let mut sorted = serde_json::to_vec(&header).map_err(|e| e.to_string())?;
    sorted.resize(sorted.len().next_multiple_of(8), b' ');
    let mut out = Vec::with_capacity(8 + sorted.len() + file.len() - header_end);
    out.extend_from_slice(&(sorted.len() as u64).to_le_bytes());
    out.extend_from_slice(&sorted);
    out.extend_from_slice(&file[header_end..]);
    Ok(out)
}

pub(super) fn bad_weights(path: &Path, reason: impl std::fmt::Display) -> Error {
    Error::BadCheckpoint {
        path: path.to_path_buf(),
        reason: reason.to_string(),
    }
}
