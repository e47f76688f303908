//! `pvrkit encode`: clap arguments → `pvrkit::encode` (the stage: request,
//! plan, execute) → progress and the summary line.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::Args;
use pvrkit::defaults;
use pvrkit::device::DeviceRequest;
use pvrkit::encode::{self, EncodeRequest, Observer};
use pvrkit::encoders::Precision;

use super::progress;

#[derive(Args)]
pub struct EncodeArgs {
    /// The archive to encode (`pvrkit record --out`).
    #[arg(long)]
    pub archive: PathBuf,
    /// PVR id (`pvrkit pvr list`), e.g. `random-resnet18`, `mocov2-resnet50`.
    #[arg(long)]
    pub pvr: String,
    /// Weights file [default: $PVRKIT_WEIGHTS/<pvr>.{safetensors,pth,pt,bin}].
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Camera whose frames to encode [default: the archive's first camera].
    #[arg(long)]
    pub camera: Option<String>,
    /// Frames per forward pass; a video PVR of N_f-frame buffers runs
    /// max(1, BATCH / N_f) buffers per pass.
    #[arg(long, default_value_t = defaults::ENCODE_BATCH)]
    pub batch: usize,
    /// Encode only shard K of N (1-based, e.g. 2/4): every N-th of the
    /// selected episodes in archive order, from the K-th on, so N processes
    /// (or machines) share the work side by side and the shards together
    /// make the same cache, byte for byte, as one run.
    #[arg(long, value_parser = parse_shard)]
    pub shard: Option<(u64, u64)>,
    /// Comma-separated splits to encode.
    #[arg(long, value_delimiter = ',', default_value = defaults::ENCODE_SPLITS_ARG)]
    pub splits: Vec<String>,
    /// Comma-separated tasks to encode [default: every task of the archive].
    #[arg(long, value_delimiter = ',')]
    pub tasks: Vec<String>,
    /// Skip cut-off archive files instead of encoding the frames they still hold.
    #[arg(long)]
    pub skip_damaged: bool,
    /// Where the encoder runs: `cuda` (GPU 0; needs a build with `--features
    /// cuda`), `cpu`, or `auto` (the GPU where there is one).
    #[arg(long, value_enum, default_value_t = DeviceRequest::Auto)]
    pub device: DeviceRequest,
    /// Precision of the encoder's weights and activations. Features of
    /// bf16 or f16 go to a cache of their own (the precision is part of the
    /// cache key); f32 on the CPU takes the fast CPU kernels.
    #[arg(long = "dtype", value_enum, default_value_t = Precision::F32)]
    pub precision: Precision,
    /// The same as `--device cuda` (kept for scripts written before `--device`).
    #[arg(long, hide = true, conflicts_with = "device")]
    pub cuda: bool,
    /// The cache directory of this PVR/weights/camera (created if missing).
    #[arg(long)]
    pub cache: PathBuf,
}

fn parse_shard(text: &str) -> Result<(u64, u64), String> {
    let (k, n) = text
        .split_once('/')
        .ok_or_else(|| format!("'{text}' is not K/N"))?;
    let k: u64 = k
        .trim()
        .parse()
        .map_err(|_| format!("'{k}' is not a number"))?;
    let n: u64 = n
        .trim()
        .parse()
        .map_err(|_| format!("'{n}' is not a number"))?;
    if n == 0 || k == 0 || k > n {
        return Err(format!("shard {k}/{n}: need 1 <= K <= N"));
    }
    Ok((k, n))
}

impl From<EncodeArgs> for EncodeRequest {
    fn from(args: EncodeArgs) -> Self {
        EncodeRequest {
            archive: args.archive,
            pvr: args.pvr,
            weights: args.weights,
            camera: args.camera,
            batch: args.batch,
            shard: args.shard,
            splits: args.splits,
            tasks: args.tasks,
            skip_damaged: args.skip_damaged,
            device: if args.cuda {
                DeviceRequest::Cuda
            } else {
                args.device
            },
            precision: args.precision,
            wait_for_lock: false,
            cache: args.cache,
        }
    }
}

/// Progress on a bar; warnings above it.
struct Bar(indicatif::ProgressBar);

impl Observer for Bar {
    fn steps_done(&mut self, steps: u64) {
        self.0.inc(steps);
    }
    fn warning(&mut self, message: String) {
        progress::warn(&self.0, message);
    }
}

pub fn run(args: EncodeArgs) -> anyhow::Result<ExitCode> {
    run_request(args.into(), None)
}

/// Runs the stage with progress on the terminal and prints its summary line;
/// writes the run's inference time to `timing` if it encoded anything.
pub fn run_request(request: EncodeRequest, timing: Option<&Path>) -> anyhow::Result<ExitCode> {
    let plan = encode::plan(request)?;
    let (pvr, cache) = (plan.pvr.id.clone(), plan.cache.dir.clone());
    let bar = progress::bar(plan.total_steps, "frames");
    bar.set_prefix(format!("encode {pvr}"));
    let mut observer = Bar(bar);
    let outcome = encode::execute(plan, &mut observer)?;
    observer.0.finish_and_clear();
    if let (Some(path), Some(measured)) = (timing, &outcome.timing) {
        pvrkit::atomic::write_json(path, measured)?;
    }
    if !outcome.leftover.is_empty() {
        eprintln!(
            "warning: {} cached episode(s) no longer in the archive, kept: {}",
            outcome.leftover.len(),
            outcome
                .leftover
                .iter()
                .take(5)
                .map(String::as_str)
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    let (unchanged, skipped) = (outcome.unchanged, outcome.skipped);
    if outcome.encoded == 0 {
        println!(
            "{pvr}: nothing to encode: {unchanged} episode(s) unchanged, {skipped} skipped in {}",
            cache.display()
        );
    } else {
        println!(
            "{pvr}: encoded {} episode(s) ({unchanged} unchanged, {skipped} skipped): {} frames in {:.1} s, {:.1} frames/s, {:.2} MB written to {}",
            outcome.encoded,
            outcome.frames,
            outcome.seconds,
            outcome.frames as f64 / outcome.seconds.max(1e-9),
            outcome.bytes as f64 / 1e6,
            cache.display()
        );
    }
    Ok(ExitCode::SUCCESS)
}
