//! `pvrkit pvr list|inspect|convert|synth-weights|bench`: the PVR zoo, its
//! checkpoint files and its speed here.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context};
use clap::Subcommand;
use pvrkit::device::DeviceRequest;
use pvrkit::encoders::checkpoint::Checkpoint;
use pvrkit::encoders::registry::{self, Weights};
use pvrkit::encoders::throughput::{self, ThroughputRequest};
use pvrkit::encoders::{self, closed_form, Placement, Precision};

/// The converter, embedded so that an installed binary needs no source tree.
const CONVERTER: &str = include_str!("../../scripts/convert_checkpoint.py");

#[derive(Subcommand)]
pub enum PvrCommand {
    /// Every PVR id with its architecture, feature dimension, and whether its
    /// weights were found (in --weights DIR or $PVRKIT_WEIGHTS as <id>.{safetensors,pth,pt,bin}).
    List {
        /// Directory holding <id>.{safetensors,pth,pt,bin} (default: $PVRKIT_WEIGHTS).
        #[arg(long)]
        weights: Option<PathBuf>,
        /// Print JSON (each entry in full: preprocessing, layout, source).
        #[arg(long)]
        json: bool,
    },
    /// A checkpoint's format, where its state dicts sit, its keys and shapes,
    /// and which PVR layouts it fits.
    Inspect {
        file: PathBuf,
        /// Only check this PVR (and say why it does not fit).
        #[arg(long)]
        pvr: Option<String>,
        /// Print at most this many keys per state dict (0: all).
        #[arg(long, default_value_t = 40)]
        keys: usize,
    },
    /// Convert a checkpoint to safetensors with canonical names for --pvr.
    /// Legacy (.pth.tar) and TorchScript files go through
    /// scripts/convert_checkpoint.py, which needs a Python with torch.
    Convert {
        file: PathBuf,
        #[arg(long)]
        pvr: String,
        /// Output .safetensors file.
        #[arg(long)]
        out: PathBuf,
        /// Python interpreter with torch (default: $PVRKIT_PYTHON or python3).
        #[arg(long)]
        python: Option<String>,
    },
    /// Write closed-form (deterministic, meaningless) full-size weights for
    /// --pvr, to test pipelines end to end without real weights.
    SynthWeights {
        #[arg(long)]
        pvr: String,
        #[arg(long)]
        out: PathBuf,
    },
    /// Time a PVR on this machine: batches of synthetic frames through the
    /// encoder as `encode` runs them (preprocessing, upload, forward pass,
    /// features back); prints the median pass and features per second.
    Bench(BenchArgs),
}

#[derive(clap::Args)]
pub struct BenchArgs {
    #[arg(long)]
    pvr: String,
    /// The PVR's weights file [default: as `pvrkit encode` finds it].
    #[arg(long)]
    weights: Option<PathBuf>,
    #[arg(long, value_enum, default_value_t = DeviceRequest::Auto)]
    device: DeviceRequest,
    #[arg(long = "dtype", value_enum, default_value_t = Precision::F32)]
    precision: Precision,
    /// Features per forward pass (windows of N_f frames for a video PVR).
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// Timed passes, after two untimed ones.
    #[arg(long, default_value_t = 10)]
    iterations: usize,
    /// Side of the square synthetic frames.
    #[arg(long, default_value_t = 224)]
    size: u32,
    /// Print the result as JSON.
    #[arg(long)]
    json: bool,
}

pub fn run(command: PvrCommand) -> anyhow::Result<ExitCode> {
    match command {
        PvrCommand::List { weights, json } => list(weights.as_deref(), json),
        PvrCommand::Inspect { file, pvr, keys } => inspect(&file, pvr.as_deref(), keys),
        PvrCommand::Convert {
            file,
            pvr,
            out,
            python,
        } => convert(&file, &pvr, &out, python),
        PvrCommand::SynthWeights { pvr, out } => synth(&pvr, &out),
        PvrCommand::Bench(args) => bench(args),
    }
}

fn bench(args: BenchArgs) -> anyhow::Result<ExitCode> {
    let at = Placement::new(args.device.candle()?, args.precision)?;
    let pvr = encoders::load(&args.pvr, args.weights.as_deref(), &at)?;
    let request = ThroughputRequest {
        batch: args.batch,
        iterations: args.iterations,
        warmup: 2,
        size: args.size,
    };
    let measured = throughput::measure(&pvr, &at, &request)?;
    if args.json {
        println!("{}", serde_json::to_string(&measured)?);
    } else {
        println!(
            "{} on {} at {}: batch {} ({}x{} px, {} frame(s) each): median {:.2} ms, {:.1} features/s",
            measured.pvr,
            measured.device,
            measured.precision,
            measured.batch,
            measured.size,
            measured.size,
            measured.window,
            measured.median_seconds * 1e3,
            measured.features_per_second
        );
    }
    Ok(ExitCode::SUCCESS)
}

fn list(dir: Option<&Path>, json: bool) -> anyhow::Result<ExitCode> {
    let mut rows = Vec::new();
    for entry in registry::entries() {
        let found = match entry.weights {
            Weights::File { .. } => encoders::find_weights(entry.id, dir),
            _ => None,
        };
        let status = match (&entry.weights, &found) {
            (Weights::None, _) => "built in (no weights)".to_string(),
            (Weights::Seeded { seed }, _) => format!("built in (seed {seed})"),
            (Weights::File { .. }, Some(p)) => format!("found {}", p.display()),
            (Weights::File { .. }, None) => "not found".to_string(),
        };
        rows.push((entry, status, found));
    }
    if json {
        let v: Vec<serde_json::Value> = rows
            .iter()
            .map(|(e, status, found)| {
                serde_json::json!({
                    "id": e.id,
                    "method": e.method,
                    "feature_dim": e.arch.family().feature_dim(),
                    "weights_status": status,
                    "weights_path": found,
                    "entry": e,
                })
            })
            .collect();
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(ExitCode::SUCCESS);
    }
    let looked = match dir
        .map(Path::to_path_buf)
        .or_else(|| std::env::var_os(encoders::WEIGHTS_ENV).map(PathBuf::from))
    {
        Some(d) => format!("weights looked up in {}", d.display()),
        None => format!(
            "no weights directory (--weights DIR or ${})",
            encoders::WEIGHTS_ENV
        ),
    };
    println!("{looked}");
    println!(
        "{:<18} {:>5}  {:<26} {:<48} weights",
        "id", "dim", "architecture", "method"
    );
    for (e, status, _) in &rows {
        println!(
            "{:<18} {:>5}  {:<26} {:<48} {status}",
            e.id,
            e.arch.family().feature_dim(),
            e.arch.family().describe(),
            e.method
        );
    }
    Ok(ExitCode::SUCCESS)
}

fn inspect(file: &Path, only: Option<&str>, max_keys: usize) -> anyhow::Result<ExitCode> {
    let checkpoint = Checkpoint::open(file)?;
    println!(
        "{}: {:?}, {} tensors",
        file.display(),
        checkpoint.format,
        checkpoint.entries.len()
    );
    print_tensors(&checkpoint, max_keys);
    let candidates: Vec<registry::Entry> = match only {
        Some(id) => vec![encoders::entry(id)?],
        None => registry::entries()
            .into_iter()
            .filter(|e| e.layout.is_some())
            .collect(),
    };
    println!("\nlayouts:");
    let mut fits = Vec::new();
    for entry in &candidates {
        match encoders::read_weights(entry, file) {
            Ok(t) => {
                println!("  {:<18} fits ({} tensors)", entry.id, t.len());
                fits.push(entry.id);
            }
            Err(e) if only.is_some() => println!("  {:<18} does not fit: {e}", entry.id),
            Err(_) => {}
        }
    }
    if fits.is_empty() && only.is_none() {
        println!("  no PVR layout fits (use --pvr ID to see why one does not)");
    }
    Ok(if fits.is_empty() {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    })
}

/// Each state dict of the checkpoint with up to `max_keys` of its tensors (0: all).
fn print_tensors(checkpoint: &Checkpoint, max_keys: usize) {
    for (nesting, count) in checkpoint.nestings() {
        let shown = if nesting.is_empty() {
            "<root>"
        } else {
            nesting.as_str()
        };
        println!("\nstate dict at {shown}: {count} tensors");
        let entries: Vec<_> = checkpoint
            .entries
            .iter()
            .filter(|e| e.nesting_path() == nesting)
            .collect();
        let limit = if max_keys == 0 {
            entries.len()
        } else {
            max_keys.min(entries.len())
        };
        for e in &entries[..limit] {
            println!(
                "  {:<60} {:<18} {}",
                e.name,
                format!("{:?}", e.shape),
                e.dtype
            );
        }
        if limit < entries.len() {
            println!("  … {} more (--keys 0 lists all)", entries.len() - limit);
        }
    }
}

fn convert(file: &Path, id: &str, out: &Path, python: Option<String>) -> anyhow::Result<ExitCode> {
    let entry = encoders::entry(id)?;
    let workdir = tempfile::tempdir().context("creating a temporary directory")?;
    // Files candle reads need no Python; the others are re-saved by the script first.
    let readable = match Checkpoint::open(file) {
        Ok(_) => file.to_path_buf(),
        Err(pvrkit::Error::BadCheckpoint { reason, .. }) if reason.contains("pvr convert") => {
            let python = python
                .or_else(|| std::env::var("PVRKIT_PYTHON").ok())
                .unwrap_or_else(|| "python3".to_string());
            let script = workdir.path().join("convert_checkpoint.py");
            std::fs::write(&script, CONVERTER).context("writing the converter script")?;
            let resaved = workdir.path().join("resaved.pth");
            eprintln!(
                "{}: {reason}\nrunning {python} scripts/convert_checkpoint.py",
                file.display()
            );
            let status = std::process::Command::new(&python)
                .arg(&script)
                .arg(file)
                .arg(&resaved)
                .status()
                .with_context(|| {
                    format!("running {python} (set --python to a Python with torch)")
                })?;
            if !status.success() {
                bail!(
                    "{python} scripts/convert_checkpoint.py failed ({status}) on {}",
                    file.display()
                );
            }
            resaved
        }
        Err(e) => return Err(e.into()),
    };
    let tensors = encoders::read_weights(&entry, &readable)?;
    let tmp = out.with_extension("safetensors.tmp");
    let map: std::collections::HashMap<String, candle_core::Tensor> = tensors.into_iter().collect();
    candle_core::safetensors::save(&map, &tmp)
        .with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, out)
        .with_context(|| format!("renaming {} to {}", tmp.display(), out.display()))?;
    println!(
        "{}: {} tensors in {id}'s canonical layout",
        out.display(),
        map.len()
    );
    Ok(ExitCode::SUCCESS)
}

fn synth(id: &str, out: &Path) -> anyhow::Result<ExitCode> {
    let entry = encoders::entry(id)?;
    if !matches!(entry.weights, Weights::File { .. }) {
        bail!("PVR {id} is built in and takes no weights");
    }
    let expected = entry.arch.family().expected();
    let tensors: BTreeMap<String, candle_core::Tensor> = closed_form::state_dict(&expected)?;
    let map: std::collections::HashMap<String, candle_core::Tensor> = tensors.into_iter().collect();
    let tmp = out.with_extension("safetensors.tmp");
    candle_core::safetensors::save(&map, &tmp)
        .with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, out)
        .with_context(|| format!("renaming {} to {}", tmp.display(), out.display()))?;
    println!(
        "{}: closed-form weights for {id} ({} tensors)",
        out.display(),
        map.len()
    );
    Ok(ExitCode::SUCCESS)
}
