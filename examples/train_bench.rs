//! The Rust side of bench/train_bench.py: training steps/s of the paper's
//! policy MLP (LayerNorm → 512 → 256 → 128 → 4, tanh, Adam, batch 128) on
//! the dataset the Python script wrote, and the latency of one forward pass.
//!
//! train_bench INPUTS.f32 TARGETS.f32 INPUT_DIM STEPS [SEEDS]
//!
//! INPUTS/TARGETS: raw little-endian f32, row-major (`rows × INPUT_DIM`,
//! `rows × 4`). SEEDS > 1 trains that many seeds side by side (`train_many`)
//! and reports seed-steps/s (every seed's steps counted). Prints one JSON line.

use std::sync::Mutex;
use std::time::Instant;

use anyhow::Context;
use pvrkit::policy::{train_many, Dataset, Mlp, MlpShape, OutputActivation, Sampling, TrainConfig};

/// Steps before the clock starts (buffers allocated, caches warm).
const WARMUP: usize = 20;

/// CPU time of the calling thread in seconds (Linux), to measure work per
/// step independently of other processes competing for the cores.
fn thread_cpu_seconds() -> Option<f64> {
    let text = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    let ns: f64 = text.split_whitespace().next()?.parse().ok()?;
    Some(ns * 1e-9)
}

fn read_f32(path: &str) -> anyhow::Result<Vec<f32>> {
    let bytes = std::fs::read(path).with_context(|| path.to_string())?;
    Ok(bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect())
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 5 {
        anyhow::bail!("usage: train_bench INPUTS.f32 TARGETS.f32 INPUT_DIM STEPS [SEEDS]");
    }
    let inputs = read_f32(&args[1])?;
    let targets = read_f32(&args[2])?;
    let input_dim: usize = args[3].parse()?;
    let steps: usize = args[4].parse()?;
    let seeds: u64 = args.get(5).map(|s| s.parse()).transpose()?.unwrap_or(1);
    let data = Dataset::new(&inputs, input_dim, &targets, 4)?;

    let configs: Vec<TrainConfig> = (0..seeds)
        .map(|seed| TrainConfig {
            steps: WARMUP + steps,
            batch: 128,
            lr: 1e-4,
            seed,
            sampling: Sampling::Uniform,
            log_every: WARMUP,
        })
        .collect();
    // The clock of each seed starts at its first loss point (after WARMUP steps).
    let started: Mutex<Vec<Option<Instant>>> = Mutex::new(vec![None; seeds as usize]);
    let cpu_started: Mutex<Option<f64>> = Mutex::new(None);
    let observer = |index: usize, step: usize, _loss: f32| {
        if step == WARMUP {
            if let Ok(mut started) = started.lock() {
                started[index] = Some(Instant::now());
            }
            if let Ok(mut cpu) = cpu_started.lock() {
                *cpu = thread_cpu_seconds();
            }
        }
    };
    let shape = MlpShape {
        hidden: vec![512, 256, 128],
        output_activation: OutputActivation::Tanh,
        norm_width: None,
    };
    let trained = train_many(&data, &shape, &configs, &observer)?;
    let end = Instant::now();
    // With one seed on one thread, every step ran on this thread: its CPU time is the work done.
    let single = seeds == 1 && rayon::current_num_threads() == 1;
    let cpu_ms_per_step = match (
        single,
        cpu_started.into_inner().ok().flatten(),
        thread_cpu_seconds(),
    ) {
        (true, Some(start), Some(stop)) => Some((stop - start) * 1e3 / steps as f64),
        _ => None,
    };
    let first = started
        .into_inner()
        .map_err(|_| anyhow::anyhow!("poisoned"))?
        .into_iter()
        .flatten()
        .min()
        .context("no warm-up point")?;
    let seconds = (end - first).as_secs_f64();
    let seed_steps_per_s = (steps as f64 * seeds as f64) / seconds;
    let final_loss = trained[0].curve.last().map(|p| p.loss).unwrap_or(f32::NAN);

    // One observation through the trained network, as a policy acts.
    let mlp: &Mlp = &trained[0].mlp;
    let one = &inputs[..input_dim];
    for _ in 0..50 {
        mlp.predict(one)?;
    }
    let calls = 2000;
    let clock = Instant::now();
    for _ in 0..calls {
        std::hint::black_box(mlp.predict(std::hint::black_box(one))?);
    }
    let forward_ms = clock.elapsed().as_secs_f64() * 1e3 / calls as f64;
    println!(
        "{}",
        serde_json::json!({
            "seeds": seeds,
            "threads": rayon::current_num_threads(),
            "seed_steps_per_s": seed_steps_per_s,
            "steps_per_s_per_seed": seed_steps_per_s / seeds as f64,
            "final_loss": final_loss,
            "forward_ms": forward_ms,
            "cpu_ms_per_step": cpu_ms_per_step,
        })
    );
    Ok(())
}
