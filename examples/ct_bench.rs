//! The Rust side of bench/ct_bench.py: training windows/s of the causal
//! transformer policy at the paper's sizes (context 12, chunk 12, width 256,
//! 4 heads, batch 128 windows) through pvrkit's own training loop (the CPU
//! fast path, `transformer_fused`), and the
//! latency of `act` (a full window rolling on by one step, no encoder) and of
//! `act_batch` on B episodes' windows at once.
//!
//! ct_bench --inputs INPUTS.f32 --actions ACTIONS.f32 --episode-length N --steps S --threads T [--batches 8,50]
//!
//! INPUTS/ACTIONS: raw little-endian f32, row-major (`rows × 2116`, `rows × 4`),
//! episodes of N consecutive rows. `--steps 0`: no training, acting only (on
//! the initial weights). Prints one JSON line.

use std::sync::Mutex;
use std::time::Instant;

use anyhow::Context;
use pvrkit::policy::chunks::chunk_targets;
use pvrkit::policy::training::run_steps;
use pvrkit::policy::transformer::{FusedLearner, TransformerConfig};
use pvrkit::policy::{CausalTransformer, Dataset, Policy, Sampling, TrainConfig, TransformerShape};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Steps before the clock starts (buffers allocated, caches warm).
const WARMUP: usize = 10;
const BATCH: usize = 128;
const ACT_CALLS: usize = 200;
const ACT_BATCH_CALLS: usize = 50;

fn read_f32(path: &str) -> anyhow::Result<Vec<f32>> {
    let bytes = std::fs::read(path).with_context(|| path.to_string())?;
    Ok(bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect())
}

fn median_ms(mut times: Vec<f64>) -> f64 {
    times.sort_by(f64::total_cmp);
    times[times.len() / 2] * 1e3
}

fn option(args: &[String], name: &str) -> anyhow::Result<String> {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .cloned()
        .with_context(|| format!("missing {name} (usage: see the file's docs)"))
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let threads: usize = option(&args, "--threads")?.parse()?;
    // candle's CPU matmuls size their thread pool from this variable.
    std::env::set_var("RAYON_NUM_THREADS", threads.to_string());
    let inputs = read_f32(&option(&args, "--inputs")?)?;
    let actions = read_f32(&option(&args, "--actions")?)?;
    let episode_length: usize = option(&args, "--episode-length")?.parse()?;
    let steps: usize = option(&args, "--steps")?.parse()?;
    let batches: Vec<usize> = option(&args, "--batches")
        .unwrap_or_else(|_| "8,50".into())
        .split(',')
        .map(str::parse)
        .collect::<Result<_, _>>()
        .context("--batches: sizes separated by commas")?;

    let rows = actions.len() / 4;
    let input_dim = inputs.len() / rows;
    let episodes: Vec<std::ops::Range<usize>> = (0..rows / episode_length)
        .map(|e| e * episode_length..(e + 1) * episode_length)
        .collect();
    let shape = TransformerShape::paper();
    let targets = chunk_targets(&actions, 4, &episodes, shape.chunk);
    // As `pvrkit train` does once per run, before its steps.
    let standardised = pvrkit::policy::transformer::fused::standardise(&inputs, input_dim);
    let data = Dataset::new(&standardised, input_dim, &targets, shape.chunk * 5)?
        .with_episodes(&episodes)?;
    let config = TransformerConfig {
        input_dim,
        action_dim: 4,
        shape,
    };
    let train = TrainConfig {
        steps: WARMUP + steps,
        batch: BATCH,
        lr: 1e-4,
        seed: 0,
        sampling: Sampling::Uniform,
        log_every: 1,
    };
    let initial = CausalTransformer::seeded(config, 0)?;
    let learner = FusedLearner::new(&initial, train.lr, 0, threads).on_standardised_inputs();
    let started = Mutex::new(None);
    let observer = |_: usize, step: usize, _: f32| {
        if step == WARMUP {
            if let Ok(mut started) = started.lock() {
                *started = Some(Instant::now());
            }
        }
    };
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    rng.set_stream(1);
    let (mut network, steps_per_s) = if steps == 0 {
        (initial, 0.0)
    } else {
        let (network, _) = run_steps(learner, &data, &train, &mut rng, 0, &observer)?;
        let elapsed = started
            .lock()
            .ok()
            .and_then(|s| *s)
            .context("the warm-up never ended")?
            .elapsed()
            .as_secs_f64();
        (network, steps as f64 / elapsed)
    };

    // act: a full window (the first 12 steps of episode 0 fill it), then timed calls.
    Policy::reset(&mut network);
    for row in inputs.chunks_exact(input_dim).take(shape.context + 20) {
        network.act(row)?;
    }
    let row = &inputs[..input_dim];
    let mut times = Vec::with_capacity(ACT_CALLS);
    for _ in 0..ACT_CALLS {
        let start = Instant::now();
        network.act(row)?;
        times.push(start.elapsed().as_secs_f64());
    }
    let act_ms = median_ms(times);

    // act_batch: B episodes (episode b's rows, the data's episodes taken in
    // turn), their windows filled, then every call one more step of each.
    let mut act_batch_ms = serde_json::Map::new();
    for &b in &batches {
        let first_rows: Vec<&[f32]> = (0..b)
            .map(|i| &episodes[i % episodes.len()])
            .map(|rows| &inputs[rows.start * input_dim..rows.end * input_dim])
            .collect();
        let step = |t: usize| -> Vec<&[f32]> {
            first_rows
                .iter()
                .map(|rows| &rows[t * input_dim..(t + 1) * input_dim])
                .collect()
        };
        Policy::reset(&mut network);
        for t in 0..shape.context + 20 {
            network.act_batch(&step(t))?;
        }
        let rows = step(0);
        let mut times = Vec::with_capacity(ACT_BATCH_CALLS);
        for _ in 0..ACT_BATCH_CALLS {
            let start = Instant::now();
            network.act_batch(&rows)?;
            times.push(start.elapsed().as_secs_f64());
        }
        act_batch_ms.insert(b.to_string(), median_ms(times).into());
    }
    println!(
        "{}",
        serde_json::json!({
            "steps_per_s": steps_per_s,
            "windows_per_s": steps_per_s * BATCH as f64,
            "act_ms": act_ms,
            "act_batch_ms": act_batch_ms,
            "threads": threads,
        })
    );
    Ok(())
}
