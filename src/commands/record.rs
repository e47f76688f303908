//! `pvrkit record`: expert rollouts (MetaWorld, or the Fetch suite) into an MCAP archive: arguments
//! → `pvrkit::record::RecordRequest` → the Python recorder, whose exit code
//! is the command's.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, ValueEnum};
use pvrkit::defaults;
use pvrkit::record::RecordRequest;
use pvrkit::suite::Suite;

#[derive(Clone, Copy, ValueEnum)]
pub enum RenderQuality {
    /// MetaWorld's own settings (shadows, 4x MSAA).
    Default,
    /// No shadows, no MSAA: several times faster on a CPU renderer.
    Fast,
}

#[derive(Args)]
pub struct RecordArgs {
    /// Archive directory to write (created if missing; complete episodes already
    /// there are kept and skipped).
    #[arg(long)]
    pub out: PathBuf,
    /// The simulator suite: MetaWorld v3, or gymnasium-robotics' Fetch tasks
    /// (the paper's Fig. 7). The defaults of --tasks, --cameras and
    /// --max-steps are the suite's.
    #[arg(long, value_enum, default_value_t)]
    pub suite: Suite,
    /// Comma-separated task names of the suite [default: MetaWorld, the
    /// paper's ten tasks (v3 names without `-v3`); Fetch: push,pick-and-place,reach].
    #[arg(long, value_delimiter = ',')]
    pub tasks: Vec<String>,
    /// Successful expert demonstrations per task in `train` (seeds 0, 1, ...).
    #[arg(long, default_value_t = defaults::TRAIN_EPISODES)]
    pub train_episodes: u32,
    /// Held-out episodes per task in `test` (seeds from 1000000).
    #[arg(long, default_value_t = defaults::TEST_EPISODES)]
    pub test_episodes: u32,
    /// Comma-separated camera names; `corner*` cameras are flipped upright
    /// [default: MetaWorld corner; Fetch overview, a fixed camera on arm,
    /// table and goal].
    #[arg(long, value_delimiter = ',')]
    pub cameras: Vec<String>,
    /// Square image size in pixels.
    #[arg(long, default_value_t = defaults::IMAGE_SIZE)]
    pub image_size: u32,
    /// Step budget per episode [default: MetaWorld 175; Fetch 50, its own
    /// episode length].
    #[arg(long)]
    pub max_steps: Option<u32>,
    /// Steps to keep recording after the first success.
    #[arg(long, default_value_t = defaults::POST_SUCCESS_STEPS)]
    pub post_success_steps: u32,
    /// Put failed expert episodes in `train` instead of `failed`.
    #[arg(long)]
    pub keep_failed: bool,
    /// Render quality, recorded in each episode's metadata.
    #[arg(long, value_enum, default_value = defaults::RENDER)]
    pub render: RenderQuality,
    /// Worker processes [default: one per core].
    #[arg(long)]
    pub workers: Option<u32>,
    /// Record into the archive even if its episodes were made with other
    /// versions of MuJoCo, MetaWorld, gymnasium(-robotics), Python or another
    /// renderer (without it, such an archive is refused before anything is
    /// recorded; `pvrkit archive validate` reports a mixed archive).
    #[arg(long)]
    pub allow_mixed_versions: bool,
}

impl From<RecordArgs> for RecordRequest {
    fn from(args: RecordArgs) -> Self {
        let suite = args.suite;
        RecordRequest {
            out: args.out,
            suite,
            tasks: if args.tasks.is_empty() {
                suite.default_tasks()
            } else {
                args.tasks
            },
            train_episodes: args.train_episodes,
            test_episodes: args.test_episodes,
            cameras: if args.cameras.is_empty() {
                vec![suite.default_camera().to_string()]
            } else {
                args.cameras
            },
            image_size: args.image_size,
            max_steps: args.max_steps.unwrap_or(suite.default_max_steps()),
            post_success_steps: args.post_success_steps,
            keep_failed: args.keep_failed,
            render: match args.render {
                RenderQuality::Default => "default".into(),
                RenderQuality::Fast => "fast".into(),
            },
            workers: args.workers,
            allow_mixed_versions: args.allow_mixed_versions,
        }
    }
}

pub fn run(args: RecordArgs) -> anyhow::Result<ExitCode> {
    run_request(&args.into())
}

/// Runs the recorder; its exit code is the command's.
pub fn run_request(request: &RecordRequest) -> anyhow::Result<ExitCode> {
    Ok(ExitCode::from(pvrkit::record::run(request)?))
}
