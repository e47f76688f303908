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
    let mut pickle = Vec::new();
    zip.by_name(&pkl)
        .map_err(|e| bad(path, e.to_string()))?
        .take(MAX_PICKLE_BYTES + 1)
        .read_to_end(&mut pickle)
        .map_err(|e| bad(path, format!("{pkl}: {e}")))?;
    if pickle.len() as u64 > MAX_PICKLE_BYTES {
        return Err(bad(
            path,
            format!("{pkl} is over {MAX_PICKLE_BYTES} bytes: not a state dict's pickle"),
        ));
    }
    check_pickle_lengths(&pickle).map_err(|e| bad(path, format!("unpickling {pkl}: {e}")))?;
    let mut stack = Stack::empty();
    stack
        .read_loop(&mut pickle.as_slice())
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

/// The pickle of a state dict names its tensors and their storages: a few
/// hundred bytes per tensor. Larger is not a state dict (or a damaged size).
const MAX_PICKLE_BYTES: u64 = 64 << 20;

/// Checks that every opcode argument of a pickle fits in it, for the opcodes
/// candle's unpickler knows, read as it reads them; it stops at the end
/// (`STOP`) or at an opcode candle refuses (candle reports that one).
///
/// candle allocates a string's length (`BINUNICODE`, a u32) before reading the
/// string, so one damaged length would ask for up to 4 GiB.
fn check_pickle_lengths(pickle: &[u8]) -> std::result::Result<(), String> {
    let mut at = 0;
    while let Some(&opcode) = pickle.get(at) {
        let start = at;
        at += 1;
        let rest = &pickle[at..];
        let argument = match opcode {
            b'.' => return Ok(()),
            b')'
            | b'R'
            | b'('
            | b't'
            | b'Q'
            | b'N'
            | 0x81
            | 0x85..=0x89
            | b's'
            | b'u'
            | b'}'
            | b'd'
            | b'b'
            | b']'
            | b'a'
            | b'e' => 0,
            0x80 | b'K' | b'h' | b'q' => 1,
            b'M' => 2,
            b'J' | b'j' | b'r' => 4,
            b'G' => 8,
            // A length, then the string.
            b'X' => match rest.get(..4) {
                Some(length) => {
                    4 + u32::from_le_bytes(length.try_into().unwrap_or_default()) as usize
                }
                None => 4,
            },
            // LONG1: a byte count, then the bytes.
            0x8a => 1 + rest.first().map_or(0, |&n| n as usize),
            // GLOBAL: module and class names, one line each (read up to the end, if need be).
            b'c' => rest
                .iter()
                .enumerate()
                .filter(|(_, &b)| b == b'\n')
                .nth(1)
                .map_or(rest.len(), |(n, _)| n + 1),
            _ => return Ok(()),
        };
        if argument > rest.len() {
            return Err(format!(
                "opcode 0x{opcode:02x} at byte {start} needs {argument} bytes of argument, but \
                 only {} follow",
                rest.len()
            ));
        }
        at += argument;
    }
    Ok(())
}

/// candle's `into_tensor_info` takes the tuple elements it needs by index,
/// and panics where a damaged pickle holds fewer; this checks the counts
/// first. `Ok` also for what is not a tensor (candle skips those).
fn check_tensor_arity(value: &Object) -> std::result::Result<(), String> {
    let class = |object: &Object| match object {
        Object::Class {
            module_name,
            class_name,
        } => Some(format!("{module_name}.{class_name}")),
        _ => None,
    };
    let elements = |object: &Object, what: &str, at_least: usize| match object {
        Object::Tuple(items) if items.len() < at_least => Err(format!(
            "{what} holds {} elements, expected at least {at_least}",
            items.len()
        )),
        _ => Ok(()),
    };
    let Object::Reduce { callable, args } = value else {
        return Ok(());
    };
    let (callable, args) = match class(callable).as_deref() {
        Some("torch._tensor._rebuild_from_type_v2") => {
            elements(args, "_rebuild_from_type_v2's arguments", 3)?;
            match args.as_ref() {
                Object::Tuple(items) => (&items[0], &items[2]),
                _ => return Ok(()),
            }
        }
        Some("torch._utils._rebuild_parameter") => {
            elements(args, "_rebuild_parameter's arguments", 1)?;
            match args.as_ref() {
                Object::Tuple(items) => match &items[0] {
                    Object::Reduce { callable, args } => (callable.as_ref(), args.as_ref()),
                    _ => return Ok(()),
                },
                _ => return Ok(()),
            }
        }
        _ => (callable.as_ref(), args.as_ref()),
    };
    if class(callable).as_deref() != Some("torch._utils._rebuild_tensor_v2") {
        return Ok(());
    }
    elements(args, "_rebuild_tensor_v2's arguments", 4)?;
    if let Object::Tuple(items) = args {
        if let Object::PersistentLoad(storage) = &items[0] {
            elements(storage, "the tensor's storage record", 5)?;
        }
    }
    Ok(())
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
        } else if check_tensor_arity(&value).is_err() {
            // Like any entry candle cannot read as a tensor: skipped, so the
            // weights check names it as missing.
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
    // candle's pickle reader gives the storage offset in bytes.
    let start = layout.start_offset();
    // A view of more bytes than its storage holds is damage (state dicts hold
    // parameters, which own their storage); checked before allocating for it.
    let bytes = dims
        .iter()
        .try_fold(size, |bytes, &dim| bytes.checked_mul(dim))
        .filter(|&bytes| bytes <= storage.len())
        .ok_or_else(|| {
            bad(
                path,
                format!(
                    "{}: shape {dims:?} needs more than the {} bytes of its storage",
                    info.name,
                    storage.len()
                ),
            )
        })?;
    let bytes = if layout.is_contiguous() {
        start
            .checked_add(bytes)
            .and_then(|end| storage.get(start..end))
            .ok_or_else(|| {
                bad(
                    path,
                    format!("{}: storage shorter than its shape {dims:?}", info.name),
                )
            })?
            .to_vec()
    } else {
        // A strided view (e.g. a saved transpose): gather element by element.
        let mut out = Vec::with_capacity(bytes);
        for index in strided_offsets(layout.dims(), layout.stride()) {
            let at = index.checked_mul(size).and_then(|at| at.checked_add(start));
            let element = at.and_then(|at| storage.get(at..at.checked_add(size)?));
            out.extend_from_slice(element.ok_or_else(|| {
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

/// Element offsets of a strided view from its first element, in row-major
/// order of its shape (the caller has checked the element count).
fn strided_offsets(dims: &[usize], stride: &[usize]) -> Vec<usize> {
    let count: usize = dims.iter().product();
    let mut index = vec![0usize; dims.len()];
    let mut out = Vec::with_capacity(count);
    for _ in 0..count {
        out.push(index.iter().zip(stride).fold(0usize, |sum, (i, s)| {
            sum.saturating_add(i.saturating_mul(*s))
        }));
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

    fn binunicode(text: &str) -> Vec<u8> {
        let mut out = vec![b'X'];
        out.extend((text.len() as u32).to_le_bytes());
        out.extend(text.as_bytes());
        out
    }

    /// The pickle of `{"w": _rebuild_tensor_v2(storage "0" of 6 floats,
    /// offset, (size,), (stride,), False, {})}`, as torch writes it.
    fn one_tensor_pickle(offset: u8, size: u8, stride: u8) -> Vec<u8> {
        let mut p = b"\x80\x02}".to_vec();
        p.extend(binunicode("w"));
        p.extend(b"ctorch._utils\n_rebuild_tensor_v2\n((");
        p.extend(binunicode("storage"));
        p.extend(b"ctorch\nFloatStorage\n");
        p.extend(binunicode("0"));
        p.extend(binunicode("cpu"));
        p.extend([
            b'K', 6, b't', b'Q', b'K', offset, b'K', size, 0x85, b'K', stride, 0x85,
        ]);
        p.extend(b"\x89}tRs.");
        p
    }

    /// A zip-format torch.save file of `pickle` and storage "0" = 0.0, 1.0, ..., 5.0.
    fn torch_zip(dir: &Path, pickle: &[u8]) -> PathBuf {
        use std::io::Write;
        let path = dir.join("weights.pth");
        let mut zip = zip::ZipWriter::new(std::fs::File::create(&path).unwrap());
        let stored = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Stored);
        zip.start_file("archive/data.pkl", stored).unwrap();
        zip.write_all(pickle).unwrap();
        zip.start_file("archive/data/0", stored).unwrap();
        for value in 0..6 {
            zip.write_all(&(value as f32).to_le_bytes()).unwrap();
        }
        zip.finish().unwrap();
        path
    }

    fn load_w(path: &Path) -> Result<Vec<f32>> {
        let (_, tensors) = Checkpoint::open(path)?.load(&[""])?;
        Ok(tensors["w"].to_vec1::<f32>().unwrap())
    }

    #[test]
    fn a_tensor_at_a_storage_offset_is_read_from_that_offset() {
        let dir = tempfile::tempdir().unwrap();
        let contiguous = torch_zip(dir.path(), &one_tensor_pickle(2, 2, 1));
        assert_eq!(load_w(&contiguous).unwrap(), [2.0, 3.0]);
        let strided = torch_zip(dir.path(), &one_tensor_pickle(1, 3, 2));
        assert_eq!(load_w(&strided).unwrap(), [1.0, 3.0, 5.0]);
    }

    #[test]
    fn a_view_beyond_its_storage_is_an_error_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        for (offset, size, stride) in [(5, 2, 1), (0, 7, 1), (0, 4, 2), (0, 255, 255)] {
            let path = torch_zip(dir.path(), &one_tensor_pickle(offset, size, stride));
            let error = load_w(&path).unwrap_err().to_string();
            assert!(
                error.contains(&path.display().to_string()) && error.contains("w: "),
                "{error}"
            );
        }
    }

    #[test]
    fn a_string_longer_than_the_pickle_is_an_error_before_any_allocation() {
        let mut pickle = one_tensor_pickle(0, 2, 1);
        pickle[4..8].copy_from_slice(&u32::MAX.to_le_bytes());
        let error = check_pickle_lengths(&pickle).unwrap_err();
        assert!(
            error.contains("opcode 0x58 at byte 3 needs 4294967299 bytes"),
            "{error}"
        );
        assert_eq!(check_pickle_lengths(&one_tensor_pickle(0, 2, 1)), Ok(()));

        let dir = tempfile::tempdir().unwrap();
        let path = torch_zip(dir.path(), &pickle);
        let error = Checkpoint::open(&path).err().unwrap().to_string();
        assert!(
            error.starts_with(&format!("{}: ", path.display())),
            "{error}"
        );
    }

    /// candle indexes the arguments of a tensor's rebuild call and panics on
    /// too few (if this test fails, candle checks them itself now and
    /// `check_tensor_arity` may go).
    #[test]
    fn tensor_records_with_too_few_elements_are_skipped_not_a_panic() {
        let unpickle = |pickle: &[u8]| {
            let mut stack = Stack::empty();
            stack.read_loop(&mut &pickle[..]).unwrap();
            let Object::Dict(mut items) = stack.finalize().unwrap() else {
                panic!("a dict")
            };
            items.remove(0).1
        };
        // Three arguments instead of six: the stride and what follows cut off.
        let mut short_call = one_tensor_pickle(0, 2, 1);
        let cut = short_call.len() - b"K\x01\x85\x89}tRs.".len();
        short_call.splice(cut.., b"tRs.".iter().copied());
        // A storage record of four elements instead of five.
        let mut short_storage = one_tensor_pickle(0, 2, 1);
        let at = short_storage
            .windows(3)
            .position(|w| w == b"K\x06t")
            .unwrap();
        short_storage.drain(at..at + 2);
        for pickle in [short_call, short_storage] {
            let value = unpickle(&pickle);
            assert!(check_tensor_arity(&value).is_err());
            let candle = std::panic::catch_unwind(|| {
                value.into_tensor_info(Object::Unicode("w".into()), Path::new("archive/data"))
            });
            assert!(candle.is_err(), "candle no longer panics");

            let dir = tempfile::tempdir().unwrap();
            let checkpoint = Checkpoint::open(&torch_zip(dir.path(), &pickle)).unwrap();
            assert!(checkpoint.entries.is_empty());
        }
    }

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
