//! Reading checkpoints in the formats PVR authors publish, and normalising
//! their key layouts to the architecture's canonical names.
//!
//! Formats read directly: safetensors, and zip-format `torch.save` files
//! (`.pth`/`.pt`, torch ≥ 1.6) through candle's pickle reader, with state dicts
//! nested at any depth (`{'state_dict': ...}`, `{'r3m': ...}`, ...). Legacy
//! (pre-zip) `torch.save` files and TorchScript archives are recognised and
//! refused with a pointer to `pvrkit pvr convert`.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use candle_core::pickle::{Object, Stack, TensorInfo};
use candle_core::{DType, Device, Tensor};

use crate::{Error, Result};

/// How a checkpoint file is stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Format {
    Safetensors,
    TorchZip,
}

/// One tensor of a checkpoint, without its data.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Entry {
    /// The dict keys leading to the state dict holding it (empty at the root).
    pub nesting: Vec<String>,
    pub name: String,
    pub shape: Vec<usize>,
    pub dtype: String,
}

impl Entry {
    pub fn nesting_path(&self) -> String {
        self.nesting.join(".")
    }
}

/// A checkpoint file opened for reading.
pub struct Checkpoint {
    pub path: PathBuf,
    pub format: Format,
    pub entries: Vec<Entry>,
    source: Source,
}

enum Source {
    Safetensors(Vec<u8>),
    TorchZip(Vec<TensorInfo>),
}

fn bad(path: &Path, reason: impl Into<String>) -> Error {
    Error::BadCheckpoint {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

const CONVERT_HINT: &str =
    "convert it to safetensors with `pvrkit pvr convert FILE --pvr ID` (needs Python with torch)";

impl Checkpoint {
    /// Opens `path`, listing its tensors. The format is told by content, not extension.
    pub fn open(path: &Path) -> Result<Checkpoint> {
        let mut magic = [0u8; 9];
        let mut file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        let n = file.read(&mut magic).map_err(|e| Error::io(path, e))?;
        if n >= 4 && &magic[..4] == b"PK\x03\x04" {
            return open_torch_zip(path);
        }
        if n >= 2 && magic[0] == 0x80 && magic[1] <= 5 {
            return Err(bad(
                path,
                format!("a legacy (pre-zip, torch < 1.6) torch.save file, which candle cannot read; {CONVERT_HINT}"),
            ));
        }
        // safetensors: a little-endian u64 header length, then the JSON header.
        if n == 9 && magic[8] == b'{' {
            return open_safetensors(path);
        }
        Err(bad(
            path,
            "neither safetensors nor a zip-format torch.save file",
        ))
    }

    /// The nestings (dotted key paths) that hold tensors, with how many each.
    pub fn nestings(&self) -> Vec<(String, usize)> {
        let mut counts: BTreeMap<String, usize> = BTreeMap::new();
        for e in &self.entries {
            *counts.entry(e.nesting_path()).or_default() += 1;
        }
        counts.into_iter().collect()
    }

    /// Loads, as f32 on the CPU, the float tensors of the first of
    /// `candidates` (dotted nestings, "" for the root) that holds any.
    pub fn load(&self, candidates: &[&str]) -> Result<(String, BTreeMap<String, Tensor>)> {
        let nestings = self.nestings();
        let chosen = candidates
            .iter()
            .find(|c| nestings.iter().any(|(n, _)| n == *c))
            .ok_or_else(|| {
                let found: Vec<String> = nestings
                    .iter()
                    .map(|(n, k)| {
                        format!("{} ({k} tensors)", if n.is_empty() { "<root>" } else { n })
                    })
                    .collect();
                let wanted: Vec<String> = candidates
                    .iter()
                    .map(|c| {
                        if c.is_empty() {
                            "<root>".to_string()
                        } else {
                            format!("{c:?}")
                        }
                    })
                    .collect();
                bad(
                    &self.path,
                    format!(
                        "no state dict at {}; the file holds tensors at: {}",
                        wanted.join(" or "),
                        if found.is_empty() {
                            "nowhere".to_string()
                        } else {
                            found.join(", ")
                        }
                    ),
                )
            })?;
        let mut tensors = BTreeMap::new();
        match &self.source {
            Source::Safetensors(bytes) => {
                let all = candle_core::safetensors::load_buffer(bytes, &Device::Cpu)
                    .map_err(|e| bad(&self.path, e.to_string()))?;
                for (name, t) in all {
                    if let Some(t) = to_f32(&self.path, &name, t)? {
                        tensors.insert(name, t);
                    }
                }
            }
            Source::TorchZip(infos) => {
                let file = std::fs::File::open(&self.path).map_err(|e| Error::io(&self.path, e))?;
                let mut zip = zip::ZipArchive::new(std::io::BufReader::new(file))
                    .map_err(|e| bad(&self.path, e.to_string()))?;
                for (entry, info) in self.entries.iter().zip(infos) {
                    if entry.nesting_path() != *chosen || !is_float(info.dtype) {
                        continue;
                    }
                    let t = read_torch_tensor(&self.path, &mut zip, info)?;
                    if let Some(t) = to_f32(&self.path, &entry.name, t)? {
                        tensors.insert(entry.name.clone(), t);
                    }
                }
            }
        }
        Ok((chosen.to_string(), tensors))
    }
}

fn is_float(dtype: DType) -> bool {
    matches!(dtype, DType::F16 | DType::BF16 | DType::F32 | DType::F64)
}

fn to_f32(path: &Path, name: &str, t: Tensor) -> Result<Option<Tensor>> {
    if !is_float(t.dtype()) {
        return Ok(None);
    }
    t.to_dtype(DType::F32)
        .map(Some)
        .map_err(|e| bad(path, format!("{name}: {e}")))
}

fn open_safetensors(path: &Path) -> Result<Checkpoint> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| bad(path, format!("safetensors: {e}")))?;
    let mut entries: Vec<Entry> = st
        .tensors()
        .into_iter()
        .map(|(name, view)| Entry {
            nesting: vec![],
            name,
            shape: view.shape().to_vec(),
            dtype: format!("{:?}", view.dtype()),
        })
        .collect();
    entries.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(Checkpoint {
        path: path.to_path_buf(),
        format: Format::Safetensors,
        entries,
        source: Source::Safetensors(bytes),
    })
}

fn open_torch_zip(path: &Path) -> Result<Checkpoint> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut zip = zip::ZipArchive::new(std::io::BufReader::new(file))
        .map_err(|e| bad(path, format!("zip: {e}")))?;
    let names: Vec<String> = zip
        .file_names()
        .map(|n| n.map(|c| c.into_owned()))
        .collect::<std::result::Result<_, _>>()
        .map_err(|e| bad(path, format!("zip: {e}")))?;
    if names
        .iter()
        .any(|n| n.ends_with("constants.pkl") || n.contains("/code/"))
    {
        return Err(bad(
            path,
            format!(
                "a TorchScript archive (e.g. OpenAI's CLIP .pt), not a state dict; {CONVERT_HINT}"
            ),
        ));
    }
    let pkl = names
        .iter()
        .find(|n| n.ends_with("data.pkl"))
        .ok_or_else(|| bad(path, "zip archive without data.pkl: not a torch.save file"))?
        .clone();
    let dir = PathBuf::from(pkl.trim_end_matches(".pkl"));
    let mut reader =
        std::io::BufReader::new(zip.by_name(&pkl).map_err(|e| bad(path, e.to_string()))?);
    let mut stack = Stack::empty();
    stack
        .read_loop(&mut reader)
        .map_err(|e| bad(path, format!("unpickling {pkl}: {e}")))?;
    let root = stack
        .finalize()
        .map_err(|e| bad(path, format!("unpickling {pkl}: {e}")))?;
    if !matches!(root, Object::Dict(_)) {
        return Err(bad(
            path,
            format!("the pickled object is not a dict (a whole pickled model?); {CONVERT_HINT}"),
        ));
    }
    let mut found = Vec::new();
    walk(root, &mut Vec::new(), &dir, &mut found);
    let (entries, infos) = found
        .into_iter()
        .map(|(nesting, info)| {
            let entry = Entry {
                nesting,
                name: info.name.clone(),
                shape: info.layout.dims().to_vec(),
                dtype: format!("{:?}", info.dtype).to_lowercase(),
            };
            (entry, info)
        })
        .unzip();
    Ok(Checkpoint {
        path: path.to_path_buf(),
        format: Format::TorchZip,
        entries,
        source: Source::TorchZip(infos),
    })
}

/// Collects every tensor of nested dicts, with the keys leading to it.
fn walk(
    obj: Object,
    nesting: &mut Vec<String>,
    dir: &Path,
    out: &mut Vec<(Vec<String>, TensorInfo)>,
) {
    let Object::Dict(items) = obj else { return };
    for (key, value) in items {
        let key = match key {
            Object::Unicode(s) => s,
            Object::Int(i) => i.to_string(),
            Object::Long(i) => i.to_string(),
            _ => continue,
        };
        // torch attaches per-module versions to state dicts; they hold no tensors.
        if key == "_metadata" {
            continue;
        }
        if matches!(value, Object::Dict(_)) {
            nesting.push(key);
            walk(value, nesting, dir, out);
            nesting.pop();
        } else if let Ok(Some(info)) = value.into_tensor_info(Object::Unicode(key), dir) {
            out.push((nesting.clone(), info));
        }
    }
}

fn read_torch_tensor<R: std::io::Read + std::io::Seek>(
    path: &Path,
    zip: &mut zip::ZipArchive<R>,
    info: &TensorInfo,
) -> Result<Tensor> {
    let mut storage = Vec::new();
    zip.by_name(&info.path)
        .map_err(|e| bad(path, format!("{}: storage {}: {e}", info.name, info.path)))?
        .read_to_end(&mut storage)
        .map_err(|e| Error::io(path, e))?;
    let size = info.dtype.size_in_bytes();
    let layout = &info.layout;
    let dims = layout.dims().to_vec();
    let count: usize = dims.iter().product();
    let bytes = if layout.is_contiguous() {
        let start = layout.start_offset() * size;
        storage
            .get(start..start + count * size)
            .ok_or_else(|| {
                bad(
                    path,
                    format!("{}: storage shorter than its shape {dims:?}", info.name),
                )
            })?
            .to_vec()
    } else {
        // A strided view (e.g. a saved transpose): gather element by element.
        let mut out = Vec::with_capacity(count * size);
        for index in strided_offsets(layout.dims(), layout.stride(), layout.start_offset()) {
            let at = index * size;
            out.extend_from_slice(storage.get(at..at + size).ok_or_else(|| {
                bad(
                    path,
                    format!("{}: strided view outside its storage", info.name),
                )
            })?);
        }
        out
    };
    Tensor::from_raw_buffer(&bytes, info.dtype, &dims, &Device::Cpu)
        .map_err(|e| bad(path, format!("{}: {e}", info.name)))
}

/// Element offsets of a strided view, in row-major order of its shape.
fn strided_offsets(dims: &[usize], stride: &[usize], start: usize) -> Vec<usize> {
    let count: usize = dims.iter().product();
    let mut index = vec![0usize; dims.len()];
    let mut out = Vec::with_capacity(count);
    for _ in 0..count {
        out.push(start + index.iter().zip(stride).map(|(i, s)| i * s).sum::<usize>());
        for d in (0..dims.len()).rev() {
            index[d] += 1;
            if index[d] < dims[d] {
                break;
            }
            index[d] = 0;
        }
    }
    out
}

/// Renames beyond prefix rules, for layouts whose module names differ.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Rename {
    None,
    /// mmaction2's ResNet (`conv1.conv`, `layer1.0.conv1.bn`, `downsample.conv`)
    /// to torchvision's, as VFS's tools/convert_weights/convert_to_pretrained.py does.
    MmactionResnet,
    /// HF transformers' CLIPVisionModelWithProjection to OpenAI's visual tower
    /// (q/k/v projections concatenated into `in_proj`, projection transposed).
    HfClip,
}

/// A published checkpoint layout: where the state dict sits and how its keys
/// map to the canonical (torchvision / timm / OpenAI CLIP visual) names.
#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct Layout {
    /// Dotted nestings to try, in order ("" = the root dict).
    pub nesting: &'static [&'static str],
    /// If keys start with one of these (tried in order), only those are kept, prefix removed.
    pub select: &'static [&'static str],
    /// Prefixes removed where present, in order.
    pub strip: &'static [&'static str],
    /// Keys (after the rules above) starting with these are discarded: heads, decoders.
    pub drop: &'static [&'static str],
    pub rename: Rename,
}

/// What normalisation did, for `pvr inspect` and errors.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct Normalised {
    pub nesting: String,
    pub selected_prefix: Option<String>,
    pub dropped: Vec<String>,
}

impl Layout {
    /// Applies the rules to a loaded state dict.
    pub fn normalise(
        &self,
        nesting: String,
        tensors: BTreeMap<String, Tensor>,
    ) -> Result<(BTreeMap<String, Tensor>, Normalised)> {
        let mut report = Normalised {
            nesting,
            ..Default::default()
        };
        let selected = self
            .select
            .iter()
            .find(|p| tensors.keys().any(|k| k.starts_with(*p)));
        let mut out = BTreeMap::new();
        for (name, t) in tensors {
            let mut key = match selected {
                Some(p) => match name.strip_prefix(*p) {
                    Some(rest) => rest.to_string(),
                    None => {
                        report.dropped.push(name);
                        continue;
                    }
                },
                None => name,
            };
            for prefix in self.strip {
                if let Some(rest) = key.strip_prefix(prefix) {
                    key = rest.to_string();
                }
            }
            if self.drop.iter().any(|d| key.starts_with(d)) {
                report.dropped.push(key);
                continue;
            }
            out.insert(key, t);
        }
        report.selected_prefix = selected.map(|s| s.to_string());
        let out = match self.rename {
            Rename::None => out,
            Rename::MmactionResnet => out
                .into_iter()
                .map(|(k, t)| (mmaction_to_torchvision(&k), t))
                .collect(),
            Rename::HfClip => hf_clip_to_openai(out, &mut report.dropped)
                .map_err(|e| Error::InvalidArgument(e.to_string()))?,
        };
        Ok((out, report))
    }
}

/// `conv1.conv.weight` → `conv1.weight`, `conv1.bn.*` → `bn1.*`,
/// `layerL.B.convK.conv.*` → `layerL.B.convK.*`, `layerL.B.convK.bn.*` → `layerL.B.bnK.*`,
/// `downsample.conv` → `downsample.0`, `downsample.bn` → `downsample.1`. Others pass through.
pub fn mmaction_to_torchvision(name: &str) -> String {
    let parts: Vec<&str> = name.split('.').collect();
    match parts.as_slice() {
        ["conv1", "conv", tail] => format!("conv1.{tail}"),
        ["conv1", "bn", tail] => format!("bn1.{tail}"),
        [layer, block, "downsample", "conv", tail] => {
            format!("{layer}.{block}.downsample.0.{tail}")
        }
        [layer, block, "downsample", "bn", tail] => format!("{layer}.{block}.downsample.1.{tail}"),
        [layer, block, conv, "conv", tail] if conv.starts_with("conv") => {
            format!("{layer}.{block}.{conv}.{tail}")
        }
        [layer, block, conv, "bn", tail] if conv.starts_with("conv") => {
            format!("{layer}.{block}.bn{}.{tail}", &conv[4..])
        }
        _ => name.to_string(),
    }
}

fn hf_clip_to_openai(
    tensors: BTreeMap<String, Tensor>,
    dropped: &mut Vec<String>,
) -> candle_core::Result<BTreeMap<String, Tensor>> {
    // Not an HF layout (e.g. OpenAI's, from `pvr convert`): nothing to do.
    if !tensors.keys().any(|k| k.starts_with("vision_model.")) {
        return Ok(tensors);
    }
    let mut out = BTreeMap::new();
    let mut qkv: BTreeMap<(usize, &'static str), [Option<Tensor>; 3]> = BTreeMap::new();
    for (name, t) in tensors {
        let Some(rest) = name.strip_prefix("vision_model.") else {
            if name == "visual_projection.weight" {
                out.insert("proj".to_string(), t.t()?.contiguous()?);
            } else {
                dropped.push(name);
            }
            continue;
        };
        let mapped = match rest {
            "embeddings.class_embedding" => "class_embedding".to_string(),
            "embeddings.patch_embedding.weight" => "conv1.weight".to_string(),
            "embeddings.position_embedding.weight" => "positional_embedding".to_string(),
            _ => {
                if let Some(tail) = rest.strip_prefix("pre_layrnorm.") {
                    format!("ln_pre.{tail}")
                } else if let Some(tail) = rest.strip_prefix("post_layernorm.") {
                    format!("ln_post.{tail}")
                } else if let Some(layer) = rest.strip_prefix("encoder.layers.") {
                    let (index, tail) = layer.split_once('.').unwrap_or((layer, ""));
                    let Ok(i) = index.parse::<usize>() else {
                        out.insert(name, t);
                        continue;
                    };
                    let qkv_slot = |p: &str| match p {
                        "q_proj" => Some(0),
                        "k_proj" => Some(1),
                        "v_proj" => Some(2),
                        _ => None,
                    };
                    if let Some((proj, kind)) = tail
                        .strip_prefix("self_attn.")
                        .and_then(|s| s.split_once('.'))
                    {
                        if let Some(slot) = qkv_slot(proj) {
                            let kind: &'static str =
                                if kind == "weight" { "weight" } else { "bias" };
                            qkv.entry((i, kind)).or_default()[slot] = Some(t);
                            continue;
                        }
                    }
                    let tail = tail
                        .replace("self_attn.out_proj", "attn.out_proj")
                        .replace("layer_norm1", "ln_1")
                        .replace("layer_norm2", "ln_2")
                        .replace("mlp.fc1", "mlp.c_fc")
                        .replace("mlp.fc2", "mlp.c_proj");
                    format!("transformer.resblocks.{i}.{tail}")
                } else {
                    name.clone()
                }
            }
        };
        out.insert(mapped, t);
    }
    for ((i, kind), parts) in qkv {
        let key = format!("transformer.resblocks.{i}.attn.in_proj_{kind}");
        match parts {
            [Some(q), Some(k), Some(v)] => {
                out.insert(key, Tensor::cat(&[q, k, v], 0)?);
            }
            // Incomplete: keep what is there under HF names, so the mismatch report names them.
            parts => {
                for (p, t) in ["q_proj", "k_proj", "v_proj"].iter().zip(parts) {
                    if let Some(t) = t {
                        out.insert(
                            format!("vision_model.encoder.layers.{i}.self_attn.{p}.{kind}"),
                            t,
                        );
                    }
                }
            }
        }
    }
    Ok(out)
}

/// Checks a normalised state dict against the architecture's expected names and
/// shapes; any missing, unexpected or misshapen key is an error naming them.
pub fn check(
    id: &str,
    path: &Path,
    expected: &[(String, Vec<usize>)],
    found: &BTreeMap<String, Tensor>,
) -> Result<()> {
    let expected_map: BTreeMap<&str, &Vec<usize>> =
        expected.iter().map(|(n, s)| (n.as_str(), s)).collect();
    let missing: Vec<String> = expected
        .iter()
        .filter(|(n, _)| !found.contains_key(n))
        .map(|(n, s)| format!("{n} {s:?}"))
        .collect();
    let unexpected: Vec<String> = found
        .iter()
        .filter(|(n, _)| !expected_map.contains_key(n.as_str()))
        .map(|(n, t)| format!("{n} {:?}", t.dims()))
        .collect();
    // In the architecture's order, which reads top-down (stem or embeddings first).
    let misshapen: Vec<String> = expected
        .iter()
        .filter_map(|(n, want)| {
            let t = found.get(n)?;
            (t.dims() != want.as_slice())
                .then(|| format!("{n}: expected {want:?}, found {:?}", t.dims()))
        })
        .collect();
    if missing.is_empty() && unexpected.is_empty() && misshapen.is_empty() {
        return Ok(());
    }
    let list = |what: &str, items: &[String]| -> Option<String> {
        if items.is_empty() {
            return None;
        }
        const SHOWN: usize = 12;
        let mut s = format!(
            "{} {what}: {}",
            items.len(),
            items[..items.len().min(SHOWN)].join(", ")
        );
        if items.len() > SHOWN {
            s.push_str(&format!(", … ({} more)", items.len() - SHOWN));
        }
        Some(s)
    };
    let report: Vec<String> = [
        list("missing (expected name [shape])", &missing),
        list("unexpected (found name [shape])", &unexpected),
        list("misshapen", &misshapen),
    ]
    .into_iter()
    .flatten()
    .collect();
    Err(Error::WeightsMismatch {
        path: path.to_path_buf(),
        id: id.to_string(),
        report: format!(
            "{} (after the layout's nesting/prefix/drop rules; {} tensors found, {} expected)",
            report.join("; "),
            found.len(),
            expected.len()
        ),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mmaction_names_map_to_torchvision() {
        assert_eq!(mmaction_to_torchvision("conv1.conv.weight"), "conv1.weight");
        assert_eq!(
            mmaction_to_torchvision("conv1.bn.running_var"),
            "bn1.running_var"
        );
        assert_eq!(
            mmaction_to_torchvision("layer2.0.conv3.bn.bias"),
            "layer2.0.bn3.bias"
        );
        assert_eq!(
            mmaction_to_torchvision("layer2.0.conv3.conv.weight"),
            "layer2.0.conv3.weight"
        );
        assert_eq!(
            mmaction_to_torchvision("layer4.0.downsample.bn.weight"),
            "layer4.0.downsample.1.weight"
        );
        assert_eq!(
            mmaction_to_torchvision("layer1.0.conv1.weight"),
            "layer1.0.conv1.weight"
        );
    }
}
