//! `pvrkit train`: behaviour cloning of the paper's MLP or causal transformer
//! policy from a feature cache, one run directory per seed (see
//! `pvrkit::policy::train`).

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Mutex;

use clap::Args;
use pvrkit::augment::Augmentation;
use pvrkit::cache::Cache;
use pvrkit::defaults;
use pvrkit::policy::train::{self, BcRequest, Hyperparameters, SeedOutcome, TaskConditioning};
use pvrkit::policy::{DeviceRequest, Engine, PolicyArgs, PolicyKind};

use super::progress;

#[derive(Args)]
#[command(after_long_help = "\
Examples:
  pvrkit train --cache cache/r3m --task drawer-open --augment te --out runs
      the paper's MLP, seeds 0..5, 80 000 steps each
  pvrkit train --cache cache/r3m --policy ct --augment te --out runs \\
      --task peg-insert-side,bin-picking,disassemble,coffee-pull
      one causal transformer per seed on the union of four tasks' demos (Table II), 800 000 steps")]
pub struct TrainArgs {
    /// The feature cache to train from (`pvrkit encode --cache`).
    #[arg(long)]
    pub cache: PathBuf,
    /// The task whose train-split episodes to clone; several (`a,b` or `--task a
    /// --task b`) train one multi-task policy on the union of their demos.
    #[arg(long, required = true, num_args = 1.., value_delimiter = ',')]
    pub task: Vec<String>,
    /// The policy type; its own options are under its heading below.
    #[arg(long, value_enum, default_value_t = PolicyKind::default())]
    pub policy: PolicyKind,
    /// Whether a multi-task policy is told its task: `none` (the paper) or a
    /// one-hot of the task appended to every input.
    #[arg(long, value_enum, default_value_t = TaskConditioning::None)]
    pub task_conditioning: TaskConditioning,
    /// Temporal augmentation of the features.
    #[arg(long, value_enum, default_value_t = Augmentation::None)]
    pub augment: Augmentation,
    /// Seeds: a range `0..5` (end excluded), `0..=4`, a list `0,3,4`, or one number.
    #[arg(long, default_value = defaults::TRAIN_SEEDS_ARG, value_parser = parse_seeds)]
    pub seeds: Seeds,
    /// Adam steps per seed [default: 80000 for the MLP, 800000 for the CT (the paper's)].
    #[arg(long)]
    pub steps: Option<usize>,
    /// Frames per batch (the CT: windows, each ending at a frame), drawn
    /// uniformly (with replacement) from the train split.
    #[arg(long, default_value_t = defaults::TRAIN_BATCH)]
    pub batch: usize,
    /// Adam learning rate.
    #[arg(long, default_value_t = defaults::TRAIN_LR)]
    pub lr: f32,
    /// A loss-curve point (mean training loss) every this many steps.
    #[arg(long, default_value_t = defaults::TRAIN_LOG_EVERY)]
    pub log_every: usize,
    /// Retrain seeds whose run directory holds a finished run with other settings.
    #[arg(long)]
    pub overwrite: bool,
    /// Runs directory: each seed goes to OUT/<pvr>/<task>/<augment>/seed<k>/ (the
    /// CT: OUT/<pvr>/<task1+task2…>/ct-<augment>/seed<k>/).
    #[arg(long)]
    pub out: PathBuf,
    /// Where to train: the CPU (the fused fast path, bit for bit the same for a
    /// seed) or a CUDA GPU (candle; agrees with the CPU to rounding). Both
    /// policy types have a fused CPU path and a candle one.
    #[arg(long, value_enum, default_value_t = DeviceRequest::Auto)]
    pub device: DeviceRequest,
    /// Each policy type's own options (its architecture, …), under its heading.
    #[command(flatten)]
    pub options: PolicyArgs,
}

/// A set of seeds, in the order given, without repeats.
#[derive(Clone, Debug)]
pub struct Seeds(pub Vec<u64>);

fn parse_seeds(text: &str) -> Result<Seeds, String> {
    let number = |s: &str| {
        s.trim()
            .parse::<u64>()
            .map_err(|_| format!("'{}' is not a seed (a non-negative integer)", s.trim()))
    };
    let seeds: Vec<u64> = if let Some((start, end)) = text.split_once("..=") {
        (number(start)?..=number(end)?).collect()
    } else if let Some((start, end)) = text.split_once("..") {
        (number(start)?..number(end)?).collect()
    } else {
        text.split(',').map(number).collect::<Result<_, _>>()?
    };
    let mut unique = Vec::new();
    for seed in seeds {
        if !unique.contains(&seed) {
            unique.push(seed);
        }
    }
    if unique.is_empty() {
        return Err(format!(
            "'{text}' holds no seed (a range's end is excluded: 0..5 is 0 to 4)"
        ));
    }
    Ok(Seeds(unique))
}

pub fn run(args: TrainArgs) -> anyhow::Result<ExitCode> {
    let defaults = args.policy.defaults();
    let request = BcRequest {
        tasks: args.task,
        policy: args.policy,
        task_conditioning: args.task_conditioning,
        seeds: args.seeds.0,
        hyperparameters: Hyperparameters {
            steps: args.steps.unwrap_or(defaults.steps),
            batch: args.batch,
            lr: args.lr,
            log_every: args.log_every,
            settings: args.policy.settings_from(&args.options)?,
            ..defaults
        },
        overwrite: args.overwrite,
        engine: Engine::for_device(args.device)?,
        ..BcRequest::new("", args.augment, args.out)
    };
    run_request(&args.cache, &request)
}

/// Trains the request's pending seeds from the cache in `cache_dir`, with a
/// progress bar, and prints what became of each seed.
pub fn run_request(cache_dir: &Path, request: &BcRequest) -> anyhow::Result<ExitCode> {
    let cache = Cache::open(cache_dir)?;
    let plan = train::plan(&cache, request)?;
    let pending: Vec<u64> = plan.pending.iter().map(|(_, info)| info.seed).collect();
    let tasks = train::task_set_name(&request.task_set());
    eprintln!(
        "{} / {} / {} {}: {} train frames from {} episode(s), input {}-d; {} seed(s) to train, {} already done",
        cache.manifest.key.pvr,
        tasks,
        request.policy,
        request.augmentation,
        plan.data.rows(),
        plan.data.episodes.len(),
        plan.data.layout.input_dim,
        pending.len(),
        plan.finished.len()
    );

    let bar = progress::bar(
        (request.hyperparameters.steps * pending.len()) as u64,
        "steps",
    );
    bar.set_prefix(format!("train {tasks} {}", request.augmentation));
    // Per pending seed: steps done and the latest loss.
    let state = Mutex::new(vec![(0usize, f32::NAN); pending.len()]);
    let observer = |index: usize, step: usize, loss: f32| {
        if let Ok(mut state) = state.lock() {
            state[index] = (step, loss);
            bar.set_position(state.iter().map(|(s, _)| *s as u64).sum());
            let losses: Vec<String> = state
                .iter()
                .zip(&pending)
                .map(|((_, l), seed)| format!("s{seed} {l:.4}"))
                .collect();
            bar.set_message(format!("loss {}", losses.join(" ")));
        }
    };
    let outcomes = train::execute(plan, &observer)?;
    bar.finish_and_clear();

    for outcome in &outcomes {
        match outcome {
            SeedOutcome::Trained { dir, info } => println!(
                "seed {}: trained {} steps in {:.1} s, final loss {:.5} → {}",
                info.seed,
                info.hyperparameters.steps,
                info.wall_seconds,
                info.loss_curve.last().map_or(f32::NAN, |p| p.loss),
                dir.display()
            ),
            SeedOutcome::Skipped { dir, info } => println!(
                "seed {}: already trained (final loss {:.5}), skipped → {}",
                info.seed,
                info.loss_curve.last().map_or(f32::NAN, |p| p.loss),
                dir.display()
            ),
        }
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::parse_seeds;

    #[test]
    fn seeds_parse_as_ranges_lists_and_numbers() {
        assert_eq!(parse_seeds("0..5").unwrap().0, vec![0, 1, 2, 3, 4]);
        assert_eq!(parse_seeds("2..=4").unwrap().0, vec![2, 3, 4]);
        assert_eq!(parse_seeds("0,3,4").unwrap().0, vec![0, 3, 4]);
        assert_eq!(parse_seeds("3, 3 ,1").unwrap().0, vec![3, 1]);
        assert_eq!(parse_seeds("7").unwrap().0, vec![7]);
        assert!(parse_seeds("5..5").is_err());
        assert!(parse_seeds("a..3").is_err());
        assert!(parse_seeds("-1").is_err());
    }
}
